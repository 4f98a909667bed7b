//! `vcdn train dynamics`: train the inference + dynamics modules (or the no-inference
//! baseline) on keypoint tracks of a dataset folder, resumably.

use std::path::PathBuf;

use anyhow::{bail, Context as _};
use candle_core::Device;
use clap::Args;

use super::super::common::{
    agree, agree_optional, perception_source, ranges, record_resumed_stage, recorded_command,
    resumed_data_change, tracks_with_progress, KeypointsFrom, RecordingArgs, TrainingProgress,
};
use crate::data::dataset::Dataset;
use crate::model::checkpoint::Checkpoint;
use crate::model::discovery::{CausalConfig, Variant};
use crate::model::dynamics::RelationForm;
use crate::model::inference::DEFAULT_PARAM_OFFSET;
use crate::model::tracks::Track;
use crate::train::dynamics::{DynamicsObserver, DynamicsRun, DynamicsTrainOptions};
use crate::viz::{self, paths, recording::Recording};

/// Arguments of `vcdn train dynamics`. Options left out take their default on a new run and
/// the run's recorded value on `--resume`; given with `--resume`, `--steps` (a new total beyond
/// the current step), `--lr` and `--keypoints` change the run (and are recorded),
/// `--targets-from-truth` and `--freeze-dynamics` switch on, any other option must agree with
/// the record.
#[derive(Debug, Args)]
pub struct TrainDynamicsArgs {
    /// Dataset folder with ground truth and frames. Repeatable: the datasets' training
    /// episodes are pooled, and so are their validation episodes (e.g. one dataset per number
    /// of balls; each step draws its batch from the episodes of one ball count). On --resume
    /// the datasets may change (a fine-tuning stage); the change is recorded.
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// Checkpoint folder to write (and to resume from with --resume).
    #[arg(long)]
    pub out: PathBuf,
    /// Perception checkpoint whose keypoints to train on [default: the one in --out].
    #[arg(long)]
    pub perception: Option<PathBuf>,
    /// Keypoint source [default: perception].
    #[arg(long, value_enum)]
    pub keypoints: Option<KeypointsFrom>,
    /// full: inference + dynamics; baseline: dynamics with the graph drawn from the prior.
    #[arg(long, value_enum, default_value_t = Variant::Full)]
    pub variant: Variant,
    /// Total optimiser steps [default: 6000].
    #[arg(long, value_parser = ranges::count(1, 10_000_000))]
    pub steps: Option<usize>,
    /// Episodes per step [default: 16].
    #[arg(long, value_parser = ranges::count(1, 4096))]
    pub batch: Option<usize>,
    /// Adam learning rate [default: 0.0005].
    #[arg(long, value_parser = ranges::positive(1.0))]
    pub lr: Option<f64>,
    /// Seed of initialisation and sampling [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Width of every graph network [default: 64].
    #[arg(long, value_parser = ranges::count(1, 1024))]
    pub hidden: Option<usize>,
    /// Rollout steps of the loss [default: 1]. One step is what made the Ball edge types
    /// discoverable: over 5 or 20 steps the error compounding from the velocity dominates the
    /// likelihood and the relations barely move it (see docs/training-notes.md).
    #[arg(long, value_parser = ranges::count(1, 1000))]
    pub rollout: Option<usize>,
    /// How edges act in the dynamics: central (a learned restoring force along the line
    /// between two keypoints, from the stretch against the edge parameter) or message (an
    /// interaction network with learned messages, as the cloth checkpoint) [default: central].
    #[arg(long, value_enum)]
    pub relations: Option<RelationForm>,
    /// The edge parameter as a length: the pair's mean observed distance plus a learned
    /// offset of at most this much, in keypoint units (default with --relations central:
    /// 0.3, 24 world units; 0, or the default with message: unbounded).
    #[arg(long, value_parser = ranges::number(0.0, 10.0))]
    pub param_offset: Option<f64>,
    /// Half-width in frames of a moving average over the keypoints the inference module
    /// observes (0: none) [default: 0]; detected keypoints jitter.
    #[arg(long, value_parser = ranges::count(0, 50))]
    pub smoothing: Option<usize>,
    /// Ablation: keep the edge parameter out of the dynamics.
    #[arg(long)]
    pub no_edge_param: bool,
    /// Upper bound of the predicted log standard deviation (units of 1/200 of the keypoint
    /// range), in (-4, 6] [default: 3]; lower makes the mean explain the interactions instead
    /// of the variance.
    #[arg(long, value_parser = ranges::number(-3.99, 6.0))]
    pub log_std_max: Option<f64>,
    /// Prior over the edge types, comma-separated, type 0 ("no relation") first; its length
    /// is the number of edge types [default: the Ball world's 0.4,0.3,0.3; the reference's
    /// cloth model uses 0.85,0.15].
    #[arg(long, value_name = "P0,P1,...")]
    pub prior: Option<String>,
    /// History frames of the dynamics (2: position and velocity) [default: 2].
    #[arg(long, value_parser = ranges::count(2, 50))]
    pub history: Option<usize>,
    /// Correction passes of the central dynamics: each adds per edge type a learned law of
    /// the stretch at the positions the forces so far reach, so that the constraints on one
    /// ball act together [default: 0]. On --resume it may grow (the new passes start at
    /// zero effect; recorded).
    #[arg(long, value_parser = ranges::count(0, 8))]
    pub passes: Option<usize>,
    /// Rollout curriculum: start at 2 steps, one more every this many steps (0: off)
    /// [default: 100].
    #[arg(long, value_parser = ranges::count(0, 10_000_000))]
    pub curriculum_every: Option<usize>,
    /// Fewest observed frames given to the inference module in training [default: 20].
    #[arg(long, value_parser = ranges::count(1, 100_000))]
    pub min_observed: Option<usize>,
    /// Most observed frames given to the inference module in training [default: the episode
    /// length].
    #[arg(long, value_parser = ranges::count(1, 100_000))]
    pub max_observed: Option<usize>,
    /// Weight of KL(posterior || prior) [default: 1].
    #[arg(long, value_parser = ranges::number(0.0, 1e4))]
    pub kl_weight: Option<f64>,
    /// Steps during which the dynamics sees the edge parameter as 0, so that the edge types
    /// must carry the relations [default: 0].
    #[arg(long, value_parser = ranges::count(0, 10_000_000))]
    pub param_warmup: Option<usize>,
    /// Weight of KL(average posterior || prior) over each batch: keeps one edge type from
    /// taking every pair (0: off) [default: 0].
    #[arg(long, value_parser = ranges::number(0.0, 1e4))]
    pub marginal_kl: Option<f64>,
    /// Weight of the mean per-pair entropy of the edge-type posterior: with --marginal-kl
    /// (and a small --kl-weight) it rewards confident, diverse edge types (0: off)
    /// [default: 0].
    #[arg(long, value_parser = ranges::number(0.0, 1e4))]
    pub type_entropy: Option<f64>,
    /// Diagnostic probe (not discovery): add this weight times the cross-entropy between the
    /// edge-type logits and the training tracks' true relations, to measure whether the
    /// inference module can separate them at all (0: off) [default: 0].
    #[arg(long, value_parser = ranges::number(0.0, 1e4))]
    pub supervise_types: Option<f64>,
    /// With detected keypoints: the dynamics trains on the true positions of the balls the
    /// keypoints follow, while the inference module observes the detected keypoints (the
    /// simulated positions are used, never the graph). Kept on --resume once set.
    #[arg(long)]
    pub targets_from_truth: bool,
    /// Train the inference module only, the dynamics module's weights held (for a stage on
    /// detected keypoints after one on true positions). Kept on --resume once set.
    #[arg(long)]
    pub freeze_dynamics: bool,
    /// Validate every this many steps [default: 200; may change on --resume, recorded].
    #[arg(long, value_parser = ranges::count(0, 10_000_000))]
    pub valid_every: Option<usize>,
    /// Checkpoint every this many steps (and every 10 minutes, at the end and on a signal)
    /// [default: 500; may change on --resume, recorded].
    #[arg(long, value_parser = ranges::count(0, 10_000_000))]
    pub checkpoint_every: Option<usize>,
    /// Continue the run saved in --out with its recorded options.
    #[arg(long)]
    pub resume: bool,
    /// Where to send the Rerun recording of the training loss and the validation likelihood
    /// and edge accuracy (none by default).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// Shows the dynamics training's loss, validation likelihood and edge accuracy.
struct Observer(TrainingProgress);

impl DynamicsObserver for Observer {
    fn on_step(&mut self, step: usize, total: usize, loss: f64) {
        self.0.step(step, total, loss, 3);
    }

    fn on_validation(&mut self, step: usize, nll: f64, edge_accuracy: Option<f64>) {
        self.0.println(&format!(
            "step {step}: validation NLL {nll:.4}, edge accuracy {}",
            edge_accuracy.map_or("-".into(), |a| format!("{:.1}%", 100.0 * a))
        ));
        self.0.record(step, |rec| {
            rec.log(paths::VALID_NLL, &rerun::Scalars::single(nll))?;
            if let Some(a) = edge_accuracy {
                rec.log(paths::VALID_EDGE_ACCURACY, &rerun::Scalars::single(a))?;
            }
            Ok(())
        });
    }
}

/// Runs `vcdn train dynamics`.
pub fn run(args: TrainDynamicsArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let datasets: Vec<Dataset> = args
        .data
        .iter()
        .map(|d| Dataset::open(d))
        .collect::<crate::Result<_>>()?;
    let data = Dataset::describe_all(&datasets, None);
    let (mut run, from) = if args.resume {
        resume(&args, &data, &device)?
    } else {
        if args.out.join(args.variant.file()).exists() {
            bail!(
                "{} already holds {} (pass --resume to continue it)",
                args.out.display(),
                args.variant.file()
            );
        }
        let relations = args.relations.unwrap_or(RelationForm::Central);
        let options = DynamicsTrainOptions {
            architecture: architecture(&args, relations)?,
            variant: args.variant,
            steps: args.steps.unwrap_or(6000),
            batch: args.batch.unwrap_or(16),
            lr: args.lr.unwrap_or(5e-4),
            seed: args.seed.unwrap_or(0),
            min_observed: args.min_observed.unwrap_or(20),
            max_observed: args.max_observed,
            rollout: args.rollout.unwrap_or(1),
            curriculum_every: args.curriculum_every.unwrap_or(100),
            kl_weight: args.kl_weight.unwrap_or(1.0),
            param_warmup: args.param_warmup.unwrap_or(0),
            marginal_kl_weight: args.marginal_kl.unwrap_or(0.0),
            type_entropy_weight: args.type_entropy.unwrap_or(0.0),
            supervise_types_weight: args.supervise_types.unwrap_or(0.0),
            targets_from_truth: args.targets_from_truth,
            freeze_dynamics: args.freeze_dynamics,
            valid_every: args.valid_every.unwrap_or(200),
            checkpoint_every: args.checkpoint_every.unwrap_or(500),
        };
        if options.supervise_types_weight > 0.0 && options.architecture.prior.len() != 3 {
            return Err(crate::Error::usage(
                "--supervise-types needs the three edge types none, spring, rod",
            )
            .into());
        }
        let from = args.keypoints.unwrap_or(KeypointsFrom::Perception);
        let mut run = DynamicsRun::new(&args.out, options, &device)?;
        run.record
            .insert("command".into(), recorded_command().into());
        run.record.insert("data".into(), data);
        (run, from)
    };
    let perception = perception_source(
        from,
        args.perception.as_deref(),
        &Checkpoint::Folder(args.out.clone()),
    )?;
    run.record.insert(
        "keypoints".into(),
        match &perception {
            Some(p) => format!("detected by perception checkpoint {}", p.label()),
            None => "ground truth".to_string(),
        }
        .into(),
    );
    let (mut train, mut valid) = (Vec::new(), Vec::new());
    for dataset in &datasets {
        let (train_entries, valid_entries) = dataset.split();
        let cache = dataset.root.join(".vcdn-cache");
        let tracks = |entries: &[_]| {
            tracks_with_progress(entries, perception.as_ref(), false, &cache, &device)
        };
        train.extend(tracks(&train_entries)?);
        valid.extend(tracks(&valid_entries)?);
    }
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
    let mut observer = Observer(TrainingProgress::new(run.options.steps, run.adam.step, rec));
    let summary = run.train(&train, &valid, &mut observer, &device)?;
    observer.0.finish()?;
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

/// The architecture a new run's options describe.
fn architecture(args: &TrainDynamicsArgs, relations: RelationForm) -> anyhow::Result<CausalConfig> {
    let mut architecture = CausalConfig::ball();
    let hidden = args.hidden.unwrap_or(64);
    architecture.inference.hidden = hidden;
    architecture.dynamics.hidden = hidden;
    architecture.dynamics.history = args.history.unwrap_or(2);
    architecture.dynamics.passes = args.passes.unwrap_or(0);
    if architecture.dynamics.passes > 0 && relations != RelationForm::Central {
        return Err(crate::Error::usage(
            "--passes needs the central dynamics (--relations central)",
        )
        .into());
    }
    architecture.dynamics.edge_param = !args.no_edge_param;
    architecture.dynamics.relations = relations;
    architecture.inference.smoothing = args.smoothing.unwrap_or(0);
    architecture.inference.param_offset = match (args.param_offset, relations) {
        (Some(0.0), _) => None,
        (Some(o), _) => Some(o),
        (None, RelationForm::Central) => Some(DEFAULT_PARAM_OFFSET),
        (None, RelationForm::Message) => None,
    };
    architecture.dynamics.log_std_max = args
        .log_std_max
        .unwrap_or(crate::model::dynamics::LOG_STD_RANGE.1);
    if let Some(text) = &args.prior {
        let prior = parse_prior(text)?;
        architecture.inference.edge_types = prior.len();
        architecture.dynamics.edge_types = prior.len();
        architecture.prior = prior;
    }
    architecture.validate().map_err(crate::Error::usage)?;
    Ok(architecture)
}

/// `--prior P0,P1,...`: two or three positive probabilities that sum to 1.
fn parse_prior(text: &str) -> anyhow::Result<Vec<f64>> {
    let prior: Vec<f64> = text
        .split(',')
        .map(|v| v.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .map_err(|_| {
            crate::Error::usage(format!(
                "--prior: '{text}' is not a comma-separated list of probabilities"
            ))
        })?;
    let sum: f64 = prior.iter().sum();
    if !(2..=3).contains(&prior.len())
        || prior.iter().any(|&p| !(p.is_finite() && p > 0.0))
        || !sum.is_finite()
        || (sum - 1.0).abs() > 1e-6
    {
        return Err(crate::Error::usage(format!(
            "--prior {text}: give two or three positive probabilities that sum to 1 (none, spring, rod)"
        ))
        .into());
    }
    Ok(prior)
}

/// Where a run's keypoints came from, as its record says.
fn recorded_keypoints(run: &DynamicsRun) -> KeypointsFrom {
    match run
        .record
        .get("keypoints")
        .and_then(serde_json::Value::as_str)
    {
        Some(k) if k.starts_with("ground truth") => KeypointsFrom::GroundTruth,
        _ => KeypointsFrom::Perception,
    }
}

/// The run saved in `args.out` with its recorded options, changed where `args` may change
/// them (and the change recorded), refused where they conflict; and its keypoint source.
fn resume(
    args: &TrainDynamicsArgs,
    data: &serde_json::Value,
    device: &Device,
) -> anyhow::Result<(DynamicsRun, KeypointsFrom)> {
    let (mut run, saved_passes) =
        DynamicsRun::resume_with_passes(&args.out, args.variant, device, args.passes)
            .with_context(|| format!("cannot resume from {}", args.out.display()))?;
    let o = run.options.clone();
    let (inf, dynm) = (o.architecture.inference, o.architecture.dynamics);
    // A new keypoint source starts a fine-tuning stage (say, on detected keypoints after
    // training on true positions); the change is recorded like one of the step count.
    let recorded = recorded_keypoints(&run);
    let from = args.keypoints.unwrap_or(recorded);
    agree("--batch", args.batch, o.batch)?;
    agree("--seed", args.seed, o.seed)?;
    agree("--hidden", args.hidden, dynm.hidden)?;
    agree("--rollout", args.rollout, o.rollout)?;
    agree("--relations", args.relations, dynm.relations)?;
    agree_optional(
        "--param-offset",
        args.param_offset.filter(|v| *v != 0.0),
        inf.param_offset,
    )?;
    agree("--smoothing", args.smoothing, inf.smoothing)?;
    agree(
        "--no-edge-param",
        args.no_edge_param.then_some(false),
        dynm.edge_param,
    )?;
    agree("--log-std-max", args.log_std_max, dynm.log_std_max)?;
    agree(
        "--prior",
        args.prior.as_deref().map(parse_prior).transpose()?,
        o.architecture.prior.clone(),
    )?;
    agree("--history", args.history, dynm.history)?;
    agree(
        "--curriculum-every",
        args.curriculum_every,
        o.curriculum_every,
    )?;
    agree("--min-observed", args.min_observed, o.min_observed)?;
    agree_optional("--max-observed", args.max_observed, o.max_observed)?;
    agree("--kl-weight", args.kl_weight, o.kl_weight)?;
    agree("--param-warmup", args.param_warmup, o.param_warmup)?;
    agree("--marginal-kl", args.marginal_kl, o.marginal_kl_weight)?;
    agree("--type-entropy", args.type_entropy, o.type_entropy_weight)?;
    agree(
        "--supervise-types",
        args.supervise_types,
        o.supervise_types_weight,
    )?;
    let mut changed = serde_json::Map::new();
    if o.architecture.dynamics.passes != saved_passes {
        changed.insert(
            "passes".into(),
            serde_json::json!([saved_passes, o.architecture.dynamics.passes]),
        );
    }
    // How often to validate and save schedules the run without changing what it learns: a
    // stage may change them (validation on more, larger graphs costs more), recorded.
    if let Some(v) = args.valid_every.filter(|v| *v != o.valid_every) {
        run.options.valid_every = v;
        changed.insert("valid_every".into(), serde_json::json!([o.valid_every, v]));
    }
    if let Some(v) = args.checkpoint_every.filter(|v| *v != o.checkpoint_every) {
        run.options.checkpoint_every = v;
        changed.insert(
            "checkpoint_every".into(),
            serde_json::json!([o.checkpoint_every, v]),
        );
    }
    if let Some(steps) = args.steps {
        run.set_steps(steps)?;
        changed.insert("steps".into(), serde_json::json!([o.steps, steps]));
    }
    if let Some(lr) = args.lr.filter(|lr| *lr != o.lr) {
        run.set_lr(lr);
        changed.insert("lr".into(), serde_json::json!([o.lr, lr]));
    }
    if from != recorded {
        changed.insert(
            "keypoints".into(),
            serde_json::json!([format!("{recorded:?}"), format!("{from:?}")]),
        );
    }
    // New data starts a fine-tuning stage too (say, on more ball counts): the datasets of
    // the stage are recorded, the original "data" stays the first stage's.
    if let Some(change) = resumed_data_change(&run.record, data) {
        changed.insert("data".into(), change);
    }
    if args.targets_from_truth && !o.targets_from_truth {
        run.options.targets_from_truth = true;
        changed.insert(
            "targets_from_truth".into(),
            serde_json::json!([false, true]),
        );
    }
    if args.freeze_dynamics && !o.freeze_dynamics {
        run.options.freeze_dynamics = true;
        changed.insert("freeze_dynamics".into(), serde_json::json!([false, true]));
    }
    let (step, total) = (run.adam.step, run.options.steps);
    record_resumed_stage(&mut run.record, &args.out, step, total, changed)?;
    eprintln!(
        "resuming {} ({}) at step {} of {}",
        args.out.display(),
        args.variant.section(),
        run.adam.step,
        run.options.steps
    );
    Ok((run, from))
}
