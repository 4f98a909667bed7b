//! Keypoints against ground truth: on every episode of a dataset, the detected keypoints are
//! matched to the balls by the assignment with least error over the episode, and the mean
//! squared error is measured in the reference's normalised coordinates `(x / 80, -y / 80)`.

use candle_core::Device;
use serde::Serialize;

use crate::data::dataset::EpisodeEntry;
use crate::data::episode::Episode;
use crate::data::matching::{match_keypoints, normalised_truth, KeypointMatch};
use crate::data::video::Video;
use crate::error::{Error, Result};
use crate::model::checkpoint::LoadedPerception;
use crate::model::perception::{Detections, LOST_KEYPOINT_SPREAD};
use crate::model::subpixel::{fit_axis_map, Subpixel};
use crate::stats::quartiles;

/// How [`evaluate_keypoints`] measures.
pub const KEYPOINT_PROTOCOL: &str = "keypoints matched to balls by the least-error assignment per episode; MSE over frames, balls and both coordinates of keypoints in [-1, 1] against ground truth (x/80, -y/80)";

/// Keypoint accuracy on one episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeKeypoints {
    /// The episode's ground-truth file (`N.json` or `N.h5`), as a path.
    pub episode: String,
    /// Frames measured, from the start.
    pub frames: usize,
    /// `ball_to_keypoint[b]`: the keypoint matched to ball `b`.
    pub ball_to_keypoint: Vec<usize>,
    /// Mean squared error over frames, balls and both coordinates (normalised coordinates).
    pub mse: f64,
}

/// Keypoint accuracy on a dataset.
#[derive(Debug, Clone, Serialize)]
pub struct KeypointReport {
    /// The perception checkpoint measured (its label: a path, or the built-in's name).
    pub checkpoint: String,
    /// The data measured, as the caller names it (`vcdn eval`: the dataset folder).
    pub data: String,
    /// Each episode's numbers, in the order of the entries.
    pub episodes: Vec<EpisodeKeypoints>,
    /// Mean of the per-episode MSEs.
    pub mean_mse: f64,
    /// Median of the per-episode MSEs.
    pub median_mse: f64,
    /// Largest per-episode MSE.
    pub max_mse: f64,
    /// How it was measured, in words ([`KEYPOINT_PROTOCOL`]).
    pub protocol: String,
}

/// Measures `perception` on `entries` (at most `frames` frames of each, from the start);
/// `on_episode` is called after each episode.
pub fn evaluate_keypoints(
    perception: &LoadedPerception,
    entries: &[EpisodeEntry],
    frames: Option<usize>,
    data: &str,
    device: &Device,
    on_episode: &mut dyn FnMut(),
) -> Result<KeypointReport> {
    if entries.is_empty() {
        return Err(Error::invalid(format!("{data} holds no episodes")));
    }
    let mut episodes = Vec::with_capacity(entries.len());
    for entry in entries {
        let e = detect_and_match(perception, entry, frames, true, device)?;
        let (n, m) = (e.video.frames.len(), e.matched);
        episodes.push(EpisodeKeypoints {
            episode: entry.path.display().to_string(),
            frames: n,
            ball_to_keypoint: m.ball_to_keypoint,
            mse: m.mse,
        });
        on_episode();
    }
    let mse: Vec<f64> = episodes.iter().map(|e| e.mse).collect();
    Ok(KeypointReport {
        checkpoint: perception.checkpoint.label(),
        data: data.to_string(),
        mean_mse: mse.iter().sum::<f64>() / mse.len() as f64,
        median_mse: quartiles(&mse)[1],
        max_mse: mse.iter().copied().fold(f64::NEG_INFINITY, f64::max),
        protocol: KEYPOINT_PROTOCOL.into(),
        episodes,
    })
}

/// What [`fit_subpixel`] fitted, and how close it brings the keypoints to the truth.
#[derive(Debug, Clone, Serialize)]
pub struct SubpixelFit {
    /// The refinement with its fitted maps.
    pub subpixel: Subpixel,
    /// Episodes fitted on.
    pub episodes: usize,
    /// Found keypoints (heatmap spread at most the lost bound) on a ball, over all frames.
    pub keypoints: usize,
    /// Of those, the ones whose colour centroid was found (the image map is fitted on them).
    pub refined: usize,
    /// Root mean squared distance (normalised units) to the truth of the found keypoints: as
    /// detected, through the fitted detector map, and refined.
    pub rmse_detected: f64,
    /// See [`SubpixelFit::rmse_detected`].
    pub rmse_detector_map: f64,
    /// See [`SubpixelFit::rmse_detected`].
    pub rmse_refined: f64,
}

/// Fits the maps of a sub-pixel refinement with `settings`'s radius, colour sigma and
/// iterations for `perception` (its own refinement set aside) on `entries` with ground
/// truth: each episode's keypoints are matched to its balls as [`evaluate_keypoints`] does,
/// and the found keypoints (spread at most [`LOST_KEYPOINT_SPREAD`]) give pairs of detector
/// position and colour centroid against the ball's normalised position.
pub fn fit_subpixel(
    perception: &LoadedPerception,
    settings: Subpixel,
    entries: &[EpisodeEntry],
    device: &Device,
    on_episode: &mut dyn FnMut(),
) -> Result<SubpixelFit> {
    // Per found keypoint on a ball: its detected position, its colour centroid (when one
    // was found) and the ball's normalised position.
    let (mut detected, mut centroid, mut truths) = (Vec::new(), Vec::new(), Vec::new());
    for entry in entries {
        let MatchedEpisode {
            video,
            detections: d,
            truth,
            matched: m,
        } = detect_and_match(perception, entry, None, false, device)?;
        for (((frame, keypoints), spread), balls) in video
            .frames
            .iter()
            .zip(&d.keypoints)
            .zip(&d.spread)
            .zip(&truth)
        {
            for (b, &k) in m.ball_to_keypoint.iter().enumerate() {
                if spread[k] <= LOST_KEYPOINT_SPREAD {
                    detected.push(keypoints[k]);
                    centroid.push(settings.centroid(frame, keypoints[k]));
                    truths.push([balls[b][0] as f32, balls[b][1] as f32]);
                }
            }
        }
        on_episode();
    }
    let (centroids, centroid_truth): (Vec<[f32; 2]>, Vec<[f32; 2]>) = centroid
        .iter()
        .zip(&truths)
        .filter_map(|(c, y)| c.map(|c| (c, *y)))
        .unzip();
    let too_few = || {
        Error::invalid(format!(
            "sub-pixel fit: {} found keypoints on balls in {} episodes are too few to fit a map (at least 10, spread along both axes)",
            truths.len(),
            entries.len()
        ))
    };
    let detector_to_keypoint = fit_axis_map(&detected, &truths).ok_or_else(too_few)?;
    let image_to_keypoint = fit_axis_map(&centroids, &centroid_truth).ok_or_else(too_few)?;
    let subpixel = Subpixel {
        image_to_keypoint,
        detector_to_keypoint,
        ..settings
    };
    if subpixel.validate().is_err() {
        return Err(Error::invalid(format!(
            "sub-pixel fit: the keypoints do not follow the balls (fitted maps: detector {detector_to_keypoint:?}, image {image_to_keypoint:?}; a perception that finds the balls fits scales near 1)"
        )));
    }
    let rmse = |points: &[[f32; 2]]| {
        let sum: f64 = points
            .iter()
            .zip(&truths)
            .map(|(p, y)| ((p[0] - y[0]) as f64).powi(2) + ((p[1] - y[1]) as f64).powi(2))
            .sum();
        (sum / points.len().max(1) as f64).sqrt()
    };
    let mapped: Vec<[f32; 2]> = detected
        .iter()
        .map(|p| detector_to_keypoint.apply(*p))
        .collect();
    // As detection refines: the centroid where one was found, the detector's map elsewhere.
    let refined: Vec<[f32; 2]> = detected
        .iter()
        .zip(&centroid)
        .map(|(p, c)| {
            c.map_or(detector_to_keypoint.apply(*p), |c| {
                image_to_keypoint.apply(c)
            })
        })
        .collect();
    Ok(SubpixelFit {
        subpixel,
        episodes: entries.len(),
        keypoints: detected.len(),
        refined: centroids.len(),
        rmse_detected: rmse(&detected),
        rmse_detector_map: rmse(&mapped),
        rmse_refined: rmse(&refined),
    })
}

/// One episode's frames (at most `frames` of them), their keypoints (sub-pixel refined when
/// `refined` and the perception has a refinement), the balls' normalised positions and the
/// keypoint-to-ball assignment with least error over the episode.
struct MatchedEpisode {
    video: Video,
    detections: Detections,
    truth: Vec<Vec<[f64; 2]>>,
    matched: KeypointMatch,
}

fn detect_and_match(
    perception: &LoadedPerception,
    entry: &EpisodeEntry,
    frames: Option<usize>,
    refined: bool,
    device: &Device,
) -> Result<MatchedEpisode> {
    let episode = Episode::read(&entry.path)?;
    let mut video = Video::open(&entry.frames)?;
    let n = frames
        .unwrap_or(usize::MAX)
        .min(video.len())
        .min(episode.num_frames());
    video.frames.truncate(n);
    let detections = if refined {
        perception
            .model
            .detect(&video.frames, false, device, &mut |_| ())?
    } else {
        perception.model.detect_unrefined(&video.frames, device)?
    };
    let keypoints: Vec<Vec<[f64; 2]>> = detections
        .keypoints
        .iter()
        .map(|f| f.iter().map(|p| [p[0] as f64, p[1] as f64]).collect())
        .collect();
    let truth: Vec<Vec<[f64; 2]>> = (0..n)
        .map(|t| {
            episode
                .positions(t)
                .into_iter()
                .map(normalised_truth)
                .collect()
        })
        .collect();
    let matched = match_keypoints(&keypoints, &truth).ok_or_else(|| {
        Error::invalid(format!(
            "{}: {} keypoints cannot be matched to {} balls",
            entry.path.display(),
            perception.config.num_keypoints,
            episode.num_balls()
        ))
    })?;
    Ok(MatchedEpisode {
        video,
        detections,
        truth,
        matched,
    })
}
