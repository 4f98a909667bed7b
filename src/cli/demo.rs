//! `vcdn demo`: the one-command tour. Simulates a fresh Multi-Body episode, runs the shipped
//! checkpoints on its frames (keypoints, graph, rollout), adds one counterfactual (the most
//! confident relation removed, with the truth re-simulated), and writes one recording.

use std::path::PathBuf;
use std::time::Instant;

use clap::Args;

use super::rollout::{print_errors, print_graph, InspectArgs, Inspection};
use super::source::SourceArgs;
use crate::data::edit::Edit;
use crate::data::relation::RelationKind;
use crate::model::discovery::PairGraph;
use crate::viz::recording::{Recording, Sink};

/// Arguments of `vcdn demo` (all optional).
#[derive(Debug, Args)]
pub struct DemoArgs {
    /// Checkpoint folder.
    #[arg(long, default_value = "checkpoints/ball")]
    pub checkpoint: PathBuf,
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
    let inspect = InspectArgs {
        checkpoint: args.checkpoint.clone(),
        source: SourceArgs {
            video: None,
            simulate: true,
            seed,
            balls: 5,
            sim_frames: 150,
            size: 110,
            env: "ball".into(),
        },
        observe: None,
        history: None,
        steps: 40,
    };
    let ins = Inspection::prepare(&inspect)?;
    // The counterfactual: remove the relation the model is surest of; with none inferred,
    // join the two closest keypoints by a spring.
    let pairs = ins.inferred_pairs();
    let confident = pairs
        .iter()
        .filter(|p| p.relation != RelationKind::None)
        .max_by(|a, b| {
            let q = |p: &super::infer::PairOut| {
                p.probabilities
                    .iter()
                    .find(|(k, _)| *k == p.relation)
                    .map_or(0.0, |(_, q)| *q)
            };
            q(a).total_cmp(&q(b))
        });
    let edit = match confident {
        Some(p) => format!("{}-{}=none", p.i, p.j),
        None => {
            let last = &ins.track.keypoints[ins.history.end - 1];
            let (i, j) = crate::data::relation::pairs(ins.nodes())
                .min_by(|&(a, b), &(c, d)| {
                    let dist = |x: usize, y: usize| {
                        (last[x][0] - last[y][0]).powi(2) + (last[x][1] - last[y][1]).powi(2)
                    };
                    dist(a, b).total_cmp(&dist(c, d))
                })
                .expect("at least one pair");
            format!("{i}-{j}=spring")
        }
    };
    let edits = vec![Edit::parse(&edit, ins.nodes())?];
    if let Some(dir) = args.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    let rec = Recording::open(
        &Sink::Save(args.out.clone()),
        "demo",
        crate::viz::blueprint::rollout(),
    )?;
    ins.log_observation(&rec.rec)?;
    let base = PairGraph::from_inferred(&ins.inferred);
    let factual = ins.log_branch(Some(&rec.rec), "factual", &base, None)?;
    let edited = ins.edited(&base, &edits)?;
    let truth = ins.resimulate(&edits)?;
    let counterfactual =
        ins.log_branch(Some(&rec.rec), "counterfactual", &edited, truth.as_deref())?;
    rec.finish()?;
    println!(
        "simulated a 5-ball episode (seed {seed}); graph inferred from frames {}..{}, {} frames predicted\n",
        ins.observe.start, ins.observe.end, ins.steps
    );
    print_graph(&factual.graph);
    if let Some(t) = &ins.source.truth {
        println!("\ntrue graph:");
        for r in &t.episode.relations {
            let b2k = &ins.track.truth.as_ref().expect("simulated").ball_to_node;
            println!(
                "  balls {}-{} (keypoints {}-{}): {} {:.1}",
                r.i, r.j, b2k[r.i], b2k[r.j], r.kind, r.param
            );
        }
    }
    println!(
        "\ncounterfactual: {edit} (truth re-simulated by rapier from the same state and forces)"
    );
    print_errors(&[&factual, &counterfactual]);
    println!(
        "\nwrote {} in {:.1} s. Open it with the Rerun viewer: `pip install rerun-sdk==0.36.3`, then `rerun {}`",
        args.out.display(),
        clock.elapsed().as_secs_f64(),
        args.out.display()
    );
    if let Some(mib) = super::bench::peak_memory_mib() {
        println!("peak memory {mib:.0} MiB");
    }
    Ok(())
}
