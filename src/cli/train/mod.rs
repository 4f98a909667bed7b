//! `vcdn train`: train a module resumably: the perception module (Transporter keypoints) or
//! the inference and dynamics modules (or the no-inference baseline).

use clap::{Args, Subcommand};

pub mod dynamics;
pub mod perception;

/// Arguments of `vcdn train`.
#[derive(Debug, Args)]
pub struct TrainArgs {
    /// Which module to train, with that module's arguments.
    #[command(subcommand)]
    pub what: TrainWhat,
}

/// What to train.
#[derive(Debug, Subcommand)]
pub enum TrainWhat {
    /// The perception module (Transporter keypoints).
    Perception(perception::TrainPerceptionArgs),
    /// The inference and dynamics modules (or the no-inference baseline) on keypoint tracks.
    Dynamics(dynamics::TrainDynamicsArgs),
}

/// Runs `vcdn train`.
pub fn run(args: TrainArgs) -> anyhow::Result<()> {
    match args.what {
        TrainWhat::Perception(a) => perception::run(a),
        TrainWhat::Dynamics(a) => dynamics::run(a),
    }
}

/// The data change a resumed stage records, `[before, after]`, or `None` when its datasets
/// are the ones the run last trained on (the first stage's `data`, or the latest change).
/// Datasets are compared by folder and manifest, not by how their description is formatted.
fn data_change(
    record: &serde_json::Map<String, serde_json::Value>,
    data: &serde_json::Value,
) -> Option<serde_json::Value> {
    let key = |data: &serde_json::Value| -> Vec<(String, String)> {
        let one = |d: &serde_json::Value| {
            (
                d["root"].as_str().unwrap_or_default().to_string(),
                d["manifest"].to_string(),
            )
        };
        match data.get("datasets").and_then(|d| d.as_array()) {
            Some(many) => many.iter().map(one).collect(),
            None => vec![one(data)],
        }
    };
    let now = record
        .get("resume_commands")
        .and_then(|r| r.as_array())
        .and_then(|r| r.iter().rev().find_map(|c| c["changed"].get("data")))
        .map(|d| d[1].clone())
        .or_else(|| record.get("data").cloned());
    (now.as_ref().map(key) != Some(key(data)))
        .then(|| serde_json::json!([now.unwrap_or(serde_json::Value::Null), data]))
}
