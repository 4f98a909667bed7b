//! `vcdn eval`: measure a checkpoint against ground truth on a dataset folder, from pixels.
//! For a perception checkpoint: keypoints matched to balls by the assignment with least
//! error, and the mean squared error in the reference's normalised coordinates.

use std::path::{Path, PathBuf};

use anyhow::Context as _;
use candle_core::Device;
use clap::Args;

use super::common::{
    checkpoint_or_shipped, dynamics_section_mut, eval_entries, leaves_out_unused,
    perception_source, progress, ranges, tracks_with_progress, KeypointsFrom,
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
    /// Datasets with other numbers of balls to measure extrapolation on (repeatable): from
    /// ground-truth keypoints, and from pixels where the perception has keypoints enough
    /// (those that find no ball are dropped before the graph is inferred).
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
    let drop_unused_main = match &perception {
        Some(p) => leaves_out_unused(&load_perception(p, &device)?, &loaded, checkpoint)?,
        None => false,
    };
    let protocol = Protocol::default();
    // `drop_unused`: leave out detected keypoints that find no ball (videos with fewer balls
    // than the perception has keypoints).
    let measure = |data: &Path,
                   perception: Option<&Checkpoint>,
                   drop_unused: bool|
     -> anyhow::Result<(DiscoveryReport, Vec<Track>, Vec<EpisodeEntry>)> {
        let entries = eval_entries(data)?;
        anyhow::ensure!(!entries.is_empty(), "{} holds no episodes", data.display());
        let cache = data.join(".vcdn-cache");
        let mut tracks = tracks_with_progress(&entries, perception, drop_unused, &cache, &device)?;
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
    let (main, tracks, entries) = measure(&args.data, perception.as_ref(), drop_unused_main)?;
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
    // The main dataset's own row: measured as asked (its ground-truth-keypoint column is
    // left to a `--keypoints ground-truth` run).
    let mut per_count = vec![(main.nodes, Some(&main), None)];
    let reports: Vec<(PathBuf, DiscoveryReport, Option<DiscoveryReport>)> = args
        .extrapolate
        .iter()
        .map(|dir| -> anyhow::Result<_> {
            let (truth, _, _) = measure(dir, None, false)?;
            println!(
                "## extrapolation: {} (ground-truth keypoints)\n",
                dir.display()
            );
            println!("{}", markdown(&truth));
            let pixels = match &perception {
                Some(p) => match measure(dir, Some(p), true) {
                    Ok((r, _, _)) => {
                        println!(
                            "## extrapolation: {} (keypoints from {}, those that find no ball dropped)\n",
                            dir.display(),
                            p.label()
                        );
                        println!("{}", markdown(&r));
                        Some(r)
                    }
                    Err(e) => {
                        eprintln!(
                            "extrapolation from pixels on {} not measured: {e:#}",
                            dir.display()
                        );
                        None
                    }
                },
                None => None,
            };
            Ok((dir.clone(), truth, pixels))
        })
        .collect::<anyhow::Result<_>>()?;
    for (dir, truth, pixels) in &reports {
        per_count.push((truth.nodes, pixels.as_ref(), Some(truth)));
        let mut entry = serde_json::json!({"data": dir.display().to_string(), "report": truth});
        if let Some(p) = pixels {
            entry["from_pixels"] = serde_json::to_value(p)?;
        }
        extrapolation.push(entry);
    }
    if !args.extrapolate.is_empty() {
        println!("{}", per_count_markdown(&per_count, perception.is_some()));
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

/// Edge accuracy at 100 observed frames per number of balls: `(balls, measured as the main
/// dataset is (from pixels or ground truth), from ground-truth keypoints)`.
fn per_count_markdown(
    rows: &[(usize, Option<&DiscoveryReport>, Option<&DiscoveryReport>)],
    from_pixels: bool,
) -> String {
    let at_100 = |r: Option<&DiscoveryReport>| -> String {
        r.and_then(|r| r.edge_accuracy.iter().find(|p| p.observed_frames == 100))
            .map_or("-".into(), |p| {
                format!(
                    "{:.1}% / {:.1}% / {:.1}%",
                    100.0 * p.mean,
                    100.0 * p.median,
                    100.0 * p.q1
                )
            })
    };
    let mut s = format!(
        "edge accuracy per number of balls at 100 observed frames, mean / median / q1\n\n| balls | {} | ground-truth keypoints |\n|---|---|---|\n",
        if from_pixels { "from pixels" } else { "evaluated" }
    );
    let mut rows = rows.to_vec();
    rows.sort_by_key(|r| r.0);
    for (balls, first, truth) in rows {
        s.push_str(&format!(
            "| {balls} | {} | {} |\n",
            at_100(first),
            at_100(truth)
        ));
    }
    s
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
        "| {} | {} | {:.2e} | {:.2e} | {:.2e} |",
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
