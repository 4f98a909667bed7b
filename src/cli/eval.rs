//! `vcdn eval`: measure a checkpoint against ground truth on a dataset folder, from pixels.
//! For a perception checkpoint: keypoints matched to balls by the assignment with least
//! error, and the mean squared error in the reference's normalised coordinates.

use std::path::PathBuf;

use anyhow::Context as _;
use candle_core::Device;
use clap::Args;
use serde::Serialize;

use super::keypoints::detect;
use crate::data::dataset::{list_episodes, Dataset};
use crate::data::episode::Episode;
use crate::data::video::Video;
use crate::eval::keypoints::{match_keypoints, normalised_truth};
use crate::model::checkpoint::{load_perception, write_atomic, CheckpointConfig};

/// Arguments of `vcdn eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Checkpoint folder (or a perception .safetensors file).
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Dataset folder with ground truth (a flat folder, or `valid/` of a split one).
    #[arg(long)]
    pub data: PathBuf,
    /// Frames per episode to evaluate (from the start; default all).
    #[arg(long)]
    pub frames: Option<usize>,
    /// Write every number to this JSON file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Also store the results in the checkpoint's config.json under perception.metrics.NAME.
    #[arg(long, value_name = "NAME")]
    pub record_as: Option<String>,
}

/// Keypoint accuracy on one episode.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeKeypoints {
    pub episode: String,
    pub frames: usize,
    pub ball_to_keypoint: Vec<usize>,
    pub mse: f64,
}

/// Keypoint accuracy on a dataset.
#[derive(Debug, Clone, Serialize)]
pub struct KeypointReport {
    pub checkpoint: String,
    pub data: String,
    pub episodes: Vec<EpisodeKeypoints>,
    pub mean_mse: f64,
    pub median_mse: f64,
    pub max_mse: f64,
    pub protocol: String,
}

/// Runs `vcdn eval`.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let loaded = load_perception(&args.checkpoint, &device)?;
    let dataset = Dataset::open(&args.data)?;
    let entries = if dataset.valid.is_empty() {
        dataset.train.clone()
    } else {
        list_episodes(&args.data.join("valid"))?
    };
    let mut episodes = Vec::new();
    for entry in &entries {
        let episode = Episode::read(&entry.path)?;
        let mut video = Video::open(&entry.frames)?;
        let frames = args
            .frames
            .unwrap_or(usize::MAX)
            .min(video.len())
            .min(episode.num_frames());
        video.frames.truncate(frames);
        let keypoints = detect(&loaded.model, &video, 64, &device)?.keypoints;
        let truth: Vec<Vec<[f64; 2]>> = (0..frames)
            .map(|t| {
                episode
                    .positions(t)
                    .into_iter()
                    .map(normalised_truth)
                    .collect()
            })
            .collect();
        let m = match_keypoints(&keypoints, &truth).with_context(|| {
            format!(
                "{}: {} keypoints cannot be matched to {} balls",
                entry.path.display(),
                loaded.config.num_keypoints,
                episode.num_balls()
            )
        })?;
        episodes.push(EpisodeKeypoints {
            episode: entry.path.display().to_string(),
            frames,
            ball_to_keypoint: m.ball_to_keypoint,
            mse: m.mse,
        });
    }
    let mut sorted: Vec<f64> = episodes.iter().map(|e| e.mse).collect();
    sorted.sort_by(f64::total_cmp);
    let n = sorted.len().max(1);
    let report = KeypointReport {
        checkpoint: args.checkpoint.display().to_string(),
        data: args.data.display().to_string(),
        mean_mse: sorted.iter().sum::<f64>() / n as f64,
        median_mse: if sorted.is_empty() { f64::NAN } else if n % 2 == 1 { sorted[n / 2] } else { 0.5 * (sorted[n / 2 - 1] + sorted[n / 2]) },
        max_mse: sorted.last().copied().unwrap_or(f64::NAN),
        protocol: "keypoints matched to balls by the least-error assignment per episode; MSE over frames, balls and both coordinates of keypoints in [-1, 1] against ground truth (x/80, -y/80)".into(),
        episodes,
    };
    println!("| episodes | frames each | keypoint MSE mean | median | max |");
    println!("|---|---|---|---|---|");
    println!(
        "| {} | {} | {:.5} | {:.5} | {:.5} |",
        report.episodes.len(),
        report.episodes.first().map_or(0, |e| e.frames),
        report.mean_mse,
        report.median_mse,
        report.max_mse
    );
    if let Some(path) = &args.json {
        write_atomic(path, &serde_json::to_vec_pretty(&report)?)?;
    }
    if let Some(name) = &args.record_as {
        anyhow::ensure!(
            args.checkpoint.is_dir(),
            "--record-as needs a checkpoint folder, not a file"
        );
        let mut cfg = CheckpointConfig::read(&args.checkpoint)?;
        let section = cfg
            .perception
            .as_mut()
            .context("the checkpoint's config.json has no perception section")?;
        let metrics = section
            .record
            .entry("metrics")
            .or_insert_with(|| serde_json::json!({}));
        metrics[name] = serde_json::json!({
            "data": report.data,
            "episodes": report.episodes.len(),
            "frames_per_episode": report.episodes.first().map_or(0, |e| e.frames),
            "keypoint_mse_mean": report.mean_mse,
            "keypoint_mse_median": report.median_mse,
            "keypoint_mse_max": report.max_mse,
            "protocol": report.protocol,
        });
        cfg.write(&args.checkpoint)?;
    }
    Ok(())
}
