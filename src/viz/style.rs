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
        RelationKind::Rod => [100, 100, 115, 255],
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

/// RGBA colour of keypoint `k`, faint where it `lost` its object (its position filled in).
pub fn keypoint_rgba_lost(k: usize, lost: bool) -> [u8; 4] {
    let [r, g, b, _] = keypoint_rgba(k);
    [r, g, b, if lost { 90 } else { 255 }]
}

/// Colours of branches in plots and view titles, in order (`factual` first): Okabe and Ito's
/// palette for colour-blind readers, chosen apart from the keypoints' tab10 where possible.
pub const BRANCH_PALETTE: [[u8; 3]; 6] = [
    [240, 240, 240],
    [230, 159, 0],
    [86, 180, 233],
    [204, 121, 167],
    [0, 158, 115],
    [240, 228, 66],
];

/// RGBA colour of the `index`-th branch of a recording.
pub fn branch_rgba(index: usize) -> [u8; 4] {
    let [r, g, b] = BRANCH_PALETTE[index % BRANCH_PALETTE.len()];
    [r, g, b, 255]
}

/// The true trajectories: white and faint, thinner than the predictions.
pub const TRUTH_RGBA: [u8; 4] = [255, 255, 255, 150];

/// `c` with the opacity of a relation believed with probability `confidence`: faint below
/// one half, opaque when sure.
pub fn with_confidence(mut c: [u8; 4], confidence: f32) -> [u8; 4] {
    c[3] = (40.0 + 215.0 * confidence.clamp(0.0, 1.0)) as u8;
    c
}

/// What every colour and line style of an inspection recording means (markdown).
pub fn legend_markdown() -> String {
    let hex = |c: [u8; 4]| format!("#{:02x}{:02x}{:02x}", c[0], c[1], c[2]);
    format!(
        "**Keypoints** are numbered 0, 1, ... and keep one colour everywhere \
         (matplotlib's tab10: 0 blue, 1 orange, 2 green, 3 red, 4 purple, ...). A faint \
         keypoint labelled *lost* has lost its ball in that frame (its heatmap spreads wide, \
         mostly a ball at the picture's edge): its position is filled in from the frames \
         around, and the graph's refinement does not score those frames.\n\n\
         **Relations** are drawn, not written: a **spring** is a thin coil ({spring}), a \
         **rod** a thick bar ({rod}); the more sure the model is, the more opaque and wider \
         the line. Kind, parameter and confidence of each pair: the *Graph* table, or click \
         a relation (selection panel).\n\n\
         **Predicted** futures: a solid line in the keypoint's colour ending in its current \
         dot, inside the **1-sigma ellipse** of the prediction: the spread of 64 futures \
         drawn from the model, each step's noise fed back through its dynamics, so it \
         widens as the rollout goes on.\n\n\
         **True** futures: a thin faint white line (re-simulated for an edited graph).\n\n\
         **Branches**: one view each, side by side over the same frames: `factual` under the \
         inferred graph, the others under an edited graph (their frame is dimmed, since the \
         video shows what really happened). Before the prediction starts every view shows \
         the observation: detected keypoints and the inferred graph.\n\n\
         **Graph views**: keypoints on a circle in the same places in both views, a small \
         node per relation coloured by kind, sized and labelled by confidence.",
        spring = hex(relation_rgba(RelationKind::Spring)),
        rod = hex(relation_rgba(RelationKind::Rod)),
    )
}
