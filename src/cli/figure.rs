//! `vcdn figure`: paper-style figures straight from a checkpoint and a video (keypoints,
//! dynamics, counterfactual) or from the JSON that `vcdn eval` / `vcdn rollout` wrote
//! (curves). PNG, SVG or animated GIF by the output's extension.

use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Args, Subcommand};

use super::common::{
    checkpoint_or_shipped, parse_edits, parse_range, ranges, require_baseline, InspectArgs,
    SourceArgs, EDIT_HELP,
};
use crate::model::checkpoint::load_perception;
use crate::viz::figure::curves::CurvesFigure;
use crate::viz::figure::inspection::{
    counterfactual_figure, dynamics_figure, keypoint_figure, KeypointPanel,
};
use crate::viz::figure::{self, Figure, Format, WriteOptions};

/// Arguments of `vcdn figure`.
#[derive(Debug, Args)]
pub struct FigureArgs {
    /// Which figure to draw, with its arguments.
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
    #[arg(long, default_value_t = 2.0, value_parser = ranges::number(0.25, 8.0))]
    pub scale: f64,
    /// Frames per second of a GIF.
    #[arg(long, default_value_t = 8.0, value_parser = ranges::number(0.5, 60.0))]
    pub fps: f64,
    /// Side of one image cell, in logical pixels.
    #[arg(long, default_value_t = 128.0, value_parser = ranges::number(32.0, 1024.0))]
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
    /// Perception checkpoint: a checkpoint folder or a .safetensors file (default: the
    /// shipped Ball checkpoint, built into the binary).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// The video or simulated episode whose frames are shown.
    #[command(flatten)]
    pub source: SourceArgs,
    /// Frames shown as columns, comma-separated (default: four evenly spaced).
    #[arg(long, value_delimiter = ',', value_name = "T,T,...")]
    pub frames: Vec<usize>,
    /// Frame the reconstructions are made from (the Transporter's source frame).
    #[arg(long, default_value_t = 0, value_parser = ranges::count(0, 100_000))]
    pub reference: usize,
    /// Frames of the GIF, `A..B` (default: the first 60).
    #[arg(long, value_name = "A..B")]
    pub animate: Option<String>,
    /// Output file, pixel scale, GIF speed and cell size.
    #[command(flatten)]
    pub output: OutputArgs,
}

/// Arguments of `vcdn figure dynamics`.
#[derive(Debug, Args)]
pub struct DynamicsFigureArgs {
    /// The checkpoint, source, observed frames, history and rollout length.
    #[command(flatten)]
    pub inspect: InspectArgs,
    /// Rollout steps shown as columns, comma-separated (default: four up to --steps).
    #[arg(long, value_delimiter = ',', value_name = "K,K,...")]
    pub at: Vec<usize>,
    /// Add a row for the no-inference baseline.
    #[arg(long)]
    pub baseline: bool,
    /// Output file, pixel scale, GIF speed and cell size.
    #[command(flatten)]
    pub output: OutputArgs,
}

/// Arguments of `vcdn figure counterfactual`.
#[derive(Debug, Args)]
pub struct CounterfactualFigureArgs {
    /// The checkpoint, source, observed frames, history and rollout length.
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
    /// Output file, pixel scale, GIF speed and cell size.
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
    /// Output file, pixel scale and cell size.
    #[command(flatten)]
    pub output: OutputArgs,
}

/// Runs `vcdn figure`.
pub fn run(args: FigureArgs) -> anyhow::Result<()> {
    match args.kind {
        FigureKind::Keypoints(a) => {
            let fig = keypoint_figure_of(&a)?;
            a.output.write(&fig)
        }
        FigureKind::Dynamics(a) => {
            Format::from_path(&a.output.out)?;
            let models = a.inspect.models()?;
            if a.baseline {
                require_baseline(&models)?;
            }
            let steps = rollout_steps(&a.at, a.inspect.steps)?;
            let ins = a.inspect.inspect(models, true)?;
            let fig = dynamics_figure(&ins, steps, a.baseline, a.output.cell)?;
            a.output.write(&fig)
        }
        FigureKind::Counterfactual(a) => {
            Format::from_path(&a.output.out)?;
            let models = a.inspect.models()?;
            let edits = parse_edits(&a.edits, &models)?;
            let steps = rollout_steps(&a.at, a.inspect.steps)?;
            let ins = a.inspect.inspect(models, true)?;
            let fig =
                counterfactual_figure(&ins, &edits, &a.edits.join(", "), steps, a.output.cell)?;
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

/// `--at`, checked against the horizon, or four steps up to it.
fn rollout_steps(at: &[usize], max: usize) -> anyhow::Result<Vec<usize>> {
    if at.is_empty() {
        return Ok(default_steps(max, 4));
    }
    check_steps(at, max, "--at")?;
    Ok(at.to_vec())
}

fn keypoint_figure_of(
    args: &KeypointsFigureArgs,
) -> anyhow::Result<crate::viz::figure::keypoints::KeypointFigure> {
    let format = Format::from_path(&args.output.out)?;
    let device = candle_core::Device::Cpu;
    let checkpoint = checkpoint_or_shipped(args.checkpoint.as_deref())?;
    let loaded = load_perception(&checkpoint, &device)?;
    let source = args.source.open()?;
    let len = source.frames.len();
    anyhow::ensure!(len > 0, "{} has no frames", source.name);
    let columns = if args.frames.is_empty() {
        let c = len.min(4);
        let mut v: Vec<usize> = (0..c).map(|i| i * (len - 1) / (c - 1).max(1)).collect();
        v.dedup();
        v
    } else {
        args.frames.clone()
    };
    let animate = match (&args.animate, format) {
        (_, f) if f != Format::Gif => 0..0,
        (Some(spec), _) => parse_range(spec, len)?,
        (None, _) => 0..len.min(60),
    };
    let panel = KeypointPanel {
        title: format!(
            "{} keypoints of {} on {}",
            loaded.config.num_keypoints,
            checkpoint.label(),
            source.name
        ),
        frames: &source.frames,
        columns: &columns,
        reference: args.reference,
        animate,
        cell: args.output.cell,
    };
    Ok(keypoint_figure(&loaded.model, &panel, &device)?)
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
