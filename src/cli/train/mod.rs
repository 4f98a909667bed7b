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
