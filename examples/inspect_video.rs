//! From a video to a causal graph, a rollout and a counterfactual, through vcdn's library API.
//!
//! ```sh
//! cargo run --release --example inspect_video -- ../shared/reference/ball/demo/0
//! cargo run --release --example inspect_video -- VIDEO [CHECKPOINT]
//! ```
//!
//! VIDEO is a frame folder (a dataset's `DIR/N` brings its ground truth `DIR/N.json` along,
//! so errors are measured against the true balls), an animated GIF or a video file; the
//! checkpoint defaults to the shipped Ball models built into vcdn.

use std::path::PathBuf;

use vcdn::inspect::source::{Source, SourceSpec};
use vcdn::inspect::{InspectOptions, Inspection, Models};
use vcdn::model::checkpoint::Checkpoint;

fn main() -> vcdn::Result<()> {
    let mut args = std::env::args().skip(1);
    let Some(video) = args.next().map(PathBuf::from) else {
        eprintln!("usage: inspect_video VIDEO [CHECKPOINT]");
        std::process::exit(2);
    };
    let checkpoint = Checkpoint::or_shipped(args.next().map(PathBuf::from).as_deref())?;

    // Perception, inference + dynamics and the baseline of one checkpoint.
    let device = candle_core::Device::Cpu;
    let models = Models::load(&checkpoint, &device)?;
    // Keypoints on every frame, then the graph of the first 100 frames, refined by the
    // dynamics' likelihood.
    let source = Source::open(&SourceSpec::Video(video))?;
    let ins = Inspection::prepare(models, source, &InspectOptions::default(), &mut |_| ())?;
    println!(
        "{}: {} keypoints, graph from frames {}..{}",
        ins.source.name,
        ins.nodes(),
        ins.observe.start,
        ins.observe.end
    );
    for p in ins.inferred_pairs() {
        let length = p
            .param_world
            .map_or(String::new(), |l| format!(", length {l:.0}"));
        println!(
            "  {}-{}: {} ({:.0}%{length})",
            p.i,
            p.j,
            p.relation,
            100.0 * p.confidence()
        );
    }

    // The factual future after the history window, and one counterfactual: the relation the
    // model is surest of removed (or, with none, the two closest keypoints joined).
    let factual = ins.branch("factual", &ins.inferred_graph(), None)?;
    let edit = ins.telling_edit()?;
    let counterfactual = ins.counterfactual("counterfactual", &[edit])?;
    for b in [&factual, &counterfactual] {
        match b.errors.last() {
            Some(e) => println!(
                "{}: {} steps predicted, error at the last step {e:.4}",
                b.name,
                b.errors.len()
            ),
            None => println!("{}: {} steps predicted", b.name, b.rollout.means.len()),
        }
    }
    println!("counterfactual edit: {edit}");
    Ok(())
}
