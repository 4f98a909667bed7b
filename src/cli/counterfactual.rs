//! `vcdn counterfactual`: edit edges of the inferred graph and re-roll from the same history;
//! on simulated episodes the truth of the edited world is re-simulated by rapier from the same
//! state with the same forces. Factual and counterfactual branches are logged side by side.

use std::path::PathBuf;

use clap::Args;

use super::common::RecordingArgs;
use super::rollout::{print_errors, print_graph, write_json, InspectArgs, Inspection};
use crate::data::edit::Edit;
use crate::model::discovery::PairGraph;
use crate::viz::{self, recording::Recording};

/// Arguments of `vcdn counterfactual`.
#[derive(Debug, Args)]
#[command(after_help = EDIT_HELP)]
pub struct CounterfactualArgs {
    #[command(flatten)]
    pub inspect: InspectArgs,
    /// An edit `I-J=RELATION[:KEY=VALUE]` (repeatable), e.g. `1-3=spring:rest=60`,
    /// `0-2=none`, `0-1=rod:length=40`.
    #[arg(
        long = "edit",
        value_name = "I-J=RELATION[:KEY=VALUE]",
        required = true
    )]
    pub edits: Vec<String>,
    /// Write both graphs and the per-step errors to this JSON file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// The edit grammar, shown by `--help`.
pub const EDIT_HELP: &str = "Edits: I-J=RELATION[:KEY=VALUE]
  I, J       keypoint numbers (unordered, I != J)
  RELATION   none | spring | rod
  KEY=VALUE  spring: rest=LENGTH; rod: length=LENGTH (world units, the frame spans 160);
             left out, the inferred parameter is kept, or a new relation takes the
             keypoints' current distance
Examples: --edit 1-3=spring:rest=60 --edit 0-2=none";

/// Runs `vcdn counterfactual`.
pub fn run(args: CounterfactualArgs) -> anyhow::Result<()> {
    let ins = Inspection::prepare(&args.inspect)?;
    let edits: Vec<Edit> = args
        .edits
        .iter()
        .map(|e| Edit::parse(e, ins.nodes()))
        .collect::<Result<_, _>>()?;
    let factual_graph = PairGraph::from_inferred(&ins.inferred);
    let edited = ins.edited(&factual_graph, &edits)?;
    let resimulated = ins.resimulate(&edits)?;
    let rec = match args.recording.sink(None) {
        Some(sink) => Some(Recording::open(
            &sink,
            "counterfactual",
            viz::blueprint::rollout(),
        )?),
        None => None,
    };
    let stream = rec.as_ref().map(|r| &r.rec);
    if let Some(s) = stream {
        ins.log_observation(s)?;
    }
    let factual = ins.log_branch(stream, "factual", &factual_graph, None)?;
    let counterfactual =
        ins.log_branch(stream, "counterfactual", &edited, resimulated.as_deref())?;
    println!("inferred graph:\n");
    print_graph(&factual.graph);
    println!("\nedited graph ({}):\n", args.edits.join(", "));
    print_graph(&counterfactual.graph);
    print_errors(&[&factual, &counterfactual]);
    if let Some(path) = &args.json {
        write_json(
            path,
            &serde_json::json!({
                "source": ins.source.name,
                "edits": args.edits,
                "resimulated_truth": resimulated.is_some(),
                "branches": [factual, counterfactual],
            }),
        )?;
    }
    if let Some(rec) = rec {
        rec.finish()?;
    }
    Ok(())
}
