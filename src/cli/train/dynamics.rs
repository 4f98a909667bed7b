//! `vcdn train dynamics`: train the inference + dynamics modules (or the no-inference
//! baseline) on keypoint tracks of a dataset folder, resumably.

use std::path::PathBuf;

use anyhow::{bail, Context as _};
use candle_core::Device;
use clap::Args;
use indicatif::ProgressBar;

use super::super::common::{
    perception_source, progress, recorded_command, tracks_with_progress, KeypointsFrom,
    RecordingArgs,
};
use crate::data::dataset::Dataset;
use crate::model::checkpoint::Checkpoint;
use crate::model::discovery::{CausalConfig, Variant};
use crate::model::dynamics::RelationForm;
use crate::model::inference::DEFAULT_PARAM_OFFSET;
use crate::model::tracks::Track;
use crate::train::dynamics::{DynamicsObserver, DynamicsRun, DynamicsTrainOptions};
use crate::viz::{self, paths, recording::Recording};

/// Arguments of `vcdn train dynamics`.
#[derive(Debug, Args)]
pub struct TrainDynamicsArgs {
    /// Dataset folder with ground truth and frames.
    #[arg(long)]
    pub data: PathBuf,
    /// Checkpoint folder to write (and to resume from with --resume).
    #[arg(long)]
    pub out: PathBuf,
    /// Perception checkpoint whose keypoints to train on (default: the one in --out).
    #[arg(long)]
    pub perception: Option<PathBuf>,
    /// Keypoint source.
    #[arg(long, value_enum, default_value_t = KeypointsFrom::Perception)]
    pub keypoints: KeypointsFrom,
    /// full: inference + dynamics; baseline: dynamics with the graph drawn from the prior.
    #[arg(long, value_enum, default_value_t = Variant::Full)]
    pub variant: Variant,
    /// Total optimiser steps.
    #[arg(long, default_value_t = 6000)]
    pub steps: usize,
    /// Episodes per step.
    #[arg(long, default_value_t = 16)]
    pub batch: usize,
    /// Adam learning rate.
    #[arg(long, default_value_t = 5e-4)]
    pub lr: f64,
    /// Seed of initialisation and sampling.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Width of every graph network.
    #[arg(long, default_value_t = 64)]
    pub hidden: usize,
    /// Rollout steps of the loss. One step (the default) is what made the Ball edge types
    /// discoverable here: over 5 or 20 steps the error compounding from the velocity
    /// dominates the likelihood and the relations barely move it (see the README).
    #[arg(long, default_value_t = 1)]
    pub rollout: usize,
    /// How edges act in the dynamics: central (a learned restoring force along the line
    /// between two keypoints, from the stretch against the edge parameter) or message (an
    /// interaction network with learned messages, as the cloth checkpoint).
    #[arg(long, value_enum, default_value_t = RelationForm::Central)]
    pub relations: RelationForm,
    /// The edge parameter as a length: the pair's mean observed distance plus a learned
    /// offset of at most this much, in keypoint units (default with --relations central:
    /// 0.3, 24 world units; 0, or the default with message: unbounded).
    #[arg(long)]
    pub param_offset: Option<f64>,
    /// Half-width in frames of a moving average over the keypoints the inference module
    /// observes (0: none); detected keypoints jitter.
    #[arg(long, default_value_t = 0)]
    pub smoothing: usize,
    /// Ablation: keep the edge parameter out of the dynamics.
    #[arg(long)]
    pub no_edge_param: bool,
    /// Upper bound of the predicted log standard deviation (units of 1/200 of the keypoint
    /// range); lower makes the mean explain the interactions instead of the variance.
    #[arg(long, default_value_t = crate::model::dynamics::LOG_STD_RANGE.1)]
    pub log_std_max: f64,
    /// Prior over the edge types, comma-separated, type 0 ("no relation") first; its length
    /// is the number of edge types (default: the Ball world's 0.4,0.3,0.3; the reference's
    /// cloth model uses 0.85,0.15).
    #[arg(long, value_name = "P0,P1,...")]
    pub prior: Option<String>,
    /// History frames of the dynamics (2: position and velocity).
    #[arg(long, default_value_t = 2)]
    pub history: usize,
    /// Rollout curriculum: start at 2 steps, one more every this many steps (0: off).
    #[arg(long, default_value_t = 100)]
    pub curriculum_every: usize,
    /// Fewest observed frames given to the inference module in training.
    #[arg(long, default_value_t = 20)]
    pub min_observed: usize,
    /// Most observed frames given to the inference module in training (default: the
    /// episode length).
    #[arg(long)]
    pub max_observed: Option<usize>,
    /// Weight of KL(posterior || prior).
    #[arg(long, default_value_t = 1.0)]
    pub kl_weight: f64,
    /// Steps during which the dynamics sees the edge parameter as 0, so that the edge types
    /// must carry the relations (without it one type took every pair).
    #[arg(long, default_value_t = 0)]
    pub param_warmup: usize,
    /// Weight of KL(average posterior || prior) over each batch: keeps one edge type from
    /// taking every pair (0: off).
    #[arg(long, default_value_t = 0.0)]
    pub marginal_kl: f64,
    /// Weight of the mean per-pair entropy of the edge-type posterior: with --marginal-kl
    /// (and a small --kl-weight) it rewards confident, diverse edge types (0: off).
    #[arg(long, default_value_t = 0.0)]
    pub type_entropy: f64,
    /// Diagnostic probe (not discovery): add this weight times the cross-entropy between the
    /// edge-type logits and the training tracks' true relations, to measure whether the
    /// inference module can separate them at all (0: off).
    #[arg(long, default_value_t = 0.0)]
    pub supervise_types: f64,
    /// With detected keypoints: the dynamics trains on the true positions of the balls the
    /// keypoints follow, while the inference module observes the detected keypoints (the
    /// simulated positions are used, never the graph). Kept on --resume once set.
    #[arg(long)]
    pub targets_from_truth: bool,
    /// Train the inference module only, the dynamics module's weights held (for a stage on
    /// detected keypoints after one on true positions). Kept on --resume once set.
    #[arg(long)]
    pub freeze_dynamics: bool,
    /// Validate every this many steps.
    #[arg(long, default_value_t = 200)]
    pub valid_every: usize,
    /// Checkpoint every this many steps (and every 10 minutes, at the end and on Ctrl-C).
    #[arg(long, default_value_t = 500)]
    pub checkpoint_every: usize,
    /// Continue the run saved in --out (its options are kept; --steps may extend it).
    #[arg(long)]
    pub resume: bool,
    /// Where to send the Rerun recording of the training loss, validation NLL and edge accuracy
    /// (none by default).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

struct Observer {
    bar: ProgressBar,
    rec: Option<Recording>,
    error: Option<anyhow::Error>,
}

impl DynamicsObserver for Observer {
    fn on_step(&mut self, step: usize, total: usize, loss: f64) {
        self.bar.set_length(total as u64);
        self.bar.set_position(step as u64);
        self.bar.set_message(format!("loss {loss:.3}"));
        if self.bar.is_hidden() && (step.is_multiple_of(50) || step == total) {
            let eta = self.bar.eta().as_secs();
            eprintln!(
                "step {step}/{total}: loss {loss:.4} (ETA {}h{:02}m)",
                eta / 3600,
                eta / 60 % 60
            );
        }
        if let Some(rec) = &self.rec {
            rec.rec.set_time_sequence(paths::TIMELINE_STEP, step as i64);
            if let Err(e) = rec
                .rec
                .log(paths::TRAIN_LOSS, &rerun::Scalars::single(loss))
            {
                self.error.get_or_insert(e.into());
            }
        }
    }

    fn on_validation(&mut self, step: usize, nll: f64, edge_accuracy: Option<f64>) {
        let line = format!(
            "step {step}: validation NLL {nll:.4}, edge accuracy {}",
            edge_accuracy.map_or("-".into(), |a| format!("{:.1}%", 100.0 * a))
        );
        // A hidden bar (no terminal) drops println: write the line to stderr instead.
        if self.bar.is_hidden() {
            eprintln!("{line}");
        } else {
            self.bar.println(line);
        }
        if let Some(rec) = &self.rec {
            rec.rec.set_time_sequence(paths::TIMELINE_STEP, step as i64);
            let mut r = rec.rec.log(paths::VALID_NLL, &rerun::Scalars::single(nll));
            if let (Ok(()), Some(a)) = (&r, edge_accuracy) {
                r = rec
                    .rec
                    .log(paths::VALID_EDGE_ACCURACY, &rerun::Scalars::single(a));
            }
            if let Err(e) = r {
                self.error.get_or_insert(e.into());
            }
        }
    }
}

/// Runs `vcdn train dynamics`.
pub fn run(args: TrainDynamicsArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let dataset = Dataset::open(&args.data)?;
    let perception = perception_source(
        args.keypoints,
        args.perception.as_deref(),
        &Checkpoint::Folder(args.out.clone()),
    )?;
    let mut run = if args.resume {
        let mut run = DynamicsRun::resume(&args.out, args.variant, Some(args.steps), &device)
            .with_context(|| format!("cannot resume from {}", args.out.display()))?;
        run.options.targets_from_truth |= args.targets_from_truth;
        run.options.freeze_dynamics |= args.freeze_dynamics;
        eprintln!(
            "resuming {} ({}) at step {} of {}",
            args.out.display(),
            args.variant.section(),
            run.adam.step,
            run.options.steps
        );
        run
    } else {
        if args.out.join(args.variant.file()).exists() {
            bail!(
                "{} already holds {} (pass --resume to continue it)",
                args.out.display(),
                args.variant.file()
            );
        }
        if args.batch == 0 || args.steps == 0 || args.rollout == 0 || args.hidden == 0 {
            bail!("--batch, --steps, --rollout and --hidden must be positive");
        }
        let mut architecture = CausalConfig::ball();
        architecture.inference.hidden = args.hidden;
        architecture.dynamics.hidden = args.hidden;
        architecture.dynamics.history = args.history;
        architecture.dynamics.edge_param = !args.no_edge_param;
        architecture.dynamics.relations = args.relations;
        architecture.inference.smoothing = args.smoothing;
        architecture.inference.param_offset = match (args.param_offset, args.relations) {
            (Some(o), _) if !(o.is_finite() && o >= 0.0) => {
                bail!("--param-offset {o}: give a length of at least 0 (0: unbounded)")
            }
            (Some(0.0), _) => None,
            (Some(o), _) => Some(o),
            (None, RelationForm::Central) => Some(DEFAULT_PARAM_OFFSET),
            (None, RelationForm::Message) => None,
        };
        if !(args.log_std_max > crate::model::dynamics::LOG_STD_RANGE.0 && args.log_std_max <= 6.0)
        {
            anyhow::bail!(
                "--log-std-max {}: give a bound in ({}, 6]",
                args.log_std_max,
                crate::model::dynamics::LOG_STD_RANGE.0
            );
        }
        architecture.dynamics.log_std_max = args.log_std_max;
        if let Some(text) = &args.prior {
            let prior: Vec<f64> = text
                .split(',')
                .map(|v| v.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|_| {
                    anyhow::anyhow!(
                        "--prior: '{text}' is not a comma-separated list of probabilities"
                    )
                })?;
            let sum: f64 = prior.iter().sum();
            if prior.len() < 2 || prior.iter().any(|&p| p <= 0.0) || (sum - 1.0).abs() > 1e-6 {
                bail!("--prior {text}: give at least two positive probabilities that sum to 1");
            }
            if prior.len() > 3 {
                bail!("--prior {text}: at most 3 edge types (none, spring, rod) can be named");
            }
            architecture.inference.edge_types = prior.len();
            architecture.dynamics.edge_types = prior.len();
            architecture.prior = prior;
        }
        if args.supervise_types > 0.0 && architecture.prior.len() != 3 {
            bail!("--supervise-types needs the three edge types none, spring, rod");
        }
        let options = DynamicsTrainOptions {
            architecture,
            variant: args.variant,
            steps: args.steps,
            batch: args.batch,
            lr: args.lr,
            seed: args.seed,
            min_observed: args.min_observed,
            max_observed: args.max_observed,
            rollout: args.rollout,
            curriculum_every: args.curriculum_every,
            kl_weight: args.kl_weight,
            param_warmup: args.param_warmup,
            marginal_kl_weight: args.marginal_kl,
            type_entropy_weight: args.type_entropy,
            supervise_types_weight: args.supervise_types,
            targets_from_truth: args.targets_from_truth,
            freeze_dynamics: args.freeze_dynamics,
            valid_every: args.valid_every,
            checkpoint_every: args.checkpoint_every,
        };
        let mut run = DynamicsRun::new(&args.out, options, &device)?;
        run.record
            .insert("command".into(), recorded_command().into());
        run.record.insert("data".into(), dataset.describe(None));
        run
    };
    run.record.insert(
        "keypoints".into(),
        match &perception {
            Some(p) => format!("detected by perception checkpoint {}", p.label()),
            None => "ground truth".to_string(),
        }
        .into(),
    );
    let (train_entries, valid_entries) = dataset.split();
    let cache = dataset.root.join(".vcdn-cache");
    let train = tracks_with_progress(&train_entries, perception.as_ref(), &cache, &device)?;
    let valid = tracks_with_progress(&valid_entries, perception.as_ref(), &cache, &device)?;
    match mean_keypoint_mse(&train) {
        Some(mse) => eprintln!(
            "{} training and {} validation tracks (keypoint MSE against the balls {mse:.4})",
            train.len(),
            valid.len()
        ),
        None => eprintln!(
            "{} training and {} validation tracks",
            train.len(),
            valid.len()
        ),
    }
    let rec = match args.recording.sink(None) {
        Some(sink) => Some(Recording::open(
            &sink,
            "train dynamics",
            viz::blueprint::dynamics_training(),
        )?),
        None => None,
    };
    let mut observer = Observer {
        bar: progress(run.options.steps as u64, "training"),
        rec,
        error: None,
    };
    let summary = run.train(&train, &valid, &mut observer, &device)?;
    observer.bar.finish_and_clear();
    if let Some(e) = observer.error.take() {
        return Err(e.context("training finished, but the recording failed"));
    }
    if let Some(rec) = observer.rec.take() {
        rec.finish()?;
    }
    let names = run
        .relation_names
        .as_ref()
        .map(|n| {
            let list = n.iter().map(|k| k.name()).collect::<Vec<_>>().join(", ");
            format!("learned types named [{list}]")
        })
        .unwrap_or_else(|| {
            "learned types unnamed (no ground-truth graph; type 0 is 'none')".into()
        });
    eprintln!(
        "{} at step {} of {}: train loss {:.4}, validation NLL {}, edge accuracy {}, {:.0} s of training; {}; checkpoint in {}",
        if summary.interrupted { "stopped" } else { "finished" },
        summary.steps_done,
        run.options.steps,
        summary.last_train_loss,
        summary.last_valid_nll.map_or("-".into(), |v| format!("{v:.4}")),
        summary
            .last_valid_edge_accuracy
            .map_or("-".into(), |a| format!("{:.1}%", 100.0 * a)),
        summary.train_secs,
        names,
        args.out.display()
    );
    Ok(())
}

fn mean_keypoint_mse(tracks: &[Track]) -> Option<f64> {
    let v: Vec<f64> = tracks
        .iter()
        .filter_map(|t| t.truth.as_ref())
        // Tracks with a true graph follow balls; cloth tracks are their own reference.
        .filter(|x| x.pairs.iter().any(Option::is_some))
        .map(|x| x.keypoint_mse)
        .collect();
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}
