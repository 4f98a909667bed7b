//! `vcdn train perception`: train a Transporter on a dataset folder, resumably.

use std::path::PathBuf;

use anyhow::{bail, Context as _};
use candle_core::{Device, IndexOp};
use clap::Args;

use super::super::common::{
    agree, agree_optional, ranges, record_resumed_stage, recorded_command, resumed_data_change,
    RecordingArgs, TrainingProgress,
};
use crate::data::dataset::Dataset;
use crate::model::perception::{
    PerceptionConfig, Transporter, MAX_IMAGE_SIZE, MAX_KEYPOINTS, MAX_NF,
};
use crate::train::frames::FrameBank;
use crate::train::perception::{
    fixed_pairs, InvStdWarmup, Pairing, PerceptionRun, PerceptionTrainOptions, TrainObserver,
};
use crate::viz::{self, paths, recording::Recording};

/// Arguments of `vcdn train perception`. Options left out take their default on a new run
/// and the run's recorded value on `--resume`; given with `--resume`, `--steps` (a new total
/// beyond the current step), `--lr` and the loss terms change the run (and are recorded),
/// any other option must agree with the record.
#[derive(Debug, Args)]
pub struct TrainPerceptionArgs {
    /// Dataset folder (vcdn or reference layout; `train/` + `valid/`, or flat with the last 5%
    /// of episodes held out). Repeatable: the datasets' training episodes are pooled, and so
    /// are their validation episodes (e.g. one dataset per number of balls).
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// Checkpoint folder to write (and to resume from with --resume).
    #[arg(long)]
    pub out: PathBuf,
    /// Total optimiser steps [default: 5000].
    #[arg(long, value_parser = ranges::count(1, 10_000_000))]
    pub steps: Option<usize>,
    /// Pairs per step [default: 16].
    #[arg(long, value_parser = ranges::count(1, 4096))]
    pub batch: Option<usize>,
    /// Adam learning rate [default: 0.001].
    #[arg(long, value_parser = ranges::positive(1.0))]
    pub lr: Option<f64>,
    /// Seed of initialisation and batch sampling [default: 0].
    #[arg(long)]
    pub seed: Option<u64>,
    /// Number of keypoints [default: 5].
    #[arg(long, value_parser = ranges::count(1, MAX_KEYPOINTS as u64))]
    pub keypoints: Option<usize>,
    /// Base width of the CNNs [default: 16].
    #[arg(long, value_parser = ranges::count(1, MAX_NF as u64))]
    pub nf: Option<usize>,
    /// Inverse standard deviation of the Gaussian heatmaps [default: 10].
    #[arg(long, value_parser = ranges::positive(1000.0))]
    pub inv_std: Option<f64>,
    /// Model input size in pixels, a multiple of 4 [default: 64].
    #[arg(long, value_parser = ranges::count(8, MAX_IMAGE_SIZE as u64))]
    pub image_size: Option<usize>,
    /// Frames kept in memory per episode (evenly spaced) [default: all].
    #[arg(long, value_parser = ranges::count(1, 1_000_000))]
    pub frames_per_episode: Option<usize>,
    /// Validate every this many steps (0: only at the end) [default: 250].
    #[arg(long, value_parser = ranges::count(0, 10_000_000))]
    pub valid_every: Option<usize>,
    /// Checkpoint every this many steps (and every 10 minutes, at the end and on a signal)
    /// [default: 250].
    #[arg(long, value_parser = ranges::count(0, 10_000_000))]
    pub checkpoint_every: Option<usize>,
    /// Fixed validation pairs [default: 64].
    #[arg(long, value_parser = ranges::count(0, 100_000))]
    pub valid_pairs: Option<usize>,
    /// How training pairs are drawn: any (independent random frames, as the reference) or
    /// same-episode (two frames of one episode) [default: any].
    #[arg(long, value_enum)]
    pub pairs: Option<Pairing>,
    /// Start the heatmaps broader: inv_std START at the first step of this run, growing
    /// geometrically to --inv-std over STEPS steps (so that keypoints far from every object
    /// still get a gradient). With --resume, the schedule starts at the resumed step.
    #[arg(long, value_name = "START,STEPS", value_parser = parse_inv_std_warmup)]
    pub inv_std_warmup: Option<(f64, usize)>,
    /// Weight of a temporal keypoint-consistency term added to the reference loss: half of
    /// each batch's targets are the frame after another item's target, and the keypoints of
    /// the two are pulled together (so that a keypoint follows one ball instead of hopping
    /// between look-alikes) [default: 0, the reference loss alone]. With --resume, replaces
    /// the run's weight.
    #[arg(long, value_parser = ranges::number(0.0, 1e4))]
    pub consistency: Option<f64>,
    /// At every validation, restart one keypoint that is dead (stays at one spot over the
    /// validation frames) or follows another one, as a detector of the object the model
    /// reconstructs worst (an object no keypoint covers). With --resume, switches it on.
    #[arg(long)]
    pub revive_dead: bool,
    /// Weight of a keypoint-appearance term: source and target are also painted from their
    /// keypoints alone, one colour per keypoint shared by the batch, so that each keypoint
    /// keeps to one object (for worlds of uniformly coloured objects such as Ball)
    /// [default: 0]. With --resume, replaces the run's weight.
    #[arg(long, value_parser = ranges::number(0.0, 1e4))]
    pub appearance: Option<f64>,
    /// Also train on a copy of every training episode degraded like a lossy video (4:2:0
    /// chroma, JPEG quantisation at a random quality, sometimes a slight blur), so that the
    /// keypoints hold on compressed recordings (MP4). With --resume, switches it on.
    #[arg(long)]
    pub augment_codec: bool,
    /// Start a new run from the weights of a trained perception (a checkpoint folder or its
    /// `.safetensors` file) instead of a random initialisation: the same architecture, or one
    /// with more keypoints, whose extra keypoints start still and are placed by
    /// --revive-dead on what the given model's keypoints do not cover.
    #[arg(long, value_name = "CHECKPOINT", conflicts_with = "resume")]
    pub init_from: Option<PathBuf>,
    /// Continue the run saved in --out with its recorded options.
    #[arg(long)]
    pub resume: bool,
    /// Where to send the Rerun recording of the training and validation losses and sample
    /// reconstructions (none by default).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// Shows the perception training's loss and validation loss, and in the recording a fixed
/// validation pair with its reconstruction and keypoint heatmaps.
struct Observer {
    progress: TrainingProgress,
    sample: Option<(candle_core::Tensor, candle_core::Tensor)>,
}

/// Logs the validation loss and `sample`'s reconstruction by `model` into `rec`.
fn log_validation(
    rec: &rerun::RecordingStream,
    valid_loss: f64,
    sample: &Option<(candle_core::Tensor, candle_core::Tensor)>,
    model: &Transporter,
) -> anyhow::Result<()> {
    rec.log(paths::VALID_LOSS, &rerun::Scalars::single(valid_loss))?;
    if let Some((s, t)) = sample {
        let out = model.reconstruct(s, t, false)?;
        let size = model.config.image_size as u32;
        let kp = out.target_keypoints.i(0)?;
        let heat = model.gaussian_heatmaps(&kp.unsqueeze(0)?)?.i(0)?;
        for (name, image) in [
            ("source", s),
            ("target", t),
            ("reconstruction", &out.output),
        ] {
            viz::perception::log_rgb(
                rec,
                &format!("{}/{name}", paths::TRAIN_SAMPLE),
                &viz::perception::model_image_to_rgb(&image.i(0)?)?,
            )?;
        }
        viz::perception::log_rgba(
            rec,
            &format!("{}/heatmaps", paths::TRAIN_SAMPLE),
            &viz::perception::heatmap_image(&heat, size)?,
        )?;
    }
    Ok(())
}

impl TrainObserver for Observer {
    fn on_step(&mut self, step: usize, total: usize, loss: f64) {
        self.progress.step(step, total, loss, 4);
    }

    fn on_validation(&mut self, step: usize, valid_loss: f64, model: &Transporter) {
        self.progress
            .println(&format!("step {step}: validation loss {valid_loss:.5}"));
        let sample = &self.sample;
        self.progress
            .record(step, |rec| log_validation(rec, valid_loss, sample, model));
    }

    fn on_note(&mut self, line: &str) {
        self.progress.println(line);
    }
}

/// Runs `vcdn train perception`.
pub fn run(args: TrainPerceptionArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let datasets: Vec<Dataset> = args
        .data
        .iter()
        .map(|d| Dataset::open(d))
        .collect::<crate::Result<_>>()?;
    let (mut run, frames_per_episode) = if args.resume {
        resume(&args, &datasets, &device)?
    } else {
        if args
            .out
            .join(crate::model::checkpoint::PERCEPTION_FILE)
            .exists()
        {
            bail!(
                "{} already holds a checkpoint (pass --resume to continue it)",
                args.out.display()
            );
        }
        let architecture = PerceptionConfig {
            num_keypoints: args.keypoints.unwrap_or(5),
            nf: args.nf.unwrap_or(16),
            inv_std: args.inv_std.unwrap_or(10.0),
            image_size: args.image_size.unwrap_or(64),
        };
        architecture.validate().map_err(crate::Error::usage)?;
        let options = PerceptionTrainOptions {
            architecture,
            steps: args.steps.unwrap_or(5000),
            batch: args.batch.unwrap_or(16),
            lr: args.lr.unwrap_or(1e-3),
            seed: args.seed.unwrap_or(0),
            valid_every: args.valid_every.unwrap_or(250),
            checkpoint_every: args.checkpoint_every.unwrap_or(250),
            valid_pairs: args.valid_pairs.unwrap_or(64),
            pairs: args.pairs.unwrap_or_default(),
            inv_std_warmup: args.inv_std_warmup.map(|(start, steps)| InvStdWarmup {
                start,
                from_step: 0,
                steps,
            }),
            consistency: args.consistency.unwrap_or(0.0),
            revive_dead: args.revive_dead,
            appearance: args.appearance.unwrap_or(0.0),
            augment_codec: args.augment_codec,
        };
        options
            .validate()
            .map_err(|e| crate::Error::usage(e.to_string()))?;
        let mut run = PerceptionRun::new(&args.out, options, &device)?;
        run.record
            .insert("command".into(), recorded_command().into());
        run.record.insert(
            "data".into(),
            Dataset::describe_all(&datasets, args.frames_per_episode),
        );
        if let Some(source) = &args.init_from {
            let file = if source.is_dir() {
                source.join(crate::model::checkpoint::PERCEPTION_FILE)
            } else {
                source.clone()
            };
            let started = run
                .init_from(&file)
                .with_context(|| format!("cannot start from {}", file.display()))?;
            let from = started.keypoints;
            run.record.insert(
                "init_from".into(),
                serde_json::json!({
                    "weights": file.display().to_string(),
                    "fingerprint": format!("{:016x}", started.fingerprint),
                    "keypoints": from,
                }),
            );
            eprintln!(
                "starting from {} ({from} keypoints of {})",
                file.display(),
                run.options.architecture.num_keypoints
            );
        }
        (run, args.frames_per_episode)
    };
    run.options.validate()?;
    let (mut train_entries, mut valid_entries) = (Vec::new(), Vec::new());
    for dataset in &datasets {
        let (t, v) = dataset.split();
        train_entries.extend(t);
        valid_entries.extend(v);
    }
    let size = run.options.architecture.image_size;
    eprintln!(
        "loading frames of {} training and {} validation episodes",
        train_entries.len(),
        valid_entries.len()
    );
    let codec_seed = run.options.augment_codec.then_some(run.options.seed);
    let train = FrameBank::load(&train_entries, size, frames_per_episode, codec_seed)?;
    // Validation stays on clean frames, comparable with runs trained without the augmentation.
    let valid = FrameBank::load(&valid_entries, size, frames_per_episode, None)?;
    eprintln!(
        "{} training frames, {} validation frames",
        train.len(),
        valid.len()
    );
    let rec = match args.recording.sink(None) {
        Some(sink) => Some(Recording::open(
            &sink,
            "train perception",
            viz::blueprint::training(),
        )?),
        None => None,
    };
    let sample = fixed_pairs(&valid, 1, 7, run.options.pairs)
        .first()
        .map(|&(s, t)| (valid.batch(&[s], &device), valid.batch(&[t], &device)));
    let sample = match sample {
        Some((s, t)) => Some((s?, t?)),
        None => None,
    };
    let mut observer = Observer {
        progress: TrainingProgress::new(run.options.steps, run.adam.step, rec),
        sample,
    };
    let summary = run.train(&train, &valid, &mut observer, &device)?;
    observer.progress.finish()?;
    eprintln!(
        "{} at step {} of {}: train loss {:.5}, validation loss {}, {:.0} s of training; checkpoint in {}",
        if summary.interrupted { "stopped" } else { "finished" },
        summary.steps_done,
        run.options.steps,
        summary.last_train_loss,
        summary.last_valid_loss.map_or("-".into(), |v| format!("{v:.5}")),
        summary.train_secs,
        args.out.display()
    );
    Ok(())
}

/// The run saved in `args.out` with its recorded options, changed where `args` may change
/// them (and the change recorded), refused where they conflict; and the frames kept per
/// episode it was trained with.
fn resume(
    args: &TrainPerceptionArgs,
    datasets: &[Dataset],
    device: &Device,
) -> anyhow::Result<(PerceptionRun, Option<usize>)> {
    let mut run = PerceptionRun::resume(&args.out, device)
        .with_context(|| format!("cannot resume from {}", args.out.display()))?;
    let o = run.options.clone();
    let a = o.architecture;
    agree("--batch", args.batch, o.batch)?;
    agree("--seed", args.seed, o.seed)?;
    agree("--keypoints", args.keypoints, a.num_keypoints)?;
    agree("--nf", args.nf, a.nf)?;
    agree("--inv-std", args.inv_std, a.inv_std)?;
    agree("--image-size", args.image_size, a.image_size)?;
    agree("--valid-every", args.valid_every, o.valid_every)?;
    agree(
        "--checkpoint-every",
        args.checkpoint_every,
        o.checkpoint_every,
    )?;
    agree("--valid-pairs", args.valid_pairs, o.valid_pairs)?;
    agree("--pairs", args.pairs, o.pairs)?;
    let recorded_frames = run
        .record
        .get("data")
        .and_then(|d| d.get("frames_per_episode"))
        .and_then(serde_json::Value::as_u64)
        .map(|v| v as usize);
    let frames_per_episode = agree_optional(
        "--frames-per-episode",
        args.frames_per_episode,
        recorded_frames,
    )?;
    let mut changed = serde_json::Map::new();
    if let Some(steps) = args.steps {
        run.set_steps(steps)?;
        changed.insert("steps".into(), serde_json::json!([o.steps, steps]));
    }
    if let Some(lr) = args.lr.filter(|lr| *lr != o.lr) {
        run.set_lr(lr);
        changed.insert("lr".into(), serde_json::json!([o.lr, lr]));
    }
    if let Some((start, steps)) = args.inv_std_warmup {
        run.options.inv_std_warmup = Some(InvStdWarmup {
            start,
            from_step: run.adam.step,
            steps,
        });
        changed.insert("inv_std_warmup".into(), serde_json::json!([start, steps]));
    }
    if let Some(w) = args.consistency.filter(|w| *w != o.consistency) {
        run.options.consistency = w;
        changed.insert("consistency".into(), serde_json::json!([o.consistency, w]));
    }
    if args.revive_dead && !o.revive_dead {
        run.options.revive_dead = true;
        changed.insert("revive_dead".into(), serde_json::json!([false, true]));
    }
    if args.augment_codec && !o.augment_codec {
        run.options.augment_codec = true;
        changed.insert("augment_codec".into(), serde_json::json!([false, true]));
    }
    if let Some(w) = args.appearance.filter(|w| *w != o.appearance) {
        run.options.appearance = w;
        changed.insert("appearance".into(), serde_json::json!([o.appearance, w]));
    }
    // New data (say, more ball counts for a perception with more keypoints) is recorded with
    // the stage; the original "data" stays the first stage's.
    let data = Dataset::describe_all(datasets, frames_per_episode);
    if let Some(change) = resumed_data_change(&run.record, &data) {
        changed.insert("data".into(), change);
    }
    run.options
        .validate()
        .map_err(|e| crate::Error::usage(e.to_string()))?;
    let (step, total) = (run.adam.step, run.options.steps);
    record_resumed_stage(&mut run.record, &args.out, step, total, changed)?;
    eprintln!(
        "resuming {} at step {} of {}",
        args.out.display(),
        run.adam.step,
        run.options.steps
    );
    Ok((run, frames_per_episode))
}

fn parse_inv_std_warmup(s: &str) -> Result<(f64, usize), String> {
    let (start, steps) = s
        .split_once(',')
        .ok_or_else(|| format!("expected START,STEPS (e.g. 3,1500), got {s:?}"))?;
    let start: f64 = start
        .trim()
        .parse()
        .map_err(|_| format!("START must be a number, got {start:?}"))?;
    let steps: usize = steps
        .trim()
        .parse()
        .map_err(|_| format!("STEPS must be a whole number, got {steps:?}"))?;
    if !(start.is_finite() && start > 0.0 && start <= 1000.0) {
        return Err(format!("START must be in (0, 1000], got {start}"));
    }
    Ok((start, steps))
}
