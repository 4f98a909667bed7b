//! `vcdn infer`: keypoints on a video, then the inferred causal graph: for every unordered
//! keypoint pair the probability of each named relation, the most likely one and the edge
//! parameter.

use std::path::PathBuf;

use clap::Args;

use super::common::{checkpoint_or_shipped, parse_range, prepare};
use crate::inspect::source::Source;
use crate::inspect::{InspectOptions, Models};
use crate::io::write_json;

/// Arguments of `vcdn infer`.
#[derive(Debug, Args)]
pub struct InferArgs {
    /// Checkpoint folder with perception and inference + dynamics weights (default: the
    /// shipped Ball checkpoint, built into the binary).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Video: a frame folder (a dataset's `DIR/N` brings its episode `DIR/N.json`, and so
    /// the forces, along), an animated GIF, or a video file (through ffmpeg).
    #[arg(long)]
    pub video: PathBuf,
    /// Observed frames, `A..B` (B excluded; either end may be left out; default: all).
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

/// Runs `vcdn infer`.
pub fn run(args: InferArgs) -> anyhow::Result<()> {
    let device = candle_core::Device::Cpu;
    let checkpoint = checkpoint_or_shipped(args.checkpoint.as_deref())?;
    let models = Models::load(&checkpoint, &device)?;
    let source = Source::video(&args.video)?;
    let len = source.frames.len();
    let observe = match &args.frames {
        Some(spec) => parse_range(spec, len)?,
        None => 0..len,
    };
    let options = InspectOptions {
        observe: Some(observe.clone()),
        history: None,
        steps: 0,
        refine: !args.no_refine,
    };
    let ins = prepare(models, source, &options)?;
    let pairs = ins.inferred_pairs();
    println!(
        "{} keypoints, frames {}..{} of {}\n",
        ins.nodes(),
        observe.start,
        observe.end,
        args.video.display()
    );
    // Keypoints that lost their ball in some observed frames: their positions there are
    // filled in (see `found_keypoints`), which a reader of the graph should know.
    for k in 0..ins.nodes() {
        let lost = ins.track.lost[observe.clone()]
            .iter()
            .filter(|f| f[k])
            .count();
        if lost > 0 {
            println!(
                "keypoint {k} lost its object in {lost} of the {} observed frames (filled in there)",
                observe.len()
            );
        }
    }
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
        write_json(
            path,
            &serde_json::json!({
                "checkpoint": checkpoint.label(),
                "video": args.video.display().to_string(),
                "frames": [observe.start, observe.end],
                "keypoints": ins.track.keypoints[observe.clone()].to_vec(),
                "lost": ins.track.lost[observe].to_vec(),
                "pairs": pairs,
            }),
        )?;
    }
    Ok(())
}
