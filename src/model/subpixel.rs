//! Sub-pixel keypoints in the dynamics' coordinates.
//!
//! The Transporter reads a frame shrunk to 64 pixels and places each keypoint at the mean of a
//! 16 x 16 heatmap, in a frame of its own making: on the Ball videos its keypoints are 1.04
//! times the world's normalised positions (world units / 80) plus an offset, and jitter by
//! about a pixel of the 110-pixel frame. The dynamics was trained on the world's positions,
//! so the scale reads as motion that is not there. A detected keypoint is therefore moved to
//! the centroid of its object's colour in the full-resolution frame (the inked pixels near
//! it, weighted by how much ink they carry and how close their colour is to the object's),
//! and the centroid is mapped into the dynamics' coordinates by a per-axis affine map fitted
//! on episodes with known positions ([`fit_axis_map`], `vcdn calibrate --subpixel fit`). A
//! keypoint that lost its object (a wide heatmap) or whose centroid is not near it keeps the
//! detector's position, mapped by a second fitted map, so that all keypoints share one frame.

use image::RgbImage;
use serde::{Deserialize, Serialize};

/// `keypoint = scale * input + offset`, per axis (x, y).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct AxisMap {
    /// Per-axis factor.
    pub scale: [f32; 2],
    /// Per-axis offset.
    pub offset: [f32; 2],
}

impl AxisMap {
    /// The map that changes nothing.
    pub const IDENTITY: AxisMap = AxisMap {
        scale: [1.0; 2],
        offset: [0.0; 2],
    };

    /// `p` mapped.
    pub fn apply(&self, p: [f32; 2]) -> [f32; 2] {
        [
            self.scale[0] * p[0] + self.offset[0],
            self.scale[1] * p[1] + self.offset[1],
        ]
    }

    fn is_valid(&self) -> bool {
        self.scale.iter().chain(&self.offset).all(|v| v.is_finite())
            && self.scale.iter().all(|&s| (0.5..=2.0).contains(&s))
            && self.offset.iter().all(|o| o.abs() <= 0.5)
    }
}

/// How detections are refined (stored in the perception section of `config.json`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Subpixel {
    /// Radius of the pixels a centroid weighs, as a fraction of the frame's width (6 pixels of
    /// 110: the Ball's radius is 4.2).
    pub radius: f32,
    /// How far (RGB levels) a pixel's colour may be from the object's before it stops counting
    /// (the weight falls as `exp(-d^2 / sigma^2)`), so that a neighbour of another colour
    /// pulls little.
    pub colour_sigma: f32,
    /// Centroid iterations, each from the last centroid.
    pub iterations: u32,
    /// Image coordinates of a centroid ([-1, 1] from the frame's left or top edge to its
    /// right or bottom edge) to keypoint coordinates.
    pub image_to_keypoint: AxisMap,
    /// The detector's keypoint coordinates to the same keypoint coordinates, for keypoints
    /// that are not refined.
    pub detector_to_keypoint: AxisMap,
}

impl Subpixel {
    /// The settings of the shipped Ball checkpoints with `image_to_keypoint` and
    /// `detector_to_keypoint` to be fitted.
    pub fn ball(image_to_keypoint: AxisMap, detector_to_keypoint: AxisMap) -> Self {
        Subpixel {
            radius: 6.0 / 110.0,
            colour_sigma: 40.0,
            iterations: 3,
            image_to_keypoint,
            detector_to_keypoint,
        }
    }

    /// Checks that the settings can work.
    pub fn validate(&self) -> Result<(), String> {
        let ok = self.radius.is_finite()
            && self.radius > 0.0
            && self.radius <= 0.25
            && self.colour_sigma.is_finite()
            && self.colour_sigma > 0.0
            && (1..=20).contains(&self.iterations)
            && self.image_to_keypoint.is_valid()
            && self.detector_to_keypoint.is_valid();
        if ok {
            Ok(())
        } else {
            Err(format!(
                "sub-pixel refinement needs a radius in (0, 0.25] of the frame, a colour sigma above 0, 1 to 20 iterations and maps with scales of 0.5 to 2 and offsets of at most 0.5, got {self:?}"
            ))
        }
    }

    /// The keypoints of one frame in keypoint coordinates: each detected keypoint `detected[k]`
    /// whose heatmap found its object (`spread[k]` at most `lost_spread`) moved to its
    /// object's colour centroid when that lies within the radius; the others as the detector
    /// put them. Both through their fitted maps.
    pub fn refine(
        &self,
        frame: &RgbImage,
        detected: &[[f32; 2]],
        spread: &[f32],
        lost_spread: f32,
    ) -> Vec<[f32; 2]> {
        detected
            .iter()
            .zip(spread)
            .map(|(&p, &s)| {
                let centroid = (s <= lost_spread)
                    .then(|| self.centroid(frame, p))
                    .flatten();
                match centroid {
                    Some(c) => self.image_to_keypoint.apply(c),
                    None => self.detector_to_keypoint.apply(p),
                }
            })
            .collect()
    }

    /// The colour centroid (image coordinates) of the object under the detector's keypoint
    /// `p`, taken as a starting point in image coordinates; None when there is no ink or the
    /// centroid lies further than the radius from `p`.
    pub fn centroid(&self, frame: &RgbImage, p: [f32; 2]) -> Option<[f32; 2]> {
        let (w, h) = (frame.width(), frame.height());
        let start = [to_pixel(p[0], w), to_pixel(p[1], h)];
        let radius = self.radius * w as f32;
        let c = colour_centroid(
            frame,
            start,
            radius,
            self.colour_sigma,
            self.iterations as usize,
        )?;
        let moved = ((c[0] - start[0]).powi(2) + (c[1] - start[1]).powi(2)).sqrt();
        (moved <= radius).then(|| [to_image(c[0], w), to_image(c[1], h)])
    }
}

/// Image coordinate ([-1, 1] edge to edge) of pixel coordinate `px` (pixel centres at
/// integers) along a side of `size` pixels.
pub fn to_image(px: f32, size: u32) -> f32 {
    (px + 0.5) / size as f32 * 2.0 - 1.0
}

/// Pixel coordinate of image coordinate `v` (inverse of [`to_image`]).
pub fn to_pixel(v: f32, size: u32) -> f32 {
    (v + 1.0) / 2.0 * size as f32 - 0.5
}

/// The centroid `[col, row]` (pixel centres at integers) of the ink around `start`: pixels
/// within `radius` pixels, weighted by how far from white they are and by how close their
/// colour is to that of the inkiest pixel within 3 pixels of `start`, `iterations` times from
/// the previous centroid. None when there is no ink there.
pub fn colour_centroid(
    frame: &RgbImage,
    start: [f32; 2],
    radius: f32,
    colour_sigma: f32,
    iterations: usize,
) -> Option<[f32; 2]> {
    let ink = |p: &image::Rgb<u8>| (765.0 - p.0.iter().map(|&c| c as f32).sum::<f32>()).max(0.0);
    // The object's colour: its inkiest pixel near the start (the keypoint sits on it).
    let mut best = (0.0f32, [0.0f32; 3]);
    for_pixels_within(frame, start, 3.0_f32.min(radius), |p, _, _| {
        let i = ink(p);
        if i > best.0 {
            best = (i, p.0.map(f32::from));
        }
    });
    if best.0 <= 0.0 {
        return None;
    }
    let colour = best.1;
    let inv_sigma2 = 1.0 / (colour_sigma * colour_sigma);
    let mut at = start;
    for _ in 0..iterations {
        let (mut sum, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64);
        for_pixels_within(frame, at, radius, |p, col, row| {
            let d2: f32 =
                p.0.iter()
                    .zip(&colour)
                    .map(|(&c, r)| (c as f32 - r).powi(2))
                    .sum();
            let w = (ink(p) * (-d2 * inv_sigma2).exp()) as f64;
            sum += w;
            sx += w * col as f64;
            sy += w * row as f64;
        });
        if sum <= 0.0 {
            return None;
        }
        at = [(sx / sum) as f32, (sy / sum) as f32];
    }
    Some(at)
}

/// Calls `f(pixel, col, row)` for every pixel of `frame` within `radius` of `centre`.
fn for_pixels_within(
    frame: &RgbImage,
    centre: [f32; 2],
    radius: f32,
    mut f: impl FnMut(&image::Rgb<u8>, i64, i64),
) {
    let (w, h) = (frame.width() as i64, frame.height() as i64);
    let r2 = radius * radius;
    let cols = ((centre[0] - radius).floor() as i64).max(0)
        ..=((centre[0] + radius).ceil() as i64).min(w - 1);
    let rows = ((centre[1] - radius).floor() as i64).max(0)
        ..=((centre[1] + radius).ceil() as i64).min(h - 1);
    for row in rows {
        for col in cols.clone() {
            let (dx, dy) = (col as f32 - centre[0], row as f32 - centre[1]);
            if dx * dx + dy * dy <= r2 {
                f(frame.get_pixel(col as u32, row as u32), col, row);
            }
        }
    }
}

/// The per-axis least-squares map from `inputs` to `targets` (pairs of points), fitted twice:
/// the second time without the pairs whose error under the first fit exceeds three times
/// the median (a keypoint on another ball, a ball half outside the frame). None with fewer
/// than 10 pairs or a degenerate axis.
pub fn fit_axis_map(inputs: &[[f32; 2]], targets: &[[f32; 2]]) -> Option<AxisMap> {
    let pairs: Vec<([f32; 2], [f32; 2])> = inputs
        .iter()
        .copied()
        .zip(targets.iter().copied())
        .collect();
    let first = least_squares(&pairs)?;
    let errors: Vec<f32> = pairs
        .iter()
        .map(|(x, y)| {
            let m = first.apply(*x);
            ((m[0] - y[0]).powi(2) + (m[1] - y[1]).powi(2)).sqrt()
        })
        .collect();
    let mut sorted = errors.clone();
    sorted.sort_by(f32::total_cmp);
    let median = sorted[sorted.len() / 2];
    let kept: Vec<([f32; 2], [f32; 2])> = pairs
        .iter()
        .zip(&errors)
        .filter(|(_, &e)| e <= 3.0 * median)
        .map(|(p, _)| *p)
        .collect();
    least_squares(&kept).or(Some(first))
}

fn least_squares(pairs: &[([f32; 2], [f32; 2])]) -> Option<AxisMap> {
    if pairs.len() < 10 {
        return None;
    }
    let mut map = AxisMap::IDENTITY;
    for axis in 0..2 {
        let n = pairs.len() as f64;
        let (mut sx, mut sy, mut sxx, mut sxy) = (0.0f64, 0.0f64, 0.0f64, 0.0f64);
        for (x, y) in pairs {
            let (x, y) = (x[axis] as f64, y[axis] as f64);
            sx += x;
            sy += y;
            sxx += x * x;
            sxy += x * y;
        }
        let var = sxx - sx * sx / n;
        if var <= 1e-9 * n {
            return None;
        }
        let scale = (sxy - sx * sy / n) / var;
        map.scale[axis] = scale as f32;
        map.offset[axis] = ((sy - scale * sx) / n) as f32;
    }
    Some(map)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::render::{render_frame, View};

    /// Image coordinates of world point `p` in `view` (the renderer's camera).
    fn image_of(view: View, p: [f64; 2]) -> [f32; 2] {
        let px = view.pixel_from_world(p);
        [
            to_image(px[0] as f32, view.size),
            to_image(px[1] as f32, view.size),
        ]
    }

    #[test]
    fn a_rendered_ball_is_found_to_a_tenth_of_a_pixel() {
        let view = View::new(110);
        let s = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        for (x, y) in [(0.3, -2.7), (17.45, 30.1), (-51.2, 8.8)] {
            // Ball 2 alone (another ball far away), the search started 2 pixels off.
            let frame = render_frame(&[[70.0, 70.0], [-70.0, -70.0], [x, y]], 6.0, view);
            let truth = image_of(view, [x, y]);
            let off = [truth[0] + 2.0 * 2.0 / 110.0, truth[1] - 2.0 * 2.0 / 110.0];
            let c = s.centroid(&frame, off).expect("a ball is there");
            let err = ((c[0] - truth[0]).powi(2) + (c[1] - truth[1]).powi(2)).sqrt() * 55.0;
            assert!(err < 0.1, "{x},{y}: {err} px off");
        }
    }

    #[test]
    fn a_touching_ball_of_another_colour_pulls_little() {
        let view = View::new(110);
        let s = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        // Balls 0 (royal blue) and 1 (tomato) 12 world units apart: the disks touch.
        let frame = render_frame(&[[0.0, 0.0], [12.0, 0.0]], 6.0, view);
        let truth = image_of(view, [0.0, 0.0]);
        let c = s.centroid(&frame, truth).unwrap();
        let err = ((c[0] - truth[0]).powi(2) + (c[1] - truth[1]).powi(2)).sqrt() * 55.0;
        // Ink alone (no colour weight) puts it about 1.2 pixels towards the neighbour.
        let plain = Subpixel {
            colour_sigma: 1e6,
            ..s
        }
        .centroid(&frame, truth)
        .unwrap();
        let plain_err =
            ((plain[0] - truth[0]).powi(2) + (plain[1] - truth[1]).powi(2)).sqrt() * 55.0;
        assert!(
            err < 0.5 && err < plain_err / 2.0,
            "{err} px against {plain_err}"
        );
    }

    #[test]
    fn no_ink_or_a_far_centroid_keeps_the_detector() {
        let view = View::new(110);
        let s = Subpixel::ball(
            AxisMap::IDENTITY,
            AxisMap {
                scale: [0.5, 0.5],
                offset: [0.1, -0.1],
            },
        );
        let frame = render_frame(&[[40.0, 40.0]], 6.0, view);
        // On white: the detector's position, through its map; a lost one likewise.
        let out = s.refine(&frame, &[[-0.6, 0.6], [0.5, -0.5]], &[0.2, 0.9], 0.45);
        assert_eq!(out[0], [0.5 * -0.6 + 0.1, 0.5 * 0.6 - 0.1]);
        assert_eq!(out[1], [0.5 * 0.5 + 0.1, 0.5 * -0.5 - 0.1]);
        assert!(colour_centroid(&frame, [5.0, 100.0], 6.0, 40.0, 3).is_none());
    }

    #[test]
    fn the_fit_recovers_the_renderers_camera() {
        // Rendered balls against their normalised world positions: the map is the camera's.
        let view = View::new(110);
        let s = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        let (mut inputs, mut targets) = (Vec::new(), Vec::new());
        for i in 0..40 {
            let p = [
                (i as f64 * 7.3) % 110.0 - 55.0,
                (i as f64 * 11.9) % 100.0 - 50.0,
            ];
            let frame = render_frame(&[p], 6.0, view);
            inputs.push(s.centroid(&frame, image_of(view, p)).unwrap());
            targets.push([(p[0] / 80.0) as f32, (-p[1] / 80.0) as f32]);
        }
        // One pair far off (a keypoint on another ball) is left out by the second fit.
        inputs.push([0.9, 0.9]);
        targets.push([-0.9, -0.9]);
        let m = fit_axis_map(&inputs, &targets).unwrap();
        // col = 0.706 x + 53.5 at 110 pixels: image = 0.012836 x - 0.018182, keypoint = x / 80.
        let (scale, offset) = (0.0125 / 0.012836, 0.018182 * 0.0125 / 0.012836);
        for a in 0..2 {
            assert!((m.scale[a] - scale as f32).abs() < 1e-3, "{m:?}");
            assert!((m.offset[a] - offset as f32).abs() < 1e-3, "{m:?}");
        }
        assert!(fit_axis_map(&inputs[..5], &targets[..5]).is_none());
    }

    #[test]
    fn settings_that_cannot_work_are_refused() {
        let good = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        assert!(good.validate().is_ok());
        for bad in [
            Subpixel {
                radius: 0.0,
                ..good
            },
            Subpixel {
                radius: f32::NAN,
                ..good
            },
            Subpixel {
                colour_sigma: -1.0,
                ..good
            },
            Subpixel {
                iterations: 0,
                ..good
            },
            Subpixel {
                image_to_keypoint: AxisMap {
                    scale: [0.0, 1.0],
                    offset: [0.0; 2],
                },
                ..good
            },
        ] {
            assert!(bad.validate().is_err(), "{bad:?}");
        }
    }
}
