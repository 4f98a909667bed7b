//! `vcdn demo`: the one-command tour. Simulates a fresh Multi-Body episode, runs the shipped
//! checkpoints on its frames (keypoints, graph, rollout), adds one counterfactual (the most
//! confident relation removed, with the truth re-simulated), and writes one recording.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;

use super::common::{checkpoint_or_shipped, prepare, print_errors, print_graph};
use crate::inspect::source::{SimulationSpec, Source};
use crate::inspect::{InspectOptions, Models};
use crate::viz::{self, recording::Recording, recording::Sink};

/// Arguments of `vcdn demo` (all optional).
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Checkpoint folder (default: the shipped Ball checkpoint, built into the binary).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Seed of the simulated episode (default: drawn from the clock, and printed).
    #[arg(long)]
    pub seed: Option<u64>,
    /// Where to write the recording.
    #[arg(long, default_value = "recordings/demo.rrd")]
    pub out: PathBuf,
}

/// Runs `vcdn demo`.
pub fn run(args: DemoArgs) -> anyhow::Result<()> {
    let clock = Instant::now();
    let seed = args.seed.unwrap_or_else(|| {
        std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map_or(0, |d| d.as_secs() % 100_000)
    });
    let device = candle_core::Device::Cpu;
    let models = Models::load(&checkpoint_or_shipped(args.checkpoint.as_deref())?, &device)?;
    let source = Source::simulate(&SimulationSpec {
        seed,
        ..Default::default()
    })?;
    let ins = prepare(models, source, &InspectOptions::default())?;
    let edit = ins.telling_edit()?;
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let factual = ins.branch("factual", &ins.inferred_graph(), None)?;
    let counterfactual = ins.counterfactual("counterfactual", &[edit])?;
    let branches = [&factual, &counterfactual];
    let rec = Recording::open(
        &Sink::Save(args.out.clone()),
        "demo",
        viz::inspection::layout(&ins, &branches),
    )?;
    viz::inspection::log_observation(&rec.rec, &ins)?;
    viz::inspection::log_branches(&rec.rec, &ins, &branches, Some(&factual), 0)?;
    rec.finish()?;
    println!(
        "simulated a 5-ball episode (seed {seed}); graph inferred from frames {}..{}, {} frames predicted\n",
        ins.observe.start, ins.observe.end, ins.steps
    );
    print_graph(&factual.graph);
    if let (Some((episode, _)), Some(truth)) = (ins.source.ball_truth(), &ins.track.truth) {
        println!("\ntrue graph:");
        for r in &episode.relations {
            let b2k = &truth.ball_to_node;
            println!(
                "  balls {}-{} (keypoints {}-{}): {} {:.1}",
                r.i, r.j, b2k[r.i], b2k[r.j], r.kind, r.param
            );
        }
    }
    println!(
        "\ncounterfactual: {edit} (truth re-simulated by rapier from the same state and forces)"
    );
    print_errors(&branches, Some(&factual));
    println!(
        "\nwrote {} in {:.1} s. Open it with the Rerun viewer: `pip install rerun-sdk==0.36.3`, then `rerun {}`",
        args.out.display(),
        clock.elapsed().as_secs_f64(),
        args.out.display()
    );
    if let Some(mib) = crate::bench::peak_memory_mib() {
        println!("peak memory {mib:.0} MiB");
    }
    Ok(())
}
