//! Keypoints against ground truth: on every episode of a dataset, the detected keypoints are
//! matched to the balls by the assignment with least error over the episode, and the mean
//! squared error is measured in the reference's normalised coordinates `(x / 80, -y / 80)`.

use candle_core::Device;
use serde::Serialize;

use crate::data::dataset::EpisodeEntry;
use crate::data::episode::Episode;
use crate::data::matching::{match_keypoints, normalised_truth};
use crate::data::video::Video;
use crate::error::{Error, Result};
use crate::model::checkpoint::LoadedPerception;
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
        let episode = Episode::read(&entry.path)?;
        let mut video = Video::open(&entry.frames)?;
        let n = frames
            .unwrap_or(usize::MAX)
            .min(video.len())
            .min(episode.num_frames());
        video.frames.truncate(n);
        let keypoints: Vec<Vec<[f64; 2]>> = perception
            .model
            .detect(&video.frames, false, device, &mut |_| ())?
            .keypoints
            .into_iter()
            .map(|f| f.into_iter().map(|p| [p[0] as f64, p[1] as f64]).collect())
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
        let m = match_keypoints(&keypoints, &truth).ok_or_else(|| {
            Error::invalid(format!(
                "{}: {} keypoints cannot be matched to {} balls",
                entry.path.display(),
                perception.config.num_keypoints,
                episode.num_balls()
            ))
        })?;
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
