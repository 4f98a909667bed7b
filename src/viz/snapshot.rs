//! A still image of a rollout for quick sharing (the session's `figure` command): the frame
//! where the prediction starts, enlarged, with the graph that drives the rollout (relation
//! colours, coils for springs, opacity by confidence), the predicted trajectories in each
//! keypoint's colour and the true ones in white. Same palette as the recordings.

use image::{Rgb, RgbImage};
use imageproc::drawing::{draw_filled_circle_mut, draw_line_segment_mut};

use super::graph::DrawnPair;
use super::style;
use crate::data::relation::RelationKind;
use crate::model::perception::PixelMap;

/// Draws the snapshot at `scale` times the frame size.
pub fn rollout_snapshot(
    frame: &RgbImage,
    scale: u32,
    map: PixelMap,
    graph: &[DrawnPair],
    start: &[[f32; 2]],
    predicted: &[Vec<[f32; 2]>],
    truth: Option<&[Vec<[f32; 2]>]>,
) -> RgbImage {
    let s = scale.max(1);
    let mut img = image::imageops::resize(
        frame,
        frame.width() * s,
        frame.height() * s,
        image::imageops::FilterType::Nearest,
    );
    let px = |p: [f32; 2]| {
        let q = map.keypoint(p);
        (q[0] * s as f32, q[1] * s as f32)
    };
    let blend = |img: &RgbImage, rgba: [u8; 4]| -> Rgb<u8> {
        // Opacity against the frame's background colour (the frames are near-uniform).
        let bg = img.get_pixel(0, 0).0;
        let a = rgba[3] as f32 / 255.0;
        Rgb(std::array::from_fn(|c| {
            (rgba[c] as f32 * a + bg[c] as f32 * (1.0 - a)) as u8
        }))
    };
    let start_px: Vec<[f32; 2]> = start.iter().map(|p| map.keypoint(*p)).collect();
    for p in graph.iter().filter(|p| p.kind != RelationKind::None) {
        let mut c = style::relation_rgba(p.kind);
        c[3] = (80.0 + 175.0 * p.confidence.clamp(0.0, 1.0)) as u8;
        let color = blend(&img, c);
        let line = style::relation_polyline(p.kind, start_px[p.i], start_px[p.j], 1.2);
        let width = if p.kind == RelationKind::Rod { 2 } else { 1 };
        for w in line.windows(2) {
            for o in 0..width {
                let off = o as f32;
                draw_line_segment_mut(
                    &mut img,
                    (w[0][0] * s as f32 + off, w[0][1] * s as f32),
                    (w[1][0] * s as f32 + off, w[1][1] * s as f32),
                    color,
                );
            }
        }
    }
    if let Some(truth) = truth {
        for k in 0..start.len() {
            for w in truth.windows(2) {
                draw_line_segment_mut(&mut img, px(w[0][k]), px(w[1][k]), Rgb([255, 255, 255]));
            }
        }
    }
    for k in 0..start.len() {
        let c = style::keypoint_rgba(k);
        let color = Rgb([c[0], c[1], c[2]]);
        let mut prev = px(start[k]);
        for step in predicted {
            let next = px(step[k]);
            draw_line_segment_mut(&mut img, prev, next, color);
            prev = next;
        }
        let (x, y) = px(start[k]);
        draw_filled_circle_mut(&mut img, (x as i32, y as i32), (s as i32).max(2), color);
    }
    img
}
