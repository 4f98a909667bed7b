//! `vcdn rollout`: infer the graph of an episode from its observed frames, roll the dynamics
//! out after a history window, and record it all (frames, keypoints, the inferred graph, the
//! true graph when known, predicted versus true futures, errors, edge probabilities).

use std::path::PathBuf;

use clap::Args;

use super::common::{
    print_errors, print_graph, report_saved, require_baseline, InspectArgs, RecordingArgs,
};
use crate::io::write_json;
use crate::viz::{self, recording::Recording};

/// Arguments of `vcdn rollout`.
#[derive(Debug, Args)]
pub struct RolloutArgs {
    /// The checkpoint, source, observed frames, history and rollout length.
    #[command(flatten)]
    pub inspect: InspectArgs,
    /// Also roll out the no-inference baseline (when the checkpoint has one).
    #[arg(long)]
    pub baseline: bool,
    /// Write the inferred graph and the per-step errors to this JSON file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Where to send the Rerun recording of the observation and the rollouts (none by default).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// Runs `vcdn rollout`.
pub fn run(args: RolloutArgs) -> anyhow::Result<()> {
    let models = args.inspect.models()?;
    if args.baseline {
        require_baseline(&models)?;
    }
    let ins = args.inspect.inspect(models, true)?;
    let mut branches = vec![ins.branch("factual", &ins.inferred_graph(), None)?];
    if args.baseline {
        branches.push(ins.baseline_branch()?);
    }
    let sink = args.recording.sink(None);
    let rec = match &sink {
        Some(sink) => {
            let all: Vec<&_> = branches.iter().collect();
            let r = Recording::open(sink, "rollout", viz::inspection::layout(&ins, &all))?;
            viz::inspection::log_observation(&r.rec, &ins)?;
            viz::inspection::log_branches(&r.rec, &ins, &all, Some(&branches[0]), 0)?;
            Some(r)
        }
        None => None,
    };
    println!(
        "{}: graph from frames {}..{}, history {}..{}, {} predicted frames\n",
        ins.source.name,
        ins.observe.start,
        ins.observe.end,
        ins.history.start,
        ins.history.end,
        ins.steps
    );
    print_graph(&branches[0].graph);
    print_errors(&branches.iter().collect::<Vec<_>>(), None);
    if let Some(path) = &args.json {
        let mut json = serde_json::json!({
            "source": ins.source.name,
            "checkpoint": ins.models.checkpoint.label(),
            "observed": [ins.observe.start, ins.observe.end],
            "history": [ins.history.start, ins.history.end],
            "steps": ins.steps,
            "keypoints": ins.track.keypoints,
            "inferred_graph": branches[0].graph,
            "branches": branches,
        });
        if let Some((episode, _)) = ins.source.ball_truth() {
            json["true_graph"] = serde_json::json!(episode.relations);
        }
        write_json(path, &json)?;
    }
    if let Some(rec) = rec {
        rec.finish()?;
    }
    if let Some(sink) = &sink {
        report_saved(sink);
    }
    Ok(())
}
