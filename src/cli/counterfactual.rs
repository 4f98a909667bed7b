//! `vcdn counterfactual`: edit edges of the inferred graph and re-roll from the same history;
//! on simulated episodes the truth of the edited world is re-simulated by rapier from the same
//! state with the same forces. Factual and counterfactual branches are logged side by side.

use std::path::PathBuf;

use clap::Args;

use super::common::{
    parse_edits, print_errors, print_graph, report_saved, InspectArgs, RecordingArgs, EDIT_HELP,
};
use crate::io::write_json;
use crate::viz::{self, recording::Recording};

/// Arguments of `vcdn counterfactual`.
#[derive(Debug, Args)]
#[command(after_help = EDIT_HELP)]
pub struct CounterfactualArgs {
    /// The checkpoint, source, observed frames, history and rollout length.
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
    /// Where to send the Rerun recording of both branches (none by default).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// Runs `vcdn counterfactual`.
pub fn run(args: CounterfactualArgs) -> anyhow::Result<()> {
    let models = args.inspect.models()?;
    let edits = parse_edits(&args.edits, &models)?;
    let ins = args.inspect.inspect(models, true)?;
    let factual = ins.branch("factual", &ins.inferred_graph(), None)?;
    let counterfactual = ins.counterfactual("counterfactual", &edits)?;
    let sink = args.recording.sink(None);
    if let Some(sink) = &sink {
        let branches = [&factual, &counterfactual];
        let rec = Recording::open(
            sink,
            "counterfactual",
            viz::inspection::layout(&ins, &branches),
        )?;
        viz::inspection::log_observation(&rec.rec, &ins)?;
        viz::inspection::log_branches(&rec.rec, &ins, &branches, Some(&factual), 0)?;
        rec.finish()?;
        report_saved(sink);
    }
    println!("inferred graph:\n");
    print_graph(&factual.graph);
    println!("\nedited graph ({}):\n", args.edits.join(", "));
    print_graph(&counterfactual.graph);
    print_errors(&[&factual, &counterfactual], Some(&factual));
    if let Some(path) = &args.json {
        write_json(
            path,
            &serde_json::json!({
                "source": ins.source.name,
                "edits": args.edits,
                "resimulated_truth": counterfactual.resimulated,
                "branches": [factual, counterfactual],
            }),
        )?;
    }
    Ok(())
}
