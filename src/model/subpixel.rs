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
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::spares;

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
    /// A pixel's ink counts up to this share of its object's full ink (765 less the RGB sum
    /// of the object's colour) and no more: inside the object every pixel then weighs the
    /// same, so that a video codec's noise there moves nothing, while the antialiased rim
    /// keeps the sub-pixel position (the weight stays a function of the disk's coverage, so
    /// the centroid of a lone ball stays its centre). 0: ink as it is (checkpoints written
    /// before this existed, and the shipped Ball checkpoints: on their validation episodes
    /// 0.5 cut the error of keypoints from H.264 MP4 by a quarter but raised it on clean
    /// frames, and the graphs lost a point; see docs/training-notes.md).
    #[serde(default)]
    pub ink_saturation: f32,
    /// Colour distances (RGB levels) up to this count as the object's own colour; the
    /// weight's fall starts beyond it, so that a codec's colour noise inside the object moves
    /// nothing. 0: none (as [`Subpixel::ink_saturation`]).
    #[serde(default)]
    pub colour_dead_zone: f32,
    /// The object's colour followed over the video ([`Subpixel::refine_video`]): a keypoint
    /// whose heatmap lost its object, or whose centroid's colour is further than this (RGB
    /// levels) from its object's colour over the video (it sits on another ball), is searched
    /// for by that colour. None: each frame on its own.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub colour_tracking: Option<f32>,
    /// Each refined keypoint replaced by a least-squares quadratic in time through its
    /// centroids in up to this many consecutive refined frames on either side
    /// ([`Subpixel::refine_video`]): a ball moves smoothly over a few frames, a video codec's
    /// noise on its centroid does not. None: each centroid as found.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal_fit: Option<u32>,
    /// With [`Subpixel::temporal_fit`], each frame's half-width chosen (up to the
    /// temporal fit's) by the intersection of confidence intervals of this many noise
    /// deviations, the noise estimated from each track: a fit is widened while it stays
    /// within the noise of the narrower ones (docs/training-notes.md). Where the keypoints
    /// are clean (sharp frames, sub-pixel fits) or the motion bends (a collision, a rod
    /// pulling taut) the centroid stays as found; where a video codec's noise dominates the
    /// fit takes it out. None: one half-width everywhere.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal_fit_adaptive: Option<f32>,
    /// The degree of [`Subpixel::temporal_fit`]'s polynomials in time (2 to 4). None: 2, a
    /// quadratic. A quartic follows a ball's motion (an acceleration that changes as a spring
    /// stretches) over more frames before it bends away, so the adaptive fit keeps wider
    /// windows where a codec's noise dominates (docs/training-notes.md). With the adaptive
    /// fit, the narrowest window of degree `d` has `d / 2 + 1` frames on either side.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub temporal_fit_degree: Option<u32>,
    /// With [`Subpixel::colour_tracking`], every centroid of a keypoint on its object weighed
    /// by the object's colour over the video (the median) rather than by the colour of its
    /// frame's inkiest pixel under the keypoint: that one pixel carries a video codec's
    /// chroma noise, which then moves the weights of the whole disk from frame to frame.
    /// False: each frame's own colour (the shipped Ball checkpoints: on their validation
    /// episodes it cut the keypoint error from H.264 MP4 by 5% and the graphs lost three
    /// pairs of 500; see docs/training-notes.md).
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub steady_colour: bool,
    /// With [`Subpixel::colour_tracking`], a keypoint that doubles up on another keypoint's
    /// object is moved onto an object no keypoint covers, when the frames show one
    /// ([`Subpixel::refine_video`]): a perception with as many keypoints as the video has
    /// balls can put two on one ball and none on another (the 8-keypoint Ball perception in
    /// videos of eight balls), and the missed ball is still plain to see. False: keypoints
    /// stay where their heatmaps put them.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub cover_missed: bool,
    /// Each centroid (refined or found again) replaced by the centre of the disc that fits
    /// the pixels around it best in the least-squares sense ([`Subpixel::refine_video`]): a
    /// disc of the object's colour over the video and of its radius over the video (both
    /// medians), with an antialiased rim, on white. A centroid weighs the noise of every
    /// pixel inside the disc; the fit reads the position from the rim alone, where it is, so
    /// a video codec's noise moves it about half as much (docs/training-notes.md). False:
    /// the centroids as found.
    #[serde(default, skip_serializing_if = "std::ops::Not::not")]
    pub disc_fit: bool,
}

/// A keypoint is searched for again only when it was refined in at least this many frames
/// (its colour and ink are then known).
const RECOVERY_MIN_FRAMES: usize = 10;

/// A search for a lost keypoint succeeds when the ink of its object's colour around the
/// centroid is at least this share of the median ink where it was refined: less is a ball
/// leaving the picture or hidden, or nothing of that colour.
const RECOVERY_MIN_INK: f32 = 0.5;

/// An object no keypoint covers counts only when it is found in at least this share of the
/// frames ([`Subpixel::cover_missed`]): less is a ball passing the edge of the picture, or
/// two keypoints' balls overlapping.
const MISSED_MIN_SHARE: f32 = 0.5;

/// The widest [`Subpixel::temporal_fit`] (frames on either side): beyond this a quadratic no
/// longer follows a ball that bounces.
const MAX_TEMPORAL_FIT: u32 = 10;

/// A temporal fit needs at least this many centroids (a quadratic through three only passes
/// through them).
const TEMPORAL_FIT_MIN_FRAMES: usize = 4;

/// The degrees [`Subpixel::temporal_fit_degree`] may take: below a quadratic the fit cannot
/// follow an accelerating ball, above a quartic it follows the noise.
const MIN_TEMPORAL_FIT_DEGREE: u32 = 2;
const MAX_TEMPORAL_FIT_DEGREE: u32 = 4;

/// A keypoint's disc radius ([`Subpixel::disc_fit`]) is measured only in frames where no other
/// keypoint lies within this many refinement radii: a neighbour's rim would widen it.
const DISC_ISOLATION: f32 = 2.5;

/// At most this many frames measure a keypoint's disc radius.
const DISC_RADIUS_FRAMES: usize = 40;

/// The radius a disc's free-radius fit starts from, as a share of the refinement radius (the
/// Ball's 4.2 pixels of 6).
const DISC_START_RADIUS: f32 = 0.7;

/// A disc fit is kept when its centre lies within this many disc radii of the centroid.
const DISC_MAX_MOVE: f32 = 0.5;

/// Width (pixels) of a fitted disc's rim: the logistic `1 / (1 + exp(-(r - d) / w))` at
/// distance `d` from the centre follows the coverage of a pixel by an antialiased disc (a
/// ramp about one pixel wide) closely enough for its centre, and is smooth for Gauss-Newton.
const DISC_RIM_WIDTH: f32 = 0.35;

/// Gauss-Newton iterations of a disc fit (it converges in three or four from a centroid).
const DISC_FIT_ITERATIONS: usize = 8;

/// A disc fit has converged when a step moves its centre and radius by less than this
/// (pixels): far below a codec's noise on them (a tenth of a pixel).
const DISC_FIT_TOLERANCE: f64 = 1e-3;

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
            ink_saturation: 0.0,
            colour_dead_zone: 0.0,
            colour_tracking: Some(20.0),
            temporal_fit: None,
            temporal_fit_adaptive: None,
            temporal_fit_degree: None,
            steady_colour: false,
            cover_missed: false,
            disc_fit: false,
        }
    }

    /// Checks that the settings can work.
    pub fn validate(&self) -> Result<(), String> {
        let checks = [
            (
                self.radius.is_finite() && self.radius > 0.0 && self.radius <= 0.25,
                format!("a radius in (0, 0.25] of the frame, got {}", self.radius),
            ),
            (
                self.colour_sigma.is_finite() && self.colour_sigma > 0.0,
                format!("a colour sigma above 0, got {}", self.colour_sigma),
            ),
            (
                (1..=20).contains(&self.iterations),
                format!("1 to 20 iterations, got {}", self.iterations),
            ),
            (
                (0.0..=1.0).contains(&self.ink_saturation),
                format!("an ink saturation in [0, 1], got {}", self.ink_saturation),
            ),
            (
                (0.0..=255.0).contains(&self.colour_dead_zone),
                format!("a colour dead zone in [0, 255], got {}", self.colour_dead_zone),
            ),
            (
                self.colour_tracking
                    .is_none_or(|t| t.is_finite() && t > 0.0),
                format!(
                    "a colour-tracking tolerance above 0, got {:?}",
                    self.colour_tracking
                ),
            ),
            (
                self.temporal_fit
                    .is_none_or(|h| (1..=MAX_TEMPORAL_FIT).contains(&h)),
                format!(
                    "a temporal fit over 1 to {MAX_TEMPORAL_FIT} frames on either side, got {:?}",
                    self.temporal_fit
                ),
            ),
            (
                !self.steady_colour || self.colour_tracking.is_some(),
                "colour tracking for a steady colour (the colour over the video is the tracked one)"
                    .to_string(),
            ),
            (
                !self.cover_missed || self.colour_tracking.is_some(),
                "colour tracking to cover missed objects (a moved keypoint follows its new object's colour)"
                    .to_string(),
            ),
            (
                self.temporal_fit_adaptive.is_none_or(|g| {
                    self.temporal_fit.is_some() && g.is_finite() && g > 0.0 && g <= 10.0
                }),
                format!(
                    "a temporal fit to adapt, and a threshold in (0, 10] noise deviations, got {:?}",
                    self.temporal_fit_adaptive
                ),
            ),
            (
                self.temporal_fit_degree.is_none_or(|d| {
                    self.temporal_fit.is_some_and(|h| h > d / 2)
                        && (MIN_TEMPORAL_FIT_DEGREE..=MAX_TEMPORAL_FIT_DEGREE).contains(&d)
                }),
                format!(
                    "a temporal fit of at least degree / 2 + 1 frames on either side, and a \
                     degree of {MIN_TEMPORAL_FIT_DEGREE} to {MAX_TEMPORAL_FIT_DEGREE}, got \
                     degree {:?} over {:?}",
                    self.temporal_fit_degree, self.temporal_fit
                ),
            ),
            (
                self.image_to_keypoint.is_valid() && self.detector_to_keypoint.is_valid(),
                format!(
                    "maps with scales of 0.5 to 2 and offsets of at most 0.5, got {:?} and {:?}",
                    self.image_to_keypoint, self.detector_to_keypoint
                ),
            ),
        ];
        match checks.into_iter().find(|(ok, _)| !ok) {
            None => Ok(()),
            Some((_, need)) => Err(format!("sub-pixel refinement needs {need}")),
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
        let centroids = self.frame_centroids(frame, detected, spread, lost_spread);
        self.mapped(detected, &centroids)
    }

    /// Each keypoint's colour centroid in one frame where its heatmap found its object
    /// (`spread[k]` at most `lost_spread`) and the centroid lies within the radius.
    fn frame_centroids(
        &self,
        frame: &RgbImage,
        detected: &[[f32; 2]],
        spread: &[f32],
        lost_spread: f32,
    ) -> Vec<Option<Centroid>> {
        detected
            .iter()
            .zip(spread)
            .map(|(&p, &s)| {
                (s <= lost_spread)
                    .then(|| self.centroid_of(frame, p))
                    .flatten()
            })
            .collect()
    }

    /// [`Subpixel::refine`] on every frame of a video, and, with
    /// [`Subpixel::colour_tracking`], each keypoint's object followed by its colour: a lost
    /// keypoint's heatmap lands somewhere else, and a keypoint between two close balls may be
    /// refined onto the other one, but its object is mostly still there. The object's colour
    /// over the video is the median colour of the keypoint's refined frames; in a frame where
    /// the keypoint is lost, or its centroid's colour is further than the tolerance from that
    /// colour, it is searched for by that colour from where it was in the frame before, then
    /// from there moved on at its last velocity (or, without a frame before, from the line
    /// between the nearest frames where it was on its colour), and the search is kept when its
    /// centroid is within the radius of the start and carries at least half the ink the
    /// keypoint carried where it was refined. With
    /// [`Subpixel::temporal_fit`], each centroid (refined or found again) is then replaced by
    /// its local fit in time. Returns the keypoints and `recovered[t][k]`: whether keypoint
    /// `k` lost its object in frame `t` and was found again there.
    pub fn refine_video(
        &self,
        frames: &[RgbImage],
        detected: &[Vec<[f32; 2]>],
        spread: &[Vec<f32>],
        lost_spread: f32,
    ) -> (Vec<Vec<[f32; 2]>>, Vec<Vec<bool>>) {
        // Each frame's centroids are independent of the others': in parallel.
        let mut centroids: Vec<Vec<Option<Centroid>>> = frames
            .par_iter()
            .zip(detected.par_iter().zip(spread))
            .map(|(frame, (kp, sp))| self.frame_centroids(frame, kp, sp, lost_spread))
            .collect();
        let mut recovered: Vec<Vec<bool>> = spread.iter().map(|f| vec![false; f.len()]).collect();
        if let Some(tolerance) = self.colour_tracking {
            for k in 0..detected.first().map_or(0, Vec::len) {
                self.follow(
                    frames,
                    spread,
                    lost_spread,
                    (k, tolerance),
                    &mut centroids,
                    &mut recovered,
                );
            }
            if self.cover_missed {
                self.cover_missed_objects(
                    frames,
                    detected,
                    spread,
                    (lost_spread, tolerance),
                    &mut centroids,
                    &mut recovered,
                );
            }
        }
        if self.disc_fit {
            self.fit_discs(frames, &mut centroids);
        }
        if let Some(half) = self.temporal_fit {
            let fit = TimeFit {
                half: half as usize,
                degree: self.temporal_fit_degree.unwrap_or(2) as usize,
                adaptive: self.temporal_fit_adaptive,
            };
            for k in 0..detected.first().map_or(0, Vec::len) {
                fit_in_time(&mut centroids, k, fit);
            }
        }
        let keypoints = detected
            .iter()
            .zip(&centroids)
            .map(|(kp, c)| self.mapped(kp, c))
            .collect();
        (keypoints, recovered)
    }

    /// Moves each keypoint that doubles up on another keypoint's object onto an object no
    /// keypoint covers ([`Subpixel::cover_missed`]). A keypoint doubles up when its heatmap
    /// finds an object (median spread at most `lost_spread`) and its mean distance over the
    /// video to a sharper such keypoint is below [`spares::DUPLICATE_KEYPOINT_DISTANCE`]. In every frame the
    /// inkiest pixel farther than the radius from every covering keypoint seeds a centroid;
    /// an object found that way with a covered object's ink (at least [`RECOVERY_MIN_INK`] of
    /// their median) and one colour (within `tolerance` of the median over those frames), in
    /// at least [`MISSED_MIN_SHARE`] of the frames, becomes the keypoint's. It is then
    /// followed by its colour where the seed missed it ([`Subpixel::follow`]), and where it is
    /// not found at all the keypoint is held on the line between the nearest frames where it
    /// was, not left on the other object.
    fn cover_missed_objects(
        &self,
        frames: &[RgbImage],
        detected: &[Vec<[f32; 2]>],
        spread: &[Vec<f32>],
        (lost_spread, tolerance): (f32, f32),
        centroids: &mut [Vec<Option<Centroid>>],
        recovered: &mut [Vec<bool>],
    ) {
        let (frame_count, n) = (frames.len(), detected.first().map_or(0, Vec::len));
        if frame_count == 0 {
            return;
        }
        let at = |c: &[Vec<Option<Centroid>>], t: usize, k: usize| {
            c[t][k].map_or(detected[t][k], |c| c.at)
        };
        let positions: Vec<Vec<[f32; 2]>> = (0..frame_count)
            .map(|t| (0..n).map(|k| at(centroids, t, k)).collect())
            .collect();
        let mut covering = spares::distinct(&positions, spread, lost_spread);
        let mut doubles: Vec<usize> = spares::used(spread, lost_spread)
            .into_iter()
            .filter(|k| !covering.contains(k))
            .collect();
        doubles.sort_by(|&a, &b| {
            let median = |k| spares::median_spread(spread, k);
            median(a).total_cmp(&median(b)).then(a.cmp(&b))
        });
        let covered_ink: Vec<f32> = covering
            .iter()
            .flat_map(|&k| centroids.iter().filter_map(move |f| f[k].map(|c| c.ink)))
            .collect();
        if doubles.is_empty() || covered_ink.is_empty() {
            return;
        }
        let min_ink = RECOVERY_MIN_INK * median(covered_ink);
        let enough = |count: usize| {
            count >= RECOVERY_MIN_FRAMES && count as f32 >= MISSED_MIN_SHARE * frame_count as f32
        };
        for k in doubles {
            let found: Vec<Option<Centroid>> = (0..frame_count)
                .map(|t| {
                    let others: Vec<[f32; 2]> =
                        covering.iter().map(|&j| at(centroids, t, j)).collect();
                    self.uncovered_object(&frames[t], &others)
                        .filter(|c| c.ink >= min_ink)
                })
                .collect();
            let seen: Vec<Centroid> = found.iter().flatten().copied().collect();
            if !enough(seen.len()) {
                continue;
            }
            let colour: [f32; 3] =
                std::array::from_fn(|c| median(seen.iter().map(|s| s.colour[c]).collect()));
            let own = |c: &Centroid| colour_distance(c.colour, colour) <= tolerance;
            let found: Vec<Option<Centroid>> = found.into_iter().map(|c| c.filter(own)).collect();
            if !enough(found.iter().flatten().count()) {
                continue;
            }
            for (t, c) in found.into_iter().enumerate() {
                centroids[t][k] = c;
                recovered[t][k] = false;
            }
            self.follow(
                frames,
                spread,
                lost_spread,
                (k, tolerance),
                centroids,
                recovered,
            );
            hold_between(centroids, k, own);
            covering.push(k);
        }
    }

    /// The centroid of the object under the inkiest pixel of `frame` farther than the radius
    /// from every point of `covered` (image coordinates), kept when it lies at least
    /// [`spares::DUPLICATE_KEYPOINT_DISTANCE`] from each of them.
    fn uncovered_object(&self, frame: &RgbImage, covered: &[[f32; 2]]) -> Option<Centroid> {
        let (w, h) = (frame.width(), frame.height());
        let radius = self.radius * w as f32;
        let centres: Vec<[f32; 2]> = covered
            .iter()
            .map(|p| [to_pixel(p[0], w), to_pixel(p[1], h)])
            .collect();
        let mut best = (0.0f32, [0.0f32; 2]);
        for (col, row, p) in frame.enumerate_pixels() {
            let i = ink(p);
            let (x, y) = (col as f32, row as f32);
            if i > best.0
                && centres
                    .iter()
                    .all(|c| (c[0] - x).powi(2) + (c[1] - y).powi(2) > radius * radius)
            {
                best = (i, [to_image(x, w), to_image(y, h)]);
            }
        }
        if best.0 <= 0.0 {
            return None;
        }
        self.centroid_of(frame, best.1).filter(|c| {
            covered
                .iter()
                .all(|&p| distance(p, c.at) >= spares::DUPLICATE_KEYPOINT_DISTANCE)
        })
    }

    /// Follows keypoint `k`'s object by its colour (within `tolerance`) where it is lost or
    /// on another colour (see [`Subpixel::refine_video`]).
    fn follow(
        &self,
        frames: &[RgbImage],
        spread: &[Vec<f32>],
        lost_spread: f32,
        (k, tolerance): (usize, f32),
        centroids: &mut [Vec<Option<Centroid>>],
        recovered: &mut [Vec<bool>],
    ) {
        let seen: Vec<(usize, Centroid)> = centroids
            .iter()
            .enumerate()
            .filter_map(|(t, f)| f[k].map(|c| (t, c)))
            .collect();
        if seen.len() < RECOVERY_MIN_FRAMES {
            return;
        }
        let colour: [f32; 3] =
            std::array::from_fn(|c| median(seen.iter().map(|(_, s)| s.colour[c]).collect()));
        let min_ink = RECOVERY_MIN_INK * median(seen.iter().map(|(_, s)| s.ink).collect());
        let own = |c: &Centroid| colour_distance(c.colour, colour) <= tolerance;
        // Where the keypoint was on its object's colour: the anchors of the searches.
        let mut seen: Vec<(usize, Centroid)> = seen.into_iter().filter(|(_, c)| own(c)).collect();
        if seen.is_empty() {
            return;
        }
        if self.steady_colour {
            for (t, c) in seen.iter_mut() {
                if let Some(steady) = self.centroid_near(&frames[*t], c.at, colour) {
                    *c = steady;
                    centroids[*t][k] = Some(steady);
                }
            }
        }
        for t in 0..frames.len() {
            let lost = spread[t][k] > lost_spread;
            if !lost && centroids[t][k].as_ref().is_some_and(own) {
                continue;
            }
            let previous = t.checked_sub(1).and_then(|p| centroids[p][k]);
            let before = t.checked_sub(2).and_then(|p| centroids[p][k]);
            // From where it was in the frame before, then from where it would be had it kept
            // its velocity: a ball that moves a radius in a frame outruns the first search.
            // Without a previous frame: the line between the nearest refined frames.
            let starts = match previous {
                Some(p) => [Some(p.at), before.map(|b| extrapolated(b.at, p.at))],
                None => [between(&seen, t).map(|c| c.at), None],
            };
            let found = starts.into_iter().flatten().find_map(|start| {
                self.centroid_near(&frames[t], start, colour)
                    .filter(|found| found.ink >= min_ink)
            });
            if let Some(found) = found {
                centroids[t][k] = Some(found);
                recovered[t][k] = lost;
            }
        }
    }

    /// Replaces every centroid by the centre of its best-fitting disc ([`Subpixel::disc_fit`]).
    /// A keypoint's disc has its object's colour over the video (the median of its centroids'
    /// colours) and its radius over the video: the median of free-radius fits in up to
    /// [`DISC_RADIUS_FRAMES`] frames where no other keypoint's centroid lies within
    /// [`DISC_ISOLATION`] radii. Pixels nearer another keypoint's centroid than the disc's
    /// centre, or on that keypoint's disc, are left out of the fit. A fit that fails, or
    /// moves further than [`DISC_MAX_MOVE`] radii from the centroid (it slid onto something
    /// else), keeps the centroid; so does a keypoint refined in fewer than
    /// [`RECOVERY_MIN_FRAMES`] frames or never alone.
    fn fit_discs(&self, frames: &[RgbImage], centroids: &mut [Vec<Option<Centroid>>]) {
        let Some(first) = frames.first() else {
            return;
        };
        let (w, h) = (first.width(), first.height());
        let window = self.radius * w as f32;
        let pixel = |c: &Centroid| [to_pixel(c.at[0], w), to_pixel(c.at[1], h)];
        // Every keypoint's centroid in pixels, as found: the neighbours each fit keeps out.
        let found: Vec<Vec<Option<[f32; 2]>>> = centroids
            .iter()
            .map(|f| f.iter().map(|c| c.as_ref().map(pixel)).collect())
            .collect();
        let others = |t: usize, k: usize| -> Vec<[f32; 2]> {
            found[t]
                .iter()
                .enumerate()
                .filter(|&(j, _)| j != k)
                .filter_map(|(_, p)| *p)
                .collect()
        };
        for k in 0..found.first().map_or(0, Vec::len) {
            let seen: Vec<usize> = (0..frames.len())
                .filter(|&t| found[t][k].is_some())
                .collect();
            if seen.len() < RECOVERY_MIN_FRAMES {
                continue;
            }
            let colour: [f32; 3] = std::array::from_fn(|c| {
                median(
                    seen.iter()
                        .filter_map(|&t| centroids[t][k].map(|s| s.colour[c]))
                        .collect(),
                )
            });
            let alone: Vec<usize> = seen
                .iter()
                .copied()
                .filter(|&t| {
                    let p = found[t][k].expect("seen");
                    others(t, k)
                        .iter()
                        .all(|o| distance(*o, p) > DISC_ISOLATION * window)
                })
                .collect();
            let stride = alone.len().div_ceil(DISC_RADIUS_FRAMES).max(1);
            let sampled: Vec<usize> = alone.iter().copied().step_by(stride).collect();
            // Independent fits in parallel; the collect keeps frame order, so the median is
            // taken over the same list as one thread would make.
            let radii: Vec<f32> = sampled
                .par_iter()
                .filter_map(|&t| {
                    let p = found[t][k].expect("seen");
                    fit_disc(&frames[t], p, DISC_START_RADIUS * window, colour, &[], true)
                        .map(|(_, r)| r)
                })
                .filter(|r| (0.2 * window..=window).contains(r))
                .collect();
            if radii.is_empty() {
                continue;
            }
            let radius = median(radii);
            // The frames' fits are independent of each other: in parallel.
            let fitted: Vec<(usize, [f32; 2])> = seen
                .par_iter()
                .filter_map(|&t| {
                    let p = found[t][k].expect("seen");
                    let (c, _) = fit_disc(&frames[t], p, radius, colour, &others(t, k), false)?;
                    (distance(c, p) <= DISC_MAX_MOVE * radius).then_some((t, c))
                })
                .collect();
            for (t, c) in fitted {
                if let Some(centroid) = centroids[t][k].as_mut() {
                    centroid.at = [to_image(c[0], w), to_image(c[1], h)];
                }
            }
        }
    }

    /// Each keypoint in keypoint coordinates: its centroid through the image map where it has
    /// one, else the detector's position through the detector's map.
    fn mapped(&self, detected: &[[f32; 2]], centroids: &[Option<Centroid>]) -> Vec<[f32; 2]> {
        detected
            .iter()
            .zip(centroids)
            .map(|(&p, c)| match c {
                Some(c) => self.image_to_keypoint.apply(c.at),
                None => self.detector_to_keypoint.apply(p),
            })
            .collect()
    }

    /// The colour centroid (image coordinates) of the object under the detector's keypoint
    /// `p`, taken as a starting point in image coordinates; None when there is no ink or the
    /// centroid lies further than the radius from `p`.
    pub fn centroid(&self, frame: &RgbImage, p: [f32; 2]) -> Option<[f32; 2]> {
        self.centroid_of(frame, p).map(|c| c.at)
    }

    /// The centroid `[col, row]` (pixel centres at integers) of the pixels within the radius
    /// of `start` (pixel coordinates), weighted by their ink (saturated at
    /// [`Subpixel::ink_saturation`] of the object's) and by `exp(-d^2 / sigma^2)` of their
    /// colour's distance `d` to `colour` beyond the dead zone, `iterations` times from the
    /// previous centroid; with the last iteration's total weight (the ink of that colour
    /// there). None when no pixel weighs anything.
    fn centroid_of_colour(
        &self,
        frame: &RgbImage,
        start: [f32; 2],
        colour: [f32; 3],
    ) -> Option<([f32; 2], f32)> {
        let radius = self.radius * frame.width() as f32;
        let inv_sigma2 = 1.0 / (self.colour_sigma * self.colour_sigma);
        let full = 765.0 - colour.iter().sum::<f32>();
        let cap = if self.ink_saturation > 0.0 {
            self.ink_saturation * full
        } else {
            f32::INFINITY
        };
        let mut at = start;
        let mut total = 0.0f64;
        for _ in 0..self.iterations {
            let (mut sum, mut sx, mut sy) = (0.0f64, 0.0f64, 0.0f64);
            for_pixels_within(frame, at, radius, |p, col, row| {
                let d =
                    (colour_distance(p.0.map(f32::from), colour) - self.colour_dead_zone).max(0.0);
                let w = (ink(p).min(cap) * (-d * d * inv_sigma2).exp()) as f64;
                sum += w;
                sx += w * col as f64;
                sy += w * row as f64;
            });
            if sum <= 0.0 {
                return None;
            }
            at = [(sx / sum) as f32, (sy / sum) as f32];
            total = sum;
        }
        Some((at, total as f32))
    }

    /// The centroid under the detector's keypoint `p` (image coordinates), of the colour of
    /// the inkiest pixel there.
    fn centroid_of(&self, frame: &RgbImage, p: [f32; 2]) -> Option<Centroid> {
        let (w, h) = (frame.width(), frame.height());
        let start = [to_pixel(p[0], w), to_pixel(p[1], h)];
        let colour = object_colour(frame, start, self.radius * w as f32)?;
        self.centroid_near(frame, p, colour)
    }

    /// The centroid of `colour` from `start` (image coordinates), kept when it lies within
    /// the radius of the start.
    fn centroid_near(
        &self,
        frame: &RgbImage,
        start: [f32; 2],
        colour: [f32; 3],
    ) -> Option<Centroid> {
        let (w, h) = (frame.width(), frame.height());
        let px = [to_pixel(start[0], w), to_pixel(start[1], h)];
        let (c, ink) = self.centroid_of_colour(frame, px, colour)?;
        let moved = ((c[0] - px[0]).powi(2) + (c[1] - px[1]).powi(2)).sqrt();
        (moved <= self.radius * w as f32).then(|| Centroid {
            at: [to_image(c[0], w), to_image(c[1], h)],
            colour,
            ink,
        })
    }
}

/// A colour centroid found in a frame.
#[derive(Debug, Clone, Copy)]
struct Centroid {
    /// Image coordinates.
    at: [f32; 2],
    /// The object's colour (RGB levels).
    colour: [f32; 3],
    /// The colour-weighted ink around the centroid (see [`centroid_of_colour`]).
    ink: f32,
}

/// How [`fit_in_time`] fits a track: polynomials of `degree` in time over at most `half`
/// frames on either side, each frame's half-width chosen with `adaptive`
/// ([`Subpixel::temporal_fit_adaptive`]) or `half` everywhere.
#[derive(Debug, Clone, Copy)]
struct TimeFit {
    half: usize,
    degree: usize,
    adaptive: Option<f32>,
}

/// Replaces keypoint `k`'s centroid in every frame by the value there of the least-squares
/// polynomial in time through its centroids in the run of consecutive frames with one, at
/// most `fit.half` frames on either side (a frame without a centroid ends the run: the ball
/// was lost or hidden there, and what is on the other side may be another object). Runs
/// shorter than [`TEMPORAL_FIT_MIN_FRAMES`], or than the polynomial's coefficients and one
/// more, are kept as found. The fit reads only found centroids.
///
/// With `fit.adaptive` (a threshold `g`) each frame and axis gets its own half-width, by the
/// intersection of confidence intervals: the centroid itself with `g` times the track's
/// noise `sigma` on either side, then the fits of the narrowest half-width
/// (`degree / 2 + 1`) and wider up to `half`, each with `g * sigma * sqrt(leverage)` (its own
/// deviation under noise); the widest fit whose interval still meets all the narrower ones
/// is kept. Where the motion bends faster than the noise can hide (a collision, a rod
/// pulling taut, or any motion seen without noise) the intervals part at once and the
/// centroid stays as found.
fn fit_in_time(centroids: &mut [Vec<Option<Centroid>>], k: usize, fit: TimeFit) {
    let found: Vec<Option<[f32; 2]>> = centroids.iter().map(|f| f[k].map(|c| c.at)).collect();
    let noise = fit
        .adaptive
        .map(|_| std::array::from_fn::<_, 2, _>(|a| track_noise(&found, a)));
    let widths: Vec<usize> = match fit.adaptive {
        Some(_) => (fit.degree / 2 + 1..=fit.half).collect(),
        None => vec![fit.half],
    };
    for t in 0..found.len() {
        let Some(at) = found[t] else {
            continue;
        };
        let fits: Vec<[(f64, f64); 2]> = widths
            .iter()
            .filter_map(|&h| fit_around(&found, t, h, fit.degree))
            .collect();
        let fitted: [f64; 2] = std::array::from_fn(|a| {
            let raw = at[a] as f64;
            match (fit.adaptive, noise.and_then(|n| n[a])) {
                (None, _) => fits.last().map_or(raw, |f| f[a].0),
                (Some(_), None) => raw,
                (Some(g), Some(sigma)) => {
                    // The interval of the centroid itself (leverage 1), then each fit's.
                    let band = g as f64 * sigma;
                    let (mut lo, mut hi, mut best) = (raw - band, raw + band, raw);
                    for f in &fits {
                        let (v, leverage) = f[a];
                        let r = band * leverage.max(0.0).sqrt();
                        let (l, h) = (lo.max(v - r), hi.min(v + r));
                        if l > h {
                            break;
                        }
                        (lo, hi, best) = (l, h, v);
                    }
                    best
                }
            }
        });
        if let Some(c) = centroids[t][k].as_mut() {
            c.at = fitted.map(|v| v as f32);
        }
    }
}

/// The least-squares polynomials of `degree` (value, leverage) at frame `t` per axis through
/// the found centroids of the run of consecutive found frames around it, at most `half` on
/// either side; None when the run is shorter than [`TEMPORAL_FIT_MIN_FRAMES`] or than
/// `degree + 2` frames (a fit through as many points as coefficients only passes through
/// them), or the fit is singular.
fn fit_around(
    found: &[Option<[f32; 2]>],
    t: usize,
    half: usize,
    degree: usize,
) -> Option<[(f64, f64); 2]> {
    let mut lo = t;
    while lo > 0 && found[lo - 1].is_some() && t - lo < half {
        lo -= 1;
    }
    let mut hi = t;
    while hi + 1 < found.len() && found[hi + 1].is_some() && hi - t < half {
        hi += 1;
    }
    if hi + 1 - lo < TEMPORAL_FIT_MIN_FRAMES.max(degree + 2) {
        return None;
    }
    let run: Vec<(f64, [f32; 2])> = (lo..=hi)
        .filter_map(|s| found[s].map(|p| (s as f64 - t as f64, p)))
        .collect();
    let axis = |a: usize| {
        let points: Vec<(f64, f64)> = run.iter().map(|(dt, p)| (*dt, p[a] as f64)).collect();
        polynomial_at_zero(&points, degree)
    };
    let (x, y) = (axis(0)?, axis(1)?);
    Some([x, y])
}

/// A track's noise along `axis` (its deviation per frame): the median absolute fourth
/// difference over runs of five consecutive found frames, divided by `sqrt(70)` (the fourth
/// difference of independent noise of deviation `sigma` has deviation `sqrt(70) sigma`) and
/// by 0.6745 (the median absolute value of a unit normal). A fourth difference of smooth
/// motion is small, and the median passes over the few frames of a collision. None with
/// fewer than [`TEMPORAL_FIT_MIN_FRAMES`] such runs.
fn track_noise(found: &[Option<[f32; 2]>], axis: usize) -> Option<f64> {
    let differences: Vec<f32> = found
        .windows(5)
        .filter_map(|w| {
            let v: Vec<f64> = w
                .iter()
                .map(|p| p.map(|p| p[axis] as f64))
                .collect::<Option<_>>()?;
            Some((v[0] - 4.0 * v[1] + 6.0 * v[2] - 4.0 * v[3] + v[4]).abs() as f32)
        })
        .collect();
    (differences.len() >= TEMPORAL_FIT_MIN_FRAMES)
        .then(|| median(differences) as f64 / 70f64.sqrt() / 0.6745)
}

/// The value at 0 of the least-squares polynomial of `degree` through `points` (time,
/// value), and the fit's leverage there (how much of a point's own value at time 0 the fit
/// carries: the first diagonal element of the inverse normal matrix); None when the times do
/// not determine one (fewer than `degree + 1` distinct).
fn polynomial_at_zero(points: &[(f64, f64)], degree: usize) -> Option<(f64, f64)> {
    // Normal equations: sum over points of t^(i+j) times the coefficients equals the sum of
    // t^i y. The value at 0 is the first coefficient; the leverage is the first element of
    // the solution for the first unit vector. Times are frames (at most tens), so the powers
    // stay well within f64.
    let n = degree + 1;
    let mut moments = vec![0.0f64; 2 * n - 1];
    let mut rhs = vec![0.0f64; n];
    for &(t, y) in points {
        let mut p = 1.0;
        for (i, m) in moments.iter_mut().enumerate() {
            *m += p;
            if i < n {
                rhs[i] += p * y;
            }
            p *= t;
        }
    }
    let normal: Vec<Vec<f64>> = (0..n).map(|i| moments[i..i + n].to_vec()).collect();
    let mut unit = vec![0.0; n];
    unit[0] = 1.0;
    let solution = solve_spd(normal, [rhs, unit])?;
    Some((solution[0][0], solution[1][0]))
}

/// The solutions of `a x = b` for both right-hand sides by Cholesky's method (`a` symmetric
/// positive definite, as normal equations are); None when `a` is singular or nearly so.
fn solve_spd(mut a: Vec<Vec<f64>>, mut b: [Vec<f64>; 2]) -> Option<[Vec<f64>; 2]> {
    let n = a.len();
    let scale = a[0][0].abs().max(1.0);
    for j in 0..n {
        let d = a[j][j] - (0..j).map(|k| a[j][k] * a[j][k]).sum::<f64>();
        if !(d.is_finite() && d > 1e-10 * scale) {
            return None;
        }
        a[j][j] = d.sqrt();
        for i in j + 1..n {
            a[i][j] = (a[i][j] - (0..j).map(|k| a[i][k] * a[j][k]).sum::<f64>()) / a[j][j];
        }
    }
    for x in b.iter_mut() {
        // L y = b, then L^T x = y.
        for i in 0..n {
            x[i] = (x[i] - (0..i).map(|k| a[i][k] * x[k]).sum::<f64>()) / a[i][i];
        }
        for i in (0..n).rev() {
            x[i] = (x[i] - (i + 1..n).map(|k| a[k][i] * x[k]).sum::<f64>()) / a[i][i];
        }
    }
    Some(b)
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

/// How far from white a pixel is (765 less its RGB sum).
fn ink(p: &image::Rgb<u8>) -> f32 {
    (765.0 - p.0.iter().map(|&c| c as f32).sum::<f32>()).max(0.0)
}

/// RGB distance of two colours (levels).
fn colour_distance(a: [f32; 3], b: [f32; 3]) -> f32 {
    a.iter()
        .zip(&b)
        .map(|(x, y)| (x - y).powi(2))
        .sum::<f32>()
        .sqrt()
}

/// Euclidean distance of two points.
fn distance(a: [f32; 2], b: [f32; 2]) -> f32 {
    ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
}

/// The median of `v` (its upper middle value); `v` must not be empty.
fn median(mut v: Vec<f32>) -> f32 {
    v.sort_by(f32::total_cmp);
    v[v.len() / 2]
}

/// The least-squares fit of a disc of `colour` on white with an antialiased rim
/// ([`DISC_RIM_WIDTH`]) to the pixels of `frame` within its radius plus 2.5 pixels, by
/// Gauss-Newton from centre `start` (pixel coordinates) and `radius`: the centre, and with
/// `free_radius` the radius too (else it stays `radius`). Pixels nearer a point of `others`
/// (pixel coordinates: the centres of other objects) than the disc's centre, or within
/// `radius` plus a pixel of one, belong to that object and are left out. None when too few
/// pixels remain, the equations are singular, or the fit leaves the finite or shrinks below
/// half a pixel; after [`DISC_FIT_ITERATIONS`] without converging, the last estimate.
fn fit_disc(
    frame: &RgbImage,
    start: [f32; 2],
    radius: f32,
    colour: [f32; 3],
    others: &[[f32; 2]],
    free_radius: bool,
) -> Option<([f32; 2], f32)> {
    // Only objects near enough to own a pixel of the fit's window matter: the window reaches
    // 2.5 pixels past the rim, and each iteration moves the centre by at most sqrt(2) pixels
    // and the radius by at most one.
    let iterations = DISC_FIT_ITERATIONS as f32;
    let widest = radius + iterations + 2.5;
    let reach = 2.0 * widest + radius + 1.0 + std::f32::consts::SQRT_2 * iterations;
    let others: Vec<[f32; 2]> = others
        .iter()
        .copied()
        .filter(|o| distance(*o, start) <= reach)
        .collect();
    let contrast = colour.map(|c| (c - 255.0) as f64);
    // The channels share the disc's cover: their Jacobians are the cover's gradient times
    // each channel's contrast, so the normal equations sum the contrasts' squares once.
    let contrast2: f64 = contrast.iter().map(|k| k * k).sum();
    let own = (radius as f64 + 1.0).powi(2);
    let (mut c, mut r) = ([start[0] as f64, start[1] as f64], radius as f64);
    let width = DISC_RIM_WIDTH as f64;
    let params = if free_radius { 3 } else { 2 };
    for _ in 0..DISC_FIT_ITERATIONS {
        let mut jtj = [[0.0f64; 3]; 3];
        let mut jtr = [0.0f64; 3];
        let mut pixels = 0usize;
        let centre = [c[0] as f32, c[1] as f32];
        for_pixels_within(frame, centre, r as f32 + 2.5, |p, col, row| {
            let (x, y) = (col as f64, row as f64);
            let (dx, dy) = (x - c[0], y - c[1]);
            let d2 = dx * dx + dy * dy;
            let theirs = others.iter().any(|o| {
                let e2 = (x - o[0] as f64).powi(2) + (y - o[1] as f64).powi(2);
                e2 <= d2 || e2 <= own
            });
            if theirs {
                return;
            }
            let d = d2.sqrt().max(1e-6);
            let cover = 1.0 / (1.0 + (-(r - d) / width).exp());
            let slope = cover * (1.0 - cover) / width;
            // d cover / d (cx, cy, r).
            let grad = [slope * dx / d, slope * dy / d, slope];
            // Sum over channels of contrast x residual (pixel less white less cover x contrast).
            let weighted: f64 = contrast
                .iter()
                .zip(p.0)
                .map(|(k, v)| k * (v as f64 - 255.0 - cover * k))
                .sum();
            for a in 0..params {
                jtr[a] += grad[a] * weighted;
                for b in 0..params {
                    jtj[a][b] += grad[a] * grad[b] * contrast2;
                }
            }
            pixels += 1;
        });
        if pixels < 8 {
            return None;
        }
        let step = solve(&jtj, &jtr, params)?;
        let step = step.map(|s| s.clamp(-1.0, 1.0));
        c = [c[0] + step[0], c[1] + step[1]];
        r += step[2];
        if !(c[0].is_finite() && c[1].is_finite() && r > 0.5) {
            return None;
        }
        if step.iter().all(|s| s.abs() < DISC_FIT_TOLERANCE) {
            return Some(([c[0] as f32, c[1] as f32], r as f32));
        }
    }
    Some(([c[0] as f32, c[1] as f32], r as f32))
}

/// The determinant of a 3 x 3 matrix.
fn det3(m: [[f64; 3]; 3]) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

/// The solution of the first `n` (2 or 3) normal equations `a x = b` by Cramer's rule; the
/// rest of `x` is 0. None when they are singular.
fn solve(a: &[[f64; 3]; 3], b: &[f64; 3], n: usize) -> Option<[f64; 3]> {
    let det = |m: [[f64; 3]; 3]| {
        if n == 2 {
            m[0][0] * m[1][1] - m[0][1] * m[1][0]
        } else {
            det3(m)
        }
    };
    let d = det(*a);
    let scale = (0..n).map(|i| a[i][i]).product::<f64>();
    if !(d.is_finite() && d.abs() > 1e-12 * scale.abs().max(1e-300)) {
        return None;
    }
    let mut x = [0.0f64; 3];
    for (i, xi) in x.iter_mut().enumerate().take(n) {
        let mut m = *a;
        for (row, bi) in m.iter_mut().zip(b) {
            row[i] = *bi;
        }
        *xi = det(m) / d;
    }
    Some(x)
}

/// Keypoint `k`'s centroids in frames where it has none on its object (`own`) set on the
/// line between the nearest frames where it has ([`between`]).
fn hold_between(
    centroids: &mut [Vec<Option<Centroid>>],
    k: usize,
    own: impl Fn(&Centroid) -> bool,
) {
    let on: Vec<(usize, Centroid)> = centroids
        .iter()
        .enumerate()
        .filter_map(|(t, f)| f[k].filter(&own).map(|c| (t, c)))
        .collect();
    for (t, frame) in centroids.iter_mut().enumerate() {
        if !frame[k].as_ref().is_some_and(&own) {
            frame[k] = between(&on, t);
        }
    }
}

/// Where a point at `before` and then `last`, a frame apart, is a frame later at the same
/// velocity.
fn extrapolated(before: [f32; 2], last: [f32; 2]) -> [f32; 2] {
    [2.0 * last[0] - before[0], 2.0 * last[1] - before[1]]
}

/// The centroid at frame `t` on the line between the nearest frames of `found` (frame,
/// centroid; in order of frames) before and after it, held at the first or last of them, with
/// the other fields of the one before (or after, at the start). None when `found` is empty.
fn between(found: &[(usize, Centroid)], t: usize) -> Option<Centroid> {
    let after = found.partition_point(|(f, _)| *f < t);
    match (after.checked_sub(1).map(|i| found[i]), found.get(after)) {
        (Some((a, p)), Some(&(b, q))) => {
            let w = (t - a) as f32 / (b - a) as f32;
            Some(Centroid {
                at: [
                    p.at[0] + w * (q.at[0] - p.at[0]),
                    p.at[1] + w * (q.at[1] - p.at[1]),
                ],
                ..p
            })
        }
        (Some((_, p)), None) => Some(p),
        (None, Some(&(_, q))) => Some(q),
        (None, None) => None,
    }
}

/// The colour of the object at `start` (pixel coordinates): its inkiest pixel within 3 pixels
/// (the keypoint sits on it). None when there is no ink there.
fn object_colour(frame: &RgbImage, start: [f32; 2], radius: f32) -> Option<[f32; 3]> {
    let mut best = (0.0f32, [0.0f32; 3]);
    for_pixels_within(frame, start, 3.0_f32.min(radius), |p, _, _| {
        let i = ink(p);
        if i > best.0 {
            best = (i, p.0.map(f32::from));
        }
    });
    (best.0 > 0.0).then_some(best.1)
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
        assert!(s
            .centroid(&frame, [to_image(5.0, 110), to_image(100.0, 110)])
            .is_none());
    }

    /// Pixel distance of two points in image coordinates of a 110-pixel frame.
    fn px_error(a: [f32; 2], b: [f32; 2]) -> f32 {
        ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt() * 55.0
    }

    #[test]
    fn saturated_weights_steady_the_centroid_on_compressed_frames() {
        // A JPEG round trip of 4:2:0 frames (what `--augment-codec` trains on) at the quality
        // of an H.264 MP4 at ffmpeg's defaults: saturated weights against plain ink and colour
        // weights (the shipped ones).
        let view = View::new(110);
        let plain = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        let saturated = Subpixel {
            ink_saturation: 0.5,
            colour_dead_zone: 15.0,
            ..plain
        };
        let how = crate::train::codec::Degradation {
            quality: 50,
            blur_sigma: 0.0,
        };
        let (mut e_saturated, mut e_plain) = (0.0f32, 0.0f32);
        for i in 0..30 {
            let p = [
                (i as f64 * 7.37) % 100.0 - 50.0,
                (i as f64 * 5.91) % 90.0 - 45.0,
            ];
            let frame = render_frame(&[[70.0, 70.0], [-70.0, -70.0], p], 6.0, view);
            let frame = crate::train::codec::degrade(&frame, how);
            let truth = image_of(view, p);
            e_saturated += px_error(saturated.centroid(&frame, truth).unwrap(), truth).powi(2);
            e_plain += px_error(plain.centroid(&frame, truth).unwrap(), truth).powi(2);
        }
        let (rms_saturated, rms_plain) = ((e_saturated / 30.0).sqrt(), (e_plain / 30.0).sqrt());
        assert!(
            rms_saturated < 0.8 * rms_plain,
            "{rms_saturated} px rms against {rms_plain}"
        );
    }

    #[test]
    fn a_keypoint_follows_its_balls_colour_where_its_heatmap_fails() {
        // Ball 0 (royal blue) moves right past ball 1 (tomato), which stays put; then leaves
        // the picture. The detector loses ball 0 in frames 8-11 (its heatmap lands on ball 1)
        // and puts it on ball 1 in frame 15 with a sharp heatmap.
        let view = View::new(110);
        let s = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        let path = |t: usize| -> [f64; 2] {
            if t >= 18 {
                [200.0, 0.0]
            } else {
                [-40.0 + 3.0 * t as f64, 5.0]
            }
        };
        let still = [20.0, -10.0];
        let (mut frames, mut detected, mut spread) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..20 {
            frames.push(render_frame(&[path(t), still], 6.0, view));
            let wrong = matches!(t, 8..=11 | 15) || t >= 18;
            let k0 = if wrong {
                image_of(view, still)
            } else {
                image_of(view, path(t))
            };
            detected.push(vec![k0, image_of(view, still)]);
            let lost = matches!(t, 8..=11) || t >= 18;
            spread.push(vec![if lost { 0.9 } else { 0.2 }, 0.2]);
        }
        let (kp, recovered) = s.refine_video(&frames, &detected, &spread, 0.45);
        for t in 0..18 {
            let err = px_error(kp[t][0], image_of(view, path(t)));
            assert!(err < 0.2, "frame {t}: {err} px off");
            assert_eq!(recovered[t][0], matches!(t, 8..=11), "frame {t}");
            assert!(px_error(kp[t][1], image_of(view, still)) < 0.2);
        }
        // Gone from the picture: not found, so left lost (the detector's position).
        for t in 18..20 {
            assert!(!recovered[t][0]);
            assert_eq!(kp[t][0], detected[t][0]);
        }
        // Frame by frame, the lost frames keep the detector's position and frame 15 sits on
        // ball 1.
        let alone = Subpixel {
            colour_tracking: None,
            ..s
        };
        let (kp, recovered) = alone.refine_video(&frames, &detected, &spread, 0.45);
        assert!(recovered.iter().flatten().all(|r| !r));
        assert_eq!(kp[9][0], detected[9][0]);
        assert!(px_error(kp[15][0], image_of(view, still)) < 0.5);
    }

    #[test]
    fn a_lost_keypoint_is_found_again_on_a_ball_faster_than_its_radius() {
        // Ball 0 crosses the picture at 10 world units (7.1 px) a frame, further than the
        // 6 px search radius; the detector loses it in frames 6-8 (its heatmap on ball 1).
        let view = View::new(110);
        let s = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        let path = |t: usize| -> [f64; 2] { [-70.0 + 10.0 * t as f64, 20.0] };
        let still = [0.0, -30.0];
        let (mut frames, mut detected, mut spread) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..15 {
            frames.push(render_frame(&[path(t), still], 6.0, view));
            let lost = matches!(t, 6..=8);
            let k0 = image_of(view, if lost { still } else { path(t) });
            detected.push(vec![k0, image_of(view, still)]);
            spread.push(vec![if lost { 0.9 } else { 0.2 }, 0.2]);
        }
        let (kp, recovered) = s.refine_video(&frames, &detected, &spread, 0.45);
        for t in 0..15 {
            let err = px_error(kp[t][0], image_of(view, path(t)));
            assert!(err < 0.2, "frame {t}: {err} px off");
            assert_eq!(recovered[t][0], matches!(t, 6..=8), "frame {t}");
        }
    }

    #[test]
    fn a_keypoint_doubling_up_moves_to_the_ball_no_keypoint_covers() {
        // Keypoints 0 and 2 both sit on ball 0; ball 2 has none. Ball 2 leaves the picture
        // from frame 24 on.
        let view = View::new(110);
        let s = Subpixel {
            cover_missed: true,
            ..Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY)
        };
        let ball0 = |t: usize| [-40.0 + 2.0 * t as f64, 5.0];
        let ball1 = [20.0, -30.0];
        let ball2 = |t: usize| -> [f64; 2] {
            if t >= 24 {
                [200.0, 0.0]
            } else {
                [30.0 - 1.5 * t as f64, 40.0 - t as f64]
            }
        };
        let (mut frames, mut detected, mut spread) = (Vec::new(), Vec::new(), Vec::new());
        for t in 0..30 {
            frames.push(render_frame(&[ball0(t), ball1, ball2(t)], 6.0, view));
            let on0 = image_of(view, ball0(t));
            detected.push(vec![on0, image_of(view, ball1), [on0[0] + 0.01, on0[1]]]);
            spread.push(vec![0.2, 0.2, 0.25]);
        }
        let (kp, _) = s.refine_video(&frames, &detected, &spread, 0.45);
        for (t, f) in kp.iter().enumerate().take(24) {
            assert!(px_error(f[2], image_of(view, ball2(t))) < 0.2, "frame {t}");
            assert!(px_error(f[0], image_of(view, ball0(t))) < 0.2, "frame {t}");
            assert!(px_error(f[1], image_of(view, ball1)) < 0.2, "frame {t}");
        }
        // Gone from the picture: held where it was last found, not put back on ball 0.
        for (t, f) in kp.iter().enumerate().skip(24) {
            assert_eq!(f[2], kp[23][2], "frame {t}");
        }
        // Without the option the keypoint stays on ball 0.
        let stay = Subpixel {
            cover_missed: false,
            ..s
        };
        let (kp, _) = stay.refine_video(&frames, &detected, &spread, 0.45);
        assert!(px_error(kp[10][2], image_of(view, ball0(10))) < 0.2);
        // With nothing uncovered to go to, the keypoints stay as they are.
        let two: Vec<RgbImage> = (0..30)
            .map(|t| render_frame(&[ball0(t), ball1], 6.0, view))
            .collect();
        assert_eq!(
            s.refine_video(&two, &detected, &spread, 0.45),
            stay.refine_video(&two, &detected, &spread, 0.45)
        );
    }

    #[test]
    fn a_quadratic_is_its_own_fit_and_noise_is_averaged_out() {
        let q = |t: f64| 0.3 - 0.02 * t + 0.004 * t * t;
        let exact: Vec<(f64, f64)> = (-3..=2).map(|t| (t as f64, q(t as f64))).collect();
        assert!((polynomial_at_zero(&exact, 2).unwrap().0 - 0.3).abs() < 1e-12);
        // Alternating noise of 0.01 on 7 points: the fit at 0 is off by 5/21 of it.
        let noisy: Vec<(f64, f64)> = (-3..=3)
            .map(|t| {
                (
                    t as f64,
                    q(t as f64) + if t % 2 == 0 { 0.01 } else { -0.01 },
                )
            })
            .collect();
        assert!((polynomial_at_zero(&noisy, 2).unwrap().0 - 0.3).abs() < 0.003);
        // Two distinct times do not determine a quadratic.
        assert!(polynomial_at_zero(&[(0.0, 1.0), (1.0, 2.0), (1.0, 2.5)], 2).is_none());
    }

    #[test]
    fn a_quartic_is_its_own_fit_with_the_leverage_of_its_smoothing_weights() {
        let q = |t: f64| 0.3 - 0.02 * t + 0.004 * t * t - 3e-4 * t.powi(3) + 2e-5 * t.powi(4);
        let exact: Vec<(f64, f64)> = (-6..=4).map(|t| (t as f64, q(t as f64))).collect();
        let (v, _) = polynomial_at_zero(&exact, 4).unwrap();
        assert!((v - 0.3).abs() < 1e-10, "{v}");
        // The centre weight of the 11-point quartic (Savitzky-Golay) is 143/429, that of the
        // 7-point quadratic 7/21: both a third.
        let around = |h: i32| -> Vec<(f64, f64)> { (-h..=h).map(|t| (t as f64, 0.0)).collect() };
        let (_, quartic) = polynomial_at_zero(&around(5), 4).unwrap();
        let (_, quadratic) = polynomial_at_zero(&around(3), 2).unwrap();
        assert!((quartic - 1.0 / 3.0).abs() < 1e-9 && (quadratic - 1.0 / 3.0).abs() < 1e-9);
        // Four distinct times do not determine a quartic.
        let four: Vec<(f64, f64)> = [0.0, 1.0, 2.0, 3.0, 3.0, 0.0]
            .iter()
            .map(|&t| (t, t))
            .collect();
        assert!(polynomial_at_zero(&four, 4).is_none());
    }

    #[test]
    fn an_adaptive_quartic_follows_a_swinging_ball_over_wider_windows() {
        // A ball on a spring (a sine of period 40 frames) seen through noise of 0.05: a
        // quadratic bends away from it over fewer frames than a quartic.
        let x = |t: f64| 10.0 + 6.0 * (t * std::f64::consts::TAU / 40.0).sin();
        let noisy = noisy_track(200, x, 0.05);
        let fitted = |degree: usize| {
            let mut track = noisy.clone();
            let fit = TimeFit {
                half: 10,
                degree,
                adaptive: Some(1.0),
            };
            fit_in_time(&mut track, 0, fit);
            track_rms(&track, x, 10..190)
        };
        let (raw, quadratic, quartic) = (track_rms(&noisy, x, 10..190), fitted(2), fitted(4));
        assert!(
            quartic < 0.9 * quadratic && quadratic < raw,
            "quartic {quartic}, quadratic {quadratic}, as found {raw}"
        );
    }

    #[test]
    fn the_temporal_fit_stays_within_runs_of_found_frames() {
        let centroid = |x: f32| {
            Some(Centroid {
                at: [x, -x],
                colour: [0.0; 3],
                ink: 1.0,
            })
        };
        // Frames 0-5 on a line with noise, frame 6 lost, frames 7-9 far away (another object
        // after the gap), frame 10 lost, frames 11-12 a run of two.
        let noise = [0.02, -0.02, 0.02, -0.02, 0.02, -0.02];
        let mut frames: Vec<Vec<Option<Centroid>>> = (0..6)
            .map(|t| vec![centroid(0.1 * t as f32 + noise[t])])
            .collect();
        frames.push(vec![None]);
        frames.extend((7..10).map(|t| vec![centroid(5.0 + 0.1 * t as f32)]));
        frames.push(vec![None]);
        frames.extend((11..13).map(|t| vec![centroid(0.1 * t as f32)]));
        let before = frames.clone();
        fit_in_time(&mut frames, 0, quadratic(3, None));
        for t in 0..6 {
            let x = frames[t][0].unwrap().at;
            let err = (x[0] - 0.1 * t as f32).abs();
            // A tenth of the noise inside the run, 0.6 of it at its ends (four frames there).
            let share = if t == 0 || t == 5 { 0.65 } else { 0.15 };
            assert!(err < share * noise[t].abs(), "frame {t}: {x:?}");
            assert_eq!(x[1], -x[0]);
        }
        // Runs of three and two are kept as found, the lost frames stay lost.
        for t in 6..13 {
            assert_eq!(
                frames[t][0].map(|c| c.at),
                before[t][0].map(|c| c.at),
                "{t}"
            );
        }
    }

    /// The quadratic fit over `half` frames on either side.
    fn quadratic(half: usize, adaptive: Option<f32>) -> TimeFit {
        TimeFit {
            half,
            degree: 2,
            adaptive,
        }
    }

    /// A track of one keypoint (x and y the same) from `x(t)` plus `noise` times a
    /// deterministic stand-in for unit normal noise (a sum of 12 uniforms less 6).
    fn noisy_track(
        frames: usize,
        x: impl Fn(f64) -> f64,
        noise: f64,
    ) -> Vec<Vec<Option<Centroid>>> {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut uniform = move || {
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state >> 11) as f64 / (1u64 << 53) as f64
        };
        (0..frames)
            .map(|t| {
                let v =
                    (x(t as f64) + noise * ((0..12).map(|_| uniform()).sum::<f64>() - 6.0)) as f32;
                vec![Some(Centroid {
                    at: [v, v],
                    colour: [0.0; 3],
                    ink: 1.0,
                })]
            })
            .collect()
    }

    /// RMS of a track's x against `x(t)` over `frames`.
    fn track_rms(
        track: &[Vec<Option<Centroid>>],
        x: impl Fn(f64) -> f64,
        frames: std::ops::Range<usize>,
    ) -> f64 {
        let n = frames.len() as f64;
        (frames
            .map(|t| (track[t][0].unwrap().at[0] as f64 - x(t as f64)).powi(2))
            .sum::<f64>()
            / n)
            .sqrt()
    }

    #[test]
    fn a_tracks_noise_is_read_from_its_fourth_differences() {
        // Smooth motion with noise of 0.05, and without: the motion itself adds little.
        let x = |t: f64| 0.3 * t - 0.004 * t * t + 0.5 * (t / 9.0).sin();
        for noise in [0.05, 0.01] {
            let track = noisy_track(150, x, noise);
            let found: Vec<Option<[f32; 2]>> = track.iter().map(|f| f[0].map(|c| c.at)).collect();
            let sigma = track_noise(&found, 0).unwrap();
            assert!((sigma / noise - 1.0).abs() < 0.25, "{sigma} for {noise}");
        }
        let found = vec![Some([0.0f32; 2]), None, Some([0.0; 2])];
        assert_eq!(track_noise(&found, 0), None);
    }

    #[test]
    fn an_adaptive_temporal_fit_takes_noise_out_and_keeps_a_bounce() {
        // A ball falling onto a floor at frame 60 and bouncing back (a kink in its track).
        let x = |t: f64| -> f64 { 20.0 - 0.4 * (t - 60.0).abs() - 0.002 * (t - 60.0).powi(2) };
        let noisy = noisy_track(120, x, 0.05);
        let mut adaptive = noisy.clone();
        fit_in_time(&mut adaptive, 0, quadratic(8, Some(1.0)));
        let mut fixed = noisy.clone();
        fit_in_time(&mut fixed, 0, quadratic(8, None));
        let raw = track_rms(&noisy, x, 0..120);
        let smooth = track_rms(&adaptive, x, 0..120);
        assert!(smooth < 0.75 * raw, "{smooth} against {raw} as found");
        // At the bounce the adaptive fit stays near the noise; the fixed one rounds it off.
        let (at_bounce, fixed_bounce) = (
            track_rms(&adaptive, x, 57..64),
            track_rms(&fixed, x, 57..64),
        );
        assert!(
            at_bounce < 1.5 * raw && fixed_bounce > 3.0 * raw,
            "{at_bounce}, {fixed_bounce} against {raw}"
        );
        // Clean keypoints (noise of a thousandth) stay within a few noise deviations of
        // where they were found, the bounce included.
        let clean = noisy_track(120, x, 0.001);
        let mut kept = clean.clone();
        fit_in_time(&mut kept, 0, quadratic(8, Some(1.0)));
        for (a, b) in clean.iter().zip(&kept) {
            let (a, b) = (a[0].unwrap().at[0], b[0].unwrap().at[0]);
            assert!((a - b).abs() < 0.004, "{a} moved to {b}");
        }
    }

    #[test]
    fn the_temporal_fit_takes_a_codecs_noise_off_a_moving_ball() {
        // A ball on a parabola, each frame's pixels shaken by up to 12 levels (the codec).
        let view = View::new(110);
        let path = |t: usize| -> [f64; 2] {
            let t = t as f64;
            [-30.0 + 2.5 * t, 20.0 - 0.9 * t + 0.06 * t * t]
        };
        let mut frames = Vec::new();
        let mut state = 12345u32;
        for t in 0..24 {
            let mut frame = render_frame(&[path(t), [70.0, 70.0]], 6.0, view);
            for p in frame.pixels_mut() {
                for c in p.0.iter_mut() {
                    state = state.wrapping_mul(1664525).wrapping_add(1013904223);
                    let n = (state >> 24) as i32 % 25 - 12;
                    *c = (*c as i32 + n).clamp(0, 255) as u8;
                }
            }
            frames.push(frame);
        }
        let rms = |s: &Subpixel| refined_rms(s, &frames, path);
        let s = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        let (plain, fitted) = (
            rms(&s),
            rms(&Subpixel {
                temporal_fit: Some(3),
                ..s
            }),
        );
        assert!(fitted < 0.8 * plain, "{fitted} px rms against {plain}");
    }

    /// RMS pixel error of `s`'s refined keypoint over `frames`, which show a ball at
    /// `path(t)` with the detector's keypoint on it and a sharp heatmap.
    fn refined_rms(s: &Subpixel, frames: &[RgbImage], path: impl Fn(usize) -> [f64; 2]) -> f32 {
        let view = View::new(frames[0].width());
        let detected: Vec<Vec<[f32; 2]>> = (0..frames.len())
            .map(|t| vec![image_of(view, path(t))])
            .collect();
        let spread = vec![vec![0.2]; frames.len()];
        let (kp, _) = s.refine_video(frames, &detected, &spread, 0.45);
        let sum: f32 = (0..frames.len())
            .map(|t| px_error(kp[t][0], image_of(view, path(t))).powi(2))
            .sum();
        (sum / frames.len() as f32).sqrt()
    }

    #[test]
    fn the_balls_colour_over_the_video_steadies_its_centroid_on_compressed_frames() {
        // A ball crossing the frame, every frame a JPEG round trip at 4:2:0 (an H.264 MP4's
        // chroma noise and blur): the centroid weighed by the ball's median colour against
        // the colour of each frame's inkiest pixel under the keypoint.
        let view = View::new(110);
        let how = crate::train::codec::Degradation {
            quality: 50,
            blur_sigma: 0.0,
        };
        let path = |t: usize| -> [f64; 2] { [-45.0 + 3.7 * t as f64, 30.0 - 2.3 * t as f64] };
        let frames: Vec<RgbImage> = (0..24)
            .map(|t| {
                let frame = render_frame(&[[70.0, 70.0], [-70.0, -70.0], path(t)], 6.0, view);
                crate::train::codec::degrade(&frame, how)
            })
            .collect();
        let s = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        let frame_colour = refined_rms(
            &Subpixel {
                steady_colour: false,
                ..s
            },
            &frames,
            path,
        );
        let steady = refined_rms(
            &Subpixel {
                steady_colour: true,
                ..s
            },
            &frames,
            path,
        );
        assert!(
            steady < 0.9 * frame_colour,
            "{steady} px rms against {frame_colour}"
        );
    }

    #[test]
    fn a_disc_fit_takes_half_a_codecs_noise_off_a_ball() {
        // A ball crossing the frame, clean and with every frame a JPEG round trip at 4:2:0
        // (an H.264 MP4's chroma noise and blur): the fitted disc against the centroid.
        let view = View::new(110);
        let path = |t: usize| -> [f64; 2] { [-45.0 + 3.7 * t as f64, 30.0 - 2.3 * t as f64] };
        let clean: Vec<RgbImage> = (0..24)
            .map(|t| render_frame(&[[70.0, 70.0], [-70.0, -70.0], path(t)], 6.0, view))
            .collect();
        let how = crate::train::codec::Degradation {
            quality: 50,
            blur_sigma: 0.0,
        };
        let coded: Vec<RgbImage> = clean
            .iter()
            .map(|f| crate::train::codec::degrade(f, how))
            .collect();
        let s = Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY);
        let fit = Subpixel {
            disc_fit: true,
            ..s
        };
        let (plain, fitted) = (
            refined_rms(&s, &coded, path),
            refined_rms(&fit, &coded, path),
        );
        assert!(fitted < 0.75 * plain, "{fitted} px rms against {plain}");
        let (plain, fitted) = (
            refined_rms(&s, &clean, path),
            refined_rms(&fit, &clean, path),
        );
        assert!(
            fitted < 0.05 && fitted < plain,
            "{fitted} px rms against {plain}"
        );
    }

    #[test]
    fn a_disc_fit_leaves_a_touching_neighbour_out() {
        // Ball 0 (royal blue) passes ball 1 (tomato), the disks touching in the middle frames
        // (12.5 world units apart, 12 is touching).
        let view = View::new(110);
        let path = |t: usize| -> [f64; 2] { [-30.0 + 2.0 * t as f64, 0.0] };
        let still = [0.3, 12.5];
        let frames: Vec<RgbImage> = (0..30)
            .map(|t| render_frame(&[path(t), still], 6.0, view))
            .collect();
        let detected: Vec<Vec<[f32; 2]>> = (0..30)
            .map(|t| vec![image_of(view, path(t)), image_of(view, still)])
            .collect();
        let spread = vec![vec![0.2, 0.2]; 30];
        let s = Subpixel {
            disc_fit: true,
            ..Subpixel::ball(AxisMap::IDENTITY, AxisMap::IDENTITY)
        };
        let (kp, _) = s.refine_video(&frames, &detected, &spread, 0.45);
        for (t, frame) in kp.iter().enumerate() {
            let err = px_error(frame[0], image_of(view, path(t)));
            assert!(err < 0.2, "frame {t}: ball 0 {err} px off");
            let err = px_error(frame[1], image_of(view, still));
            assert!(err < 0.2, "frame {t}: ball 1 {err} px off");
        }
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
                ink_saturation: 1.5,
                ..good
            },
            Subpixel {
                colour_tracking: Some(0.0),
                ..good
            },
            Subpixel {
                colour_tracking: None,
                steady_colour: true,
                ..good
            },
            Subpixel {
                colour_tracking: None,
                cover_missed: true,
                ..good
            },
            Subpixel {
                temporal_fit: None,
                temporal_fit_adaptive: Some(1.0),
                ..good
            },
            Subpixel {
                temporal_fit: Some(8),
                temporal_fit_adaptive: Some(0.0),
                ..good
            },
            Subpixel {
                temporal_fit: Some(0),
                ..good
            },
            Subpixel {
                temporal_fit: Some(MAX_TEMPORAL_FIT + 1),
                ..good
            },
            Subpixel {
                temporal_fit: None,
                temporal_fit_degree: Some(4),
                ..good
            },
            Subpixel {
                temporal_fit: Some(8),
                temporal_fit_degree: Some(MAX_TEMPORAL_FIT_DEGREE + 1),
                ..good
            },
            Subpixel {
                temporal_fit: Some(8),
                temporal_fit_degree: Some(1),
                ..good
            },
            Subpixel {
                temporal_fit: Some(2),
                temporal_fit_degree: Some(4),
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
            assert!(!bad.validate().unwrap_err().contains('\n'));
        }
        // The error names the setting that fails, not every requirement.
        let e = Subpixel {
            colour_tracking: None,
            steady_colour: true,
            ..good
        }
        .validate()
        .unwrap_err();
        assert!(e.contains("colour tracking for a steady colour"), "{e}");
        assert!(!e.contains("radius"), "{e}");
        let e = Subpixel {
            iterations: 50,
            ..good
        }
        .validate()
        .unwrap_err();
        assert_eq!(e, "sub-pixel refinement needs 1 to 20 iterations, got 50");
    }
}
