//! Colours and line styles shared by every recording and figure, so that a keypoint or a
//! relation kind looks the same everywhere.

use glam::Vec2;

use crate::data::relation::RelationKind;
use crate::sim::render;

/// RGBA colour of ball (or matched keypoint) `b`: the renderer's palette, opaque.
pub fn ball_rgba(b: usize) -> [u8; 4] {
    let [r, g, b_] = render::ball_color(b);
    [r, g, b_, 255]
}

/// RGBA colour of a relation kind.
pub fn relation_rgba(kind: RelationKind) -> [u8; 4] {
    match kind {
        RelationKind::None => [160, 160, 160, 255],
        RelationKind::Spring => [0, 150, 136, 255],
        RelationKind::Rod => [60, 60, 60, 255],
    }
}

/// Line width (image pixels) of a relation kind's overlay.
pub fn relation_width(kind: RelationKind) -> f32 {
    match kind {
        RelationKind::None => 0.5,
        RelationKind::Spring => 0.6,
        RelationKind::Rod => 1.6,
    }
}

/// Number of coil turns drawn for a spring.
const SPRING_TURNS: usize = 8;

/// The polyline that draws a relation between image points `a` and `b`: a zigzag coil for
/// springs (`amplitude` pixels wide), a straight bar otherwise.
pub fn relation_polyline(
    kind: RelationKind,
    a: [f32; 2],
    b: [f32; 2],
    amplitude: f32,
) -> Vec<[f32; 2]> {
    if kind != RelationKind::Spring {
        return vec![a, b];
    }
    let (start, end) = (Vec2::from(a), Vec2::from(b));
    let d = end - start;
    let len = d.length().max(1e-6);
    // The unit normal, divided rather than `normalize`d (which multiplies by 1 / len).
    let n = d.perp() / len;
    // Straight lead-ins of 15% at both ends, a coil in between.
    let (lead, zigs) = (0.15f32, 2 * SPRING_TURNS);
    let mut pts = vec![a];
    pts.push((start + lead * d).to_array());
    for k in 0..zigs {
        let s = lead + (1.0 - 2.0 * lead) * (k as f32 + 0.5) / zigs as f32;
        let side = if k % 2 == 0 { amplitude } else { -amplitude };
        pts.push((start + s * d + side * n).to_array());
    }
    pts.push((start + (1.0 - lead) * d).to_array());
    pts.push(b);
    pts
}

/// matplotlib's tab10: the colour of keypoint `k` (stable across frames and recordings).
pub const KEYPOINT_PALETTE: [[u8; 3]; 10] = [
    [31, 119, 180],
    [255, 127, 14],
    [44, 160, 44],
    [214, 39, 40],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
    [127, 127, 127],
    [188, 189, 34],
    [23, 190, 207],
];

/// RGBA colour of keypoint `k`.
pub fn keypoint_rgba(k: usize) -> [u8; 4] {
    let [r, g, b] = KEYPOINT_PALETTE[k % KEYPOINT_PALETTE.len()];
    [r, g, b, 255]
}
