//! `vcdn eval`: measure a checkpoint against ground truth on a dataset folder, from pixels.
//! For a perception checkpoint: keypoints matched to balls by the assignment with least
//! error, and the mean squared error in the reference's normalised coordinates.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use candle_core::Device;
use clap::Args;

use super::common::{
    checkpoint_or_shipped, dynamics_section_mut, eval_entries, perception_source, progress, ranges,
    tracks_with_progress, KeypointsFrom,
};
use crate::data::dataset::EpisodeEntry;
use crate::eval::counterfactual::{
    evaluate_counterfactuals, known_worlds, markdown as counterfactual_markdown,
};
use crate::eval::discovery::{evaluate, markdown, DiscoveryReport, Protocol};
use crate::eval::keypoints::evaluate_keypoints;
use crate::io::write_json;
use crate::model::checkpoint::{load_perception, Checkpoint, CheckpointConfig};
use crate::model::discovery::{load_causal, CausalSection, Variant};
use crate::model::tracks::Track;

/// Arguments of `vcdn eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// Checkpoint folder (or a perception .safetensors file; default: the shipped Ball
    /// checkpoint, built into the binary).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Dataset folder with ground truth (a flat folder, or `valid/` of a split one).
    #[arg(long)]
    pub data: PathBuf,
    /// Frames per episode to evaluate (from the start; default all).
    #[arg(long, value_parser = ranges::count(1, 100_000))]
    pub frames: Option<usize>,
    /// Write every number to this JSON file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Also store the results in the checkpoint's config.json under perception.metrics.NAME.
    #[arg(long, value_name = "NAME")]
    pub record_as: Option<String>,
    /// Keypoints for the causal-discovery measures: detected from the frames by the
    /// checkpoint's perception (default), or the true ball positions (ablation).
    #[arg(long, value_enum, default_value_t = KeypointsFrom::Perception)]
    pub keypoints: KeypointsFrom,
    /// A perception checkpoint to detect with instead of the checkpoint's own.
    #[arg(long)]
    pub perception: Option<PathBuf>,
    /// Datasets with other numbers of balls to measure extrapolation on (ground-truth
    /// keypoints; repeatable).
    #[arg(long, value_name = "DIR")]
    pub extrapolate: Vec<PathBuf>,
    /// Only measure keypoints, even when the checkpoint has inference and dynamics weights.
    #[arg(long)]
    pub perception_only: bool,
    /// Score the inference module's graphs as they are, without the checkpoint's refinement
    /// by the dynamics' likelihood (ablation).
    #[arg(long)]
    pub no_refine: bool,
    /// Random single-edge edits per episode for the counterfactual error against re-simulated
    /// truth (datasets written by `vcdn simulate`, whose scenes the manifest regenerates; 0:
    /// none).
    #[arg(long, default_value_t = 1, value_parser = ranges::count(0, 100))]
    pub counterfactuals: usize,
}

/// Runs `vcdn eval`: causal discovery when the checkpoint has inference + dynamics weights,
/// keypoints otherwise.
pub fn run(args: EvalArgs) -> anyhow::Result<()> {
    let checkpoint = checkpoint_or_shipped(args.checkpoint.as_deref())?;
    if args.record_as.is_some() && checkpoint.folder().is_none() {
        anyhow::bail!(
            "--record-as needs a checkpoint folder to write to, not {}",
            checkpoint.label()
        );
    }
    let has_dynamics = CausalSection::read(
        &CheckpointConfig::read_from(&checkpoint)?,
        Variant::Full,
        &checkpoint,
    )?
    .is_some();
    if has_dynamics && !args.perception_only {
        discovery(&args, &checkpoint)
    } else {
        perception(&args, &checkpoint)
    }
}

fn discovery(args: &EvalArgs, checkpoint: &Checkpoint) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let mut loaded = load_causal(checkpoint, Variant::Full, &device)?;
    if args.no_refine {
        loaded.model.config.refine = None;
    }
    let config = CheckpointConfig::read_from(checkpoint)?;
    let baseline = match CausalSection::read(&config, Variant::Baseline, checkpoint)? {
        Some(_) => Some(load_causal(checkpoint, Variant::Baseline, &device)?),
        None => None,
    };
    let perception = perception_source(args.keypoints, args.perception.as_deref(), checkpoint)?;
    if let (Some(p), Some(trained)) = (
        &perception,
        loaded
            .section
            .record
            .get("num_keypoints")
            .and_then(|v| v.as_u64()),
    ) {
        let k = load_perception(p, &device)?.config.num_keypoints;
        anyhow::ensure!(
            k as u64 == trained,
            "perception {} detects {k} keypoints, the dynamics in {} was trained on {trained}",
            p.label(),
            checkpoint.label()
        );
    }
    let protocol = Protocol::default();
    let measure = |data: &Path,
                   perception: Option<&Checkpoint>|
     -> anyhow::Result<(DiscoveryReport, Vec<Track>, Vec<EpisodeEntry>)> {
        let entries = eval_entries(data)?;
        anyhow::ensure!(!entries.is_empty(), "{} holds no episodes", data.display());
        let cache = data.join(".vcdn-cache");
        let mut tracks = tracks_with_progress(&entries, perception, &cache, &device)?;
        if let Some(f) = args.frames {
            for t in &mut tracks {
                t.keypoints.truncate(f);
                t.actions.truncate(f);
            }
        }
        let report = evaluate(
            &loaded.model,
            &loaded.relation_names,
            baseline.as_ref().map(|b| &b.model),
            &tracks,
            &protocol,
            &device,
        )
        .with_context(|| format!("evaluating on {}", data.display()))?;
        Ok((report, tracks, entries))
    };
    let (main, tracks, entries) = measure(&args.data, perception.as_ref())?;
    let counterfactual = if args.counterfactuals == 0 || main.edge_accuracy.is_empty() {
        None
    } else {
        match known_worlds(&args.data, &entries) {
            Ok(worlds) => evaluate_counterfactuals(
                &loaded.model,
                &loaded.relation_names,
                loaded
                    .section
                    .param_calibration
                    .as_deref()
                    .unwrap_or_default(),
                &tracks,
                &main.per_episode,
                &worlds,
                &protocol,
                args.counterfactuals,
                13,
                &device,
            )
            .context("counterfactual rollouts")?,
            Err(why) => {
                eprintln!("counterfactuals not measured: {why}");
                None
            }
        }
    };
    println!(
        "## {} ({})\n",
        args.data.display(),
        match &perception {
            Some(p) => format!("keypoints from {}", p.label()),
            None => "ground-truth keypoints".into(),
        }
    );
    println!("{}", markdown(&main));
    if let Some(c) = &counterfactual {
        println!("{}", counterfactual_markdown(c));
    }
    let mut extrapolation = Vec::new();
    for dir in &args.extrapolate {
        let (r, _, _) = measure(dir, None)?;
        println!(
            "## extrapolation: {} (ground-truth keypoints)\n",
            dir.display()
        );
        println!("{}", markdown(&r));
        extrapolation.push(serde_json::json!({"data": dir.display().to_string(), "report": r}));
    }
    let mut everything = serde_json::json!({
        "checkpoint": checkpoint.label(),
        "data": args.data.display().to_string(),
        "keypoints": perception.as_ref().map_or("ground truth".to_string(), Checkpoint::label),
        "relation_names": loaded.relation_names,
        "report": main,
        "extrapolation": extrapolation,
    });
    if let Some(c) = &counterfactual {
        everything["counterfactual"] = serde_json::to_value(c)?;
    }
    if let Some(path) = &args.json {
        write_json(path, &everything)?;
    }
    if let (Some(name), Some(dir)) = (&args.record_as, checkpoint.folder()) {
        let mut cfg = CheckpointConfig::read(dir)?;
        let section = dynamics_section_mut(&mut cfg)?;
        let metrics = section
            .entry("metrics")
            .or_insert_with(|| serde_json::json!({}));
        let at = |obs: usize| {
            main.edge_accuracy
                .iter()
                .find(|p| p.observed_frames == obs)
                .map(|p| p.median)
        };
        metrics[name] = serde_json::json!({
            "data": args.data.display().to_string(),
            "keypoints": everything["keypoints"],
            "episodes": main.episodes,
            "keypoint_mse_mean": main.keypoint_mse_mean,
            "edge_accuracy_median_100_frames": at(100),
            "edge_accuracy": main.edge_accuracy,
            "correlation": main.correlation,
            "calibration": main.calibration,
            "rollout_error_step_40_model": main.rollout_model.last(),
            "rollout_error_step_40_baseline": main.rollout_baseline.as_ref().and_then(|b| b.last()),
            "rollout_episodes": main.rollout_episodes,
        });
        if let Some(c) = &counterfactual {
            metrics[name]["counterfactual"] = serde_json::json!({
                "episodes": c.episodes,
                "edits": c.cases,
                "error_step_40_factual": c.factual.last(),
                "error_step_40_counterfactual": c.counterfactual.last(),
                "error_step_40_ignoring_edit": c.ignoring_edit.last(),
                "ratio_step_40": c.ratio_final,
                "ratio_mean_over_steps": c.ratio_mean,
                "truth_moved_step_40": c.truth_moved_final,
            });
        }
        cfg.write(dir)?;
    }
    Ok(())
}

fn perception(args: &EvalArgs, checkpoint: &Checkpoint) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let loaded = load_perception(checkpoint, &device)?;
    let entries = eval_entries(&args.data)?;
    let bar = progress(entries.len() as u64, "episodes");
    let report = evaluate_keypoints(
        &loaded,
        &entries,
        args.frames,
        &args.data.display().to_string(),
        &device,
        &mut || bar.inc(1),
    );
    bar.finish_and_clear();
    let report = report?;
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
        write_json(path, &report)?;
    }
    if let (Some(name), Some(dir)) = (&args.record_as, checkpoint.folder()) {
        let mut cfg = CheckpointConfig::read(dir)?;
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
        cfg.write(dir)?;
    }
    Ok(())
}
