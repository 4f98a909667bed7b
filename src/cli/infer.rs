//! `vcdn infer`: keypoints on a video, then the inferred causal graph: for every unordered
//! keypoint pair the probability of each named relation, the most likely one and the edge
//! parameter.

use std::path::PathBuf;

use anyhow::{bail, Context as _};
use candle_core::Device;
use clap::Args;
use serde::Serialize;

use crate::data::relation::{self, RelationKind};
use crate::data::video::Video;
use crate::eval::graph::ParamCalibration;
use crate::model::checkpoint::{load_perception, write_atomic};
use crate::model::discovery::{infer_graphs, load_causal, InferredGraph, Variant};
use crate::model::tracks::{detect_keypoints, Track};

/// Arguments of `vcdn infer`.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// Checkpoint folder with perception and inference + dynamics weights.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Video: a frame folder, an animated GIF, or a video file (through ffmpeg).
    #[arg(long)]
    pub video: PathBuf,
    /// Observed frames, `A..B` (B excluded; either end may be left out).
    #[arg(long, value_name = "A..B")]
    pub frames: Option<String>,
    /// Write keypoints and the graph to this JSON file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Report the inference module's graph as it is, without the checkpoint's refinement by
    /// the dynamics' likelihood.
    #[arg(long)]
    pub no_refine: bool,
}

/// A keypoint track must move at least this much (normalised units, largest displacement of
/// any keypoint over the window) for relations to be inferable.
pub const MIN_MOTION: f64 = 0.005;

/// Parses `A..B` against `len` frames into a half-open range.
pub fn parse_range(spec: &str, len: usize) -> anyhow::Result<std::ops::Range<usize>> {
    let (a, b) = spec
        .split_once("..")
        .with_context(|| format!("malformed frame range '{spec}' (expected A..B, e.g. 0..100)"))?;
    let num = |s: &str, default: usize| -> anyhow::Result<usize> {
        if s.trim().is_empty() {
            Ok(default)
        } else {
            s.trim().parse().with_context(|| {
                format!("malformed frame range '{spec}': '{s}' is not a frame number")
            })
        }
    };
    let (a, b) = (num(a, 0)?, num(b, len)?);
    if a >= b || b > len {
        bail!("frame range {a}..{b} is empty or beyond the video's {len} frames");
    }
    Ok(a..b)
}

/// One pair of the inferred graph, named.
#[derive(Debug, Clone, Serialize)]
pub struct PairOut {
    pub i: usize,
    pub j: usize,
    /// Probability per relation name.
    pub probabilities: Vec<(RelationKind, f32)>,
    pub relation: RelationKind,
    /// The model's edge parameter.
    pub param: f32,
    /// The parameter in world units (rest length of a spring, length of a rod), through the
    /// calibration fitted on the training data; None for "none" or without a calibration.
    pub param_world: Option<f64>,
}

/// The named pairs of an inferred graph.
pub fn named_pairs(
    graph: &InferredGraph,
    names: &[RelationKind],
    calibration: &[ParamCalibration],
    nodes: usize,
) -> Vec<PairOut> {
    relation::pairs(nodes)
        .enumerate()
        .map(|(p, (i, j))| {
            let mut probabilities: Vec<(RelationKind, f32)> = RelationKind::ALL
                .iter()
                .map(|&kind| {
                    let sum = names
                        .iter()
                        .zip(&graph.probs[p])
                        .filter(|(n, _)| **n == kind)
                        .map(|(_, q)| *q)
                        .sum();
                    (kind, sum)
                })
                .collect();
            probabilities.retain(|(k, q)| *q > 0.0 || names.contains(k));
            let relation = names[graph.types[p]];
            let param_world = calibration
                .iter()
                .find(|c| c.kind == relation)
                .map(|c| c.to_world(graph.params[p] as f64));
            PairOut {
                i,
                j,
                probabilities,
                relation,
                param: graph.params[p],
                param_world,
            }
        })
        .collect()
}

/// Checks that the keypoints move: the largest displacement of any keypoint over the track.
pub fn check_motion(track: &Track, what: &str) -> anyhow::Result<()> {
    let first = &track.keypoints[0];
    let motion = track
        .keypoints
        .iter()
        .flat_map(|f| {
            f.iter()
                .zip(first)
                .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() as f64)
        })
        .fold(0.0, f64::max);
    if motion < MIN_MOTION {
        bail!(
            "no detectable motion in {what}: keypoints move at most {motion:.4} (normalised units; at least {MIN_MOTION} is needed to infer relations)"
        );
    }
    Ok(())
}

/// Runs `vcdn infer`.
pub fn run(args: InferArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let perception = load_perception(&args.checkpoint, &device)?;
    let mut causal = load_causal(&args.checkpoint, Variant::Full, &device)?;
    if args.no_refine {
        causal.model.config.refine = None;
    }
    let video = Video::open(&args.video)?;
    let range = match &args.frames {
        Some(spec) => parse_range(spec, video.len())?,
        None => 0..video.len(),
    };
    let need = causal.model.min_observed_frames();
    if range.len() < need {
        bail!(
            "{} observed frames ({}..{}) are too few: the model needs at least {need}",
            range.len(),
            range.start,
            range.end
        );
    }
    let keypoints = detect_keypoints(&perception.model, &video.frames[range.clone()], 64, &device)?;
    let track = Track::from_keypoints(args.video.display().to_string(), keypoints);
    check_motion(
        &track,
        &format!(
            "frames {}..{} of {}",
            range.start,
            range.end,
            args.video.display()
        ),
    )?;
    let graph = infer_graphs(&causal.model, &[&track], 0, track.num_frames(), &device)?.remove(0);
    let calibration = causal.section.param_calibration.clone().unwrap_or_default();
    let pairs = named_pairs(
        &graph,
        &causal.relation_names,
        &calibration,
        track.num_nodes(),
    );
    println!(
        "{} keypoints, frames {}..{} of {}\n",
        track.num_nodes(),
        range.start,
        range.end,
        args.video.display()
    );
    let mut header = String::from("| pair |");
    for (k, _) in &pairs[0].probabilities {
        header.push_str(&format!(" P({k}) |"));
    }
    header.push_str(" relation | parameter | length (world units) |");
    println!("{header}");
    println!("|{}", "---|".repeat(pairs[0].probabilities.len() + 4));
    for p in &pairs {
        let mut row = format!("| {}-{} |", p.i, p.j);
        for (_, q) in &p.probabilities {
            row.push_str(&format!(" {q:.3} |"));
        }
        let world = p.param_world.map_or("-".to_string(), |w| format!("{w:.1}"));
        row.push_str(&format!(" {} | {:.3} | {world} |", p.relation, p.param));
        println!("{row}");
    }
    if let Some(path) = &args.json {
        let json = serde_json::json!({
            "checkpoint": args.checkpoint.display().to_string(),
            "video": args.video.display().to_string(),
            "frames": [range.start, range.end],
            "keypoints": track.keypoints,
            "pairs": pairs,
        });
        write_atomic(path, &serde_json::to_vec_pretty(&json)?)?;
    }
    Ok(())
}
