//! Keypoints of a video as a user keeps them: the JSON file `vcdn keypoints --json` writes,
//! and the Transporter's reconstruction of each frame from a reference frame (what shows
//! whether the keypoints carry the scene).

use candle_core::{Device, Tensor};
use image::RgbImage;
use serde::Serialize;

use crate::error::Result;
use crate::model::perception::{preprocess, Detections, PixelMap, Transporter};

/// One keypoint in one frame.
#[derive(Debug, Clone, Serialize)]
pub struct KeypointJson {
    /// Column in frame pixels (pixel edges at integers).
    pub x_px: f64,
    /// Row in frame pixels.
    pub y_px: f64,
    /// Normalised x in [-1, 1] (rightward), the model's own coordinate.
    pub x: f64,
    /// Normalised y in [-1, 1] (downward).
    pub y: f64,
    /// Spatial standard deviation of the keypoint's heatmap (normalised units): about the
    /// object's size for a keypoint on an object, much larger for one that found none.
    pub spread: f64,
    /// The heatmap lost its object in this frame (spread above the lost bound) but the
    /// sub-pixel step found the object again by its colour: the position is seen.
    pub recovered: bool,
}

/// The keypoints of a video, as `vcdn keypoints --json` writes them.
#[derive(Debug, Clone, Serialize)]
pub struct KeypointsFile {
    /// The perception checkpoint that detected them (its label: a path, or the built-in's name).
    pub checkpoint: String,
    /// The video they were detected on, as a path.
    pub video: String,
    /// Width of the video's frames in pixels.
    pub frame_width: u32,
    /// Height of the video's frames in pixels.
    pub frame_height: u32,
    /// Keypoints per frame.
    pub num_keypoints: usize,
    /// `keypoints[t][k]`.
    pub keypoints: Vec<Vec<KeypointJson>>,
}

impl KeypointsFile {
    /// The file for a detection's keypoints (in [-1, 1]) with their heatmaps' spreads and
    /// recovered flags, placed on the frames by `map`.
    pub fn new(checkpoint: String, video: String, map: PixelMap, detections: &Detections) -> Self {
        let keypoints = &detections.keypoints;
        let (width, height) = (map.width, map.height);
        KeypointsFile {
            checkpoint,
            video,
            frame_width: width,
            frame_height: height,
            num_keypoints: keypoints.first().map_or(0, Vec::len),
            keypoints: keypoints
                .iter()
                .zip(&detections.spread)
                .zip(&detections.recovered)
                .map(|((f, s), r)| {
                    f.iter()
                        .zip(s)
                        .zip(r)
                        .map(|((p, s), r)| {
                            let (x, y) = (p[0] as f64, p[1] as f64);
                            let px = map.keypoint(*p);
                            KeypointJson {
                                x_px: px[0] as f64,
                                y_px: px[1] as f64,
                                x,
                                y,
                                spread: *s as f64,
                                recovered: *r,
                            }
                        })
                        .collect()
                })
                .collect(),
        }
    }
}

/// The Transporter's reconstruction `[3, S, S]` (model scale) of each of `frames` from
/// `reference`: features of the reference frame transported to the keypoints of each frame.
pub fn reconstructions(
    model: &Transporter,
    reference: &RgbImage,
    frames: &[RgbImage],
    device: &Device,
) -> Result<Vec<Tensor>> {
    let size = model.config.image_size;
    let source = preprocess(std::slice::from_ref(reference), size, device)?;
    let mut out = Vec::with_capacity(frames.len());
    for chunk in frames.chunks(crate::model::perception::DETECT_BATCH) {
        let target = preprocess(chunk, size, device)?;
        let source = source.repeat((chunk.len(), 1, 1, 1))?;
        let rec = model.reconstruct(&source, &target, false)?;
        for t in 0..chunk.len() {
            out.push(rec.output.get(t)?);
        }
    }
    Ok(out)
}
