//! `vcdn train`: train a module resumably: the perception module (Transporter keypoints) or
//! the inference and dynamics modules (or the no-inference baseline).

use clap::{Args, Subcommand};
use indicatif::ProgressBar;
use rerun::RecordingStream;

use super::common::training_progress;
use crate::viz::{paths, recording::Recording};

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

/// What a training shows as it runs, the same for every module: a progress bar (where there is
/// no terminal, a background run writing a log, a line every 50 steps instead), lines above
/// it, and the curves in the Rerun recording. A failing recording does not stop the training:
/// its first error is kept and fails the run once the checkpoint is written.
struct Progress {
    bar: ProgressBar,
    rec: Option<Recording>,
    error: Option<anyhow::Error>,
}

impl Progress {
    /// For a run of `total` steps with `done` done, recording into `rec`.
    fn new(total: usize, done: usize, rec: Option<Recording>) -> Self {
        Progress {
            bar: training_progress(total, done),
            rec,
            error: None,
        }
    }

    /// Training step `step` of `total` with loss `loss` (shown with `digits` decimals).
    fn step(&mut self, step: usize, total: usize, loss: f64, digits: usize) {
        self.bar.set_length(total as u64);
        self.bar.set_position(step as u64);
        self.bar.set_message(format!("loss {loss:.digits$}"));
        if self.bar.is_hidden() && (step.is_multiple_of(50) || step == total) {
            let eta = self.bar.eta().as_secs();
            eprintln!(
                "step {step}/{total}: loss {loss:.0$} (ETA {1}h{2:02}m)",
                digits + 1,
                eta / 3600,
                eta / 60 % 60
            );
        }
        self.record(step, |rec| {
            Ok(rec.log(paths::TRAIN_LOSS, &rerun::Scalars::single(loss))?)
        });
    }

    /// A line above the bar (on stderr where the bar is hidden: a hidden bar drops it).
    fn println(&self, line: &str) {
        if self.bar.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bar.println(line);
        }
    }

    /// Logs into the recording (if any) at training step `step`, keeping the first error.
    fn record(&mut self, step: usize, log: impl FnOnce(&RecordingStream) -> anyhow::Result<()>) {
        let Some(rec) = &self.rec else { return };
        rec.rec.set_time_sequence(paths::TIMELINE_STEP, step as i64);
        if let Err(e) = log(&rec.rec) {
            self.error.get_or_insert(e);
        }
    }

    /// Clears the bar and closes the recording; the recording's first error fails the run.
    fn finish(self) -> anyhow::Result<()> {
        self.bar.finish_and_clear();
        if let Some(e) = self.error {
            return Err(e.context("training finished, but the recording failed"));
        }
        if let Some(rec) = self.rec {
            rec.finish()?;
        }
        Ok(())
    }
}
