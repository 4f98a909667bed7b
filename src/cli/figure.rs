//! `vcdn figure`: paper-style figures straight from a checkpoint and a video (keypoints,
//! dynamics, counterfactual) or from the JSON that `vcdn eval` / `vcdn rollout` wrote
//! (curves). PNG, SVG or animated GIF by the output's extension.

use std::ops::Range;
use std::path::PathBuf;

use anyhow::Context as _;
use candle_core::{Device, IndexOp};
use clap::{Args, Subcommand};
use image::RgbImage;

use super::counterfactual::EDIT_HELP;
use super::infer::parse_range;
use super::keypoints::{detect, Detections};
use super::rollout::{InspectArgs, Inspection};
use super::source::SourceArgs;
use crate::data::edit::Edit;
use crate::data::relation;
use crate::model::checkpoint::load_perception;
use crate::model::discovery::PairGraph;
use crate::model::perception::{keypoint_to_image_fraction, preprocess};
use crate::sim::render::render_frame;
use crate::viz::figure::curves::CurvesFigure;
use crate::viz::figure::dynamics::{FigureBranch, RolloutFigure};
use crate::viz::figure::keypoints::{heatmaps_over, KeypointColumn, KeypointFigure};
use crate::viz::figure::{self, Figure, Format, WriteOptions};
use crate::viz::perception::{heatmap_image, model_image_to_rgb, peak_normalised};
use crate::viz::rollout::DrawnPair;

/// Arguments of `vcdn figure`.
#[derive(Debug, Args)]
pub struct FigureArgs {
    #[command(subcommand)]
    pub kind: FigureKind,
}

/// The figures.
#[derive(Debug, Subcommand)]
pub enum FigureKind {
    /// Keypoint panel: input frames, keypoints, heatmaps, reconstructions (GIF: all frames).
    Keypoints(KeypointsFigureArgs),
    /// True and inferred graph, predicted futures over the true ones at chosen steps
    /// (GIF: every step).
    Dynamics(DynamicsFigureArgs),
    /// Factual and counterfactual futures side by side, the edited edges marked.
    #[command(after_help = EDIT_HELP)]
    Counterfactual(CounterfactualFigureArgs),
    /// Edge accuracy, confounder scatter and rollout error from an eval (or rollout) JSON.
    Curves(CurvesFigureArgs),
}

/// Output options shared by every figure.
#[derive(Debug, Clone, Args)]
pub struct OutputArgs {
    /// Output file: .png, .svg or .gif (animated, for figures with a time axis).
    #[arg(long, value_name = "FILE")]
    pub out: PathBuf,
    /// Device pixels per logical pixel for PNG and GIF (2 for print, like a higher dpi).
    #[arg(long, default_value_t = 2.0)]
    pub scale: f64,
    /// Frames per second of a GIF.
    #[arg(long, default_value_t = 8.0)]
    pub fps: f64,
    /// Side of one image cell, in logical pixels.
    #[arg(long, default_value_t = 128.0)]
    pub cell: f64,
}

impl OutputArgs {
    fn write(&self, fig: &impl Figure) -> anyhow::Result<()> {
        Format::from_path(&self.out)?;
        if !(self.cell >= 32.0 && self.cell <= 1024.0) {
            anyhow::bail!("--cell {}: give a size from 32 to 1024", self.cell);
        }
        figure::write(
            fig,
            &self.out,
            WriteOptions {
                scale: self.scale,
                fps: self.fps,
            },
        )
        .with_context(|| format!("writing {}", self.out.display()))?;
        eprintln!("wrote {}", self.out.display());
        Ok(())
    }
}

/// Arguments of `vcdn figure keypoints`.
#[derive(Debug, Args)]
pub struct KeypointsFigureArgs {
    /// Perception checkpoint: a checkpoint folder or a .safetensors file.
    #[arg(long, default_value = "checkpoints/ball")]
    pub checkpoint: PathBuf,
    #[command(flatten)]
    pub source: SourceArgs,
    /// Frames shown as columns, comma-separated (default: four evenly spaced).
    #[arg(long, value_delimiter = ',', value_name = "T,T,...")]
    pub frames: Vec<usize>,
    /// Frame the reconstructions are made from (the Transporter's source frame).
    #[arg(long, default_value_t = 0)]
    pub reference: usize,
    /// Frames of the GIF, `A..B` (default: the first 60).
    #[arg(long, value_name = "A..B")]
    pub animate: Option<String>,
    #[command(flatten)]
    pub output: OutputArgs,
}

/// Arguments of `vcdn figure dynamics`.
#[derive(Debug, Args)]
pub struct DynamicsFigureArgs {
    #[command(flatten)]
    pub inspect: InspectArgs,
    /// Rollout steps shown as columns, comma-separated (default: four up to --steps).
    #[arg(long, value_delimiter = ',', value_name = "K,K,...")]
    pub at: Vec<usize>,
    /// Add a row for the no-inference baseline.
    #[arg(long)]
    pub baseline: bool,
    #[command(flatten)]
    pub output: OutputArgs,
}

/// Arguments of `vcdn figure counterfactual`.
#[derive(Debug, Args)]
pub struct CounterfactualFigureArgs {
    #[command(flatten)]
    pub inspect: InspectArgs,
    /// An edit `I-J=RELATION[:KEY=VALUE]` (repeatable).
    #[arg(
        long = "edit",
        value_name = "I-J=RELATION[:KEY=VALUE]",
        required = true
    )]
    pub edits: Vec<String>,
    /// Rollout steps shown as rows, comma-separated (default: four up to --steps).
    #[arg(long, value_delimiter = ',', value_name = "K,K,...")]
    pub at: Vec<usize>,
    #[command(flatten)]
    pub output: OutputArgs,
}

/// Arguments of `vcdn figure curves`.
#[derive(Debug, Args)]
pub struct CurvesFigureArgs {
    /// JSON written by `vcdn eval --json` (or `vcdn rollout --json`).
    #[arg(long = "from", value_name = "FILE.json")]
    pub from: PathBuf,
    /// Title above the panels (default: the data the JSON names).
    #[arg(long)]
    pub title: Option<String>,
    #[command(flatten)]
    pub output: OutputArgs,
}

/// Runs `vcdn figure`.
pub fn run(args: FigureArgs) -> anyhow::Result<()> {
    match args.kind {
        FigureKind::Keypoints(a) => {
            let fig = keypoint_figure(&a)?;
            a.output.write(&fig)
        }
        FigureKind::Dynamics(a) => {
            Format::from_path(&a.output.out)?;
            let ins = Inspection::prepare(&a.inspect)?;
            let fig = dynamics_figure(&ins, &a)?;
            a.output.write(&fig)
        }
        FigureKind::Counterfactual(a) => {
            Format::from_path(&a.output.out)?;
            let ins = Inspection::prepare(&a.inspect)?;
            let fig = counterfactual_figure(&ins, &a)?;
            a.output.write(&fig)
        }
        FigureKind::Curves(a) => {
            Format::from_path(&a.output.out)?;
            let text = std::fs::read_to_string(&a.from)
                .with_context(|| format!("cannot read {}", a.from.display()))?;
            let json: serde_json::Value = serde_json::from_str(&text)
                .with_context(|| format!("{} is not JSON", a.from.display()))?;
            let title = a.title.clone().unwrap_or_else(|| {
                let data = json
                    .get("data")
                    .or(json.get("source"))
                    .and_then(|v| v.as_str())
                    .unwrap_or("");
                let kp = json.get("keypoints").and_then(|v| v.as_str());
                match kp {
                    Some(k) => format!("{data} (keypoints: {k})"),
                    None => data.to_string(),
                }
            });
            let fig = CurvesFigure::from_json(&json, title)
                .with_context(|| format!("reading {}", a.from.display()))?;
            a.output.write(&fig)
        }
    }
}

/// `count` steps from 1 to `max`, evenly spaced, ending at `max`.
fn default_steps(max: usize, count: usize) -> Vec<usize> {
    let count = count.min(max).max(1);
    let mut v: Vec<usize> = (1..=count).map(|i| (i * max).div_ceil(count)).collect();
    v[0] = v[0].max(1);
    v.dedup();
    v
}

fn check_steps(steps: &[usize], max: usize, what: &str) -> anyhow::Result<()> {
    if let Some(&bad) = steps.iter().find(|&&k| k == 0 || k > max) {
        anyhow::bail!("{what} {bad}: steps run from 1 to --steps {max}");
    }
    Ok(())
}

fn keypoint_figure(args: &KeypointsFigureArgs) -> anyhow::Result<KeypointFigure> {
    Format::from_path(&args.output.out)?;
    let device = Device::Cpu;
    let loaded = load_perception(&args.checkpoint, &device)?;
    let model = &loaded.model;
    let source = args.source.open()?;
    let len = source.frames.len();
    anyhow::ensure!(len > 0, "{} has no frames", source.name);
    let frames = if args.frames.is_empty() {
        let c = len.min(4);
        let mut v: Vec<usize> = (0..c).map(|i| i * (len - 1) / (c - 1).max(1)).collect();
        v.dedup();
        v
    } else {
        args.frames.clone()
    };
    if let Some(&bad) = frames.iter().chain([&args.reference]).find(|&&f| f >= len) {
        anyhow::bail!(
            "frame {bad} is out of range: {} has {len} frames",
            source.name
        );
    }
    let animate: Range<usize> = match &args.animate {
        Some(spec) => parse_range(spec, len)?,
        None => 0..len.min(60),
    };
    let n = model.config.map_size();
    let (w, h) = source.frames[0].dimensions();
    let reference = preprocess(
        &source.frames[args.reference..args.reference + 1],
        model.config.image_size,
        &device,
    )?;
    let column = |t: usize, det: &Detections, k: usize| -> anyhow::Result<KeypointColumn> {
        let frame = &source.frames[t];
        let keypoints = det.keypoints[k]
            .iter()
            .map(|p| {
                [
                    (keypoint_to_image_fraction(p[0], n) * w as f64) as f32,
                    (keypoint_to_image_fraction(p[1], n) * h as f64) as f32,
                ]
            })
            .collect();
        let heat = heatmap_image(&peak_normalised(&det.softmax[k], n)?, w.max(h))?;
        let target = preprocess(
            std::slice::from_ref(frame),
            model.config.image_size,
            &device,
        )?;
        let out = model.reconstruct(&reference, &target, false)?;
        Ok(KeypointColumn {
            frame_index: t,
            frame: frame.clone(),
            keypoints,
            heatmaps: heatmaps_over(frame, &heat),
            reconstruction: model_image_to_rgb(&out.output.i(0)?)?,
        })
    };
    let still: Vec<RgbImage> = frames.iter().map(|&t| source.frames[t].clone()).collect();
    let det = detect(model, &still, 64, &device)?;
    let columns = frames
        .iter()
        .enumerate()
        .map(|(k, &t)| column(t, &det, k))
        .collect::<anyhow::Result<Vec<_>>>()?;
    let animation = if Format::from_path(&args.output.out)? == Format::Gif {
        let det = detect(model, &source.frames[animate.clone()], 64, &device)?;
        animate
            .clone()
            .enumerate()
            .map(|(k, t)| column(t, &det, k))
            .collect::<anyhow::Result<Vec<_>>>()?
    } else {
        Vec::new()
    };
    Ok(KeypointFigure {
        title: format!(
            "{} keypoints of {} on {}",
            model.config.num_keypoints,
            args.checkpoint.display(),
            source.name
        ),
        columns,
        animation,
        num_keypoints: model.config.num_keypoints,
        reference_frame: args.reference,
        cell: args.output.cell,
    })
}

/// Normalised keypoints to frame pixels, per step.
fn to_pixels(ins: &Inspection, rows: &[Vec<[f32; 2]>]) -> Vec<Vec<[f32; 2]>> {
    rows.iter()
        .map(|r| r.iter().map(|p| ins.map.keypoint(*p)).collect())
        .collect()
}

/// Frames behind the rollout steps: the source's own (the true future).
fn future_frames(ins: &Inspection, first: usize, steps: usize) -> Vec<RgbImage> {
    (first..first + steps)
        .filter_map(|f| ins.source.frames.get(f).cloned())
        .collect()
}

/// The keypoints at the last history frame (where every rollout starts), in frame pixels.
fn start(ins: &Inspection) -> (usize, Vec<[f32; 2]>, RgbImage) {
    let t = ins.history.end - 1;
    let kp = ins.track.keypoints[t]
        .iter()
        .map(|p| ins.map.keypoint(*p))
        .collect();
    (t, kp, ins.source.frames[t].clone())
}

/// The true graph over the keypoints, where the source has ground truth.
fn true_graph(ins: &Inspection) -> Option<Vec<DrawnPair>> {
    let truth = ins.track.truth.as_ref()?;
    // Cloth tracks carry no true graph (only their own future).
    if truth.pairs.iter().all(Option::is_none) {
        return None;
    }
    let n = ins.nodes();
    Some(
        relation::pairs(n)
            .filter_map(|(i, j)| {
                truth.pairs[relation::pair_index(i, j)].map(|(kind, param)| DrawnPair {
                    i,
                    j,
                    kind,
                    confidence: 1.0,
                    param_world: Some(param),
                })
            })
            .collect(),
    )
}

fn dynamics_figure(ins: &Inspection, args: &DynamicsFigureArgs) -> anyhow::Result<RolloutFigure> {
    let steps = if args.at.is_empty() {
        default_steps(ins.steps, 4)
    } else {
        args.at.clone()
    };
    check_steps(&steps, ins.steps, "--at")?;
    let (t0, start_kp, start_frame) = start(ins);
    let graph = PairGraph::from_inferred(&ins.inferred);
    let rollout = ins.roll(&graph)?;
    let truth = ins.truth(&rollout, None);
    let frames = future_frames(ins, rollout.first_frame, rollout.means.len());
    let truth_px = truth.as_deref().map(|t| to_pixels(ins, t));
    let mut branches = Vec::new();
    if let Some(g) = true_graph(ins) {
        branches.push(FigureBranch {
            label: "truth".into(),
            graph: g,
            show_confidence: false,
            marked: Vec::new(),
            predicted: Vec::new(),
            truth: truth_px.clone(),
            frames: frames.clone(),
            errors: Vec::new(),
        });
    }
    branches.push(FigureBranch {
        label: "V-CDN".into(),
        graph: Inspection::drawn(&ins.inferred_pairs()),
        show_confidence: true,
        marked: Vec::new(),
        predicted: to_pixels(ins, &rollout.means),
        truth: truth_px.clone(),
        frames: frames.clone(),
        errors: Inspection::errors(&rollout, truth.as_deref()),
    });
    if args.baseline {
        let b = ins.baseline_rollout()?;
        branches.push(FigureBranch {
            label: "baseline".into(),
            graph: Vec::new(),
            show_confidence: false,
            marked: Vec::new(),
            predicted: to_pixels(ins, &b.means),
            truth: truth_px,
            frames,
            errors: Inspection::errors(&b, truth.as_deref()),
        });
    }
    Ok(RolloutFigure {
        title: ins.source.name.clone(),
        subtitle: format!(
            "graph inferred from frames {}..{}; {} steps predicted from frame {t0}; solid: predicted, dashed: true",
            ins.observe.start, ins.observe.end, ins.steps
        ),
        start_frame,
        start_index: t0,
        start_keypoints: start_kp,
        branches,
        steps,
        cell: args.output.cell,
        side_by_side: false,
    })
}

fn counterfactual_figure(
    ins: &Inspection,
    args: &CounterfactualFigureArgs,
) -> anyhow::Result<RolloutFigure> {
    let edits: Vec<Edit> = args
        .edits
        .iter()
        .map(|e| Edit::parse(e, ins.nodes()))
        .collect::<Result<_, _>>()?;
    let steps = if args.at.is_empty() {
        default_steps(ins.steps, 4)
    } else {
        args.at.clone()
    };
    check_steps(&steps, ins.steps, "--at")?;
    let (t0, start_kp, start_frame) = start(ins);
    let factual_graph = PairGraph::from_inferred(&ins.inferred);
    let edited = ins.edited(&factual_graph, &edits)?;
    let resimulated = ins.resimulate(&edits)?;
    let marked: Vec<(usize, usize)> = edits.iter().map(|e| (e.i, e.j)).collect();
    let factual = ins.roll(&factual_graph)?;
    let counter = ins.roll(&edited)?;
    let f_truth = ins.truth(&factual, None);
    let c_truth = ins.truth(&counter, resimulated.as_deref());
    let f_frames = future_frames(ins, factual.first_frame, factual.means.len());
    // The counterfactual world's frames: rendered from the re-simulation where there is one;
    // otherwise the start frame (a video cannot show what did not happen).
    let c_frames = match (&resimulated, &ins.source.truth) {
        (Some(pos), Some(sim)) => (counter.first_frame..counter.first_frame + counter.means.len())
            .filter_map(|f| pos.get(f))
            .map(|p| render_frame(p, sim.episode.radius, sim.view))
            .collect(),
        _ => vec![start_frame.clone()],
    };
    let branches = vec![
        FigureBranch {
            label: "factual".into(),
            graph: Inspection::drawn(&ins.inferred_pairs()),
            show_confidence: true,
            marked: marked.clone(),
            predicted: to_pixels(ins, &factual.means),
            truth: f_truth.as_deref().map(|t| to_pixels(ins, t)),
            frames: f_frames,
            errors: Inspection::errors(&factual, f_truth.as_deref()),
        },
        FigureBranch {
            label: "counterfactual".into(),
            graph: Inspection::drawn(&ins.pairs_of(&edited)),
            show_confidence: false,
            marked,
            predicted: to_pixels(ins, &counter.means),
            truth: c_truth.as_deref().map(|t| to_pixels(ins, t)),
            frames: c_frames,
            errors: Inspection::errors(&counter, c_truth.as_deref()),
        },
    ];
    Ok(RolloutFigure {
        title: ins.source.name.clone(),
        subtitle: format!(
            "edits {} from frame {t0}; {}",
            args.edits.join(", "),
            if resimulated.is_some() {
                "counterfactual truth re-simulated"
            } else {
                "no counterfactual truth (a video)"
            }
        ),
        start_frame,
        start_index: t0,
        start_keypoints: start_kp,
        branches,
        steps,
        cell: args.output.cell,
        side_by_side: true,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn default_steps_are_spread_and_end_at_the_horizon() {
        assert_eq!(default_steps(40, 4), vec![10, 20, 30, 40]);
        assert_eq!(default_steps(3, 4), vec![1, 2, 3]);
        assert_eq!(default_steps(1, 4), vec![1]);
        assert!(check_steps(&[0], 40, "--at").is_err());
        assert!(check_steps(&[41], 40, "--at").is_err());
        assert!(check_steps(&[1, 40], 40, "--at").is_ok());
    }
}
