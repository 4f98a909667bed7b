//! Training the Transporter: Adam on `10 * MSE(reconstruction, target)`, where each pair is a
//! random frame of a random episode (source) and another random frame of a random episode
//! (target), as the reference trains it.
//!
//! A run is a checkpoint folder: `perception.safetensors`, `optimizer.safetensors` (Adam's
//! moments) and `config.json` (architecture, command, data, progress, metrics), all written
//! atomically at intervals, at the end and on Ctrl-C. `resume` continues from them, with the
//! same random stream as an uninterrupted run (batches are drawn from a generator seeded by
//! the run seed and the step number).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::adam::{Adam, AdamConfig};
use super::frames::FrameBank;
use crate::error::{Error, Result};
use crate::model::checkpoint::{
    parse_safetensors, safetensors_bytes, CheckpointConfig, PerceptionSection, PERCEPTION_FILE,
};
use crate::model::perception::{with_batch_norm_momentum, PerceptionConfig, Transporter};

/// File name of the optimizer state inside a checkpoint folder.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// The keypoint head's weights `[K, 4 nf, 1, 1]` and bias `[K]`: one heatmap per keypoint.
pub const HEAD_WEIGHT: &str = "keypoint_predictor.model.15.weight";
/// See [`HEAD_WEIGHT`].
pub const HEAD_BIAS: &str = "keypoint_predictor.model.15.bias";

/// Everything a perception training run needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PerceptionTrainOptions {
    /// The Transporter to train.
    pub architecture: PerceptionConfig,
    /// Optimiser steps in all (a resumed run continues up to it).
    pub steps: usize,
    /// (source, target) pairs per step.
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Seed of the initialisation and of every step's pairs (step `s` draws from its own stream, so
    /// a resumed run continues the same sequence).
    pub seed: u64,
    /// Validation every this many steps (0: only at the end).
    pub valid_every: usize,
    /// Checkpoint every this many steps (0: none by count); a run also saves every 10
    /// minutes, at the end and on Ctrl-C.
    pub checkpoint_every: usize,
    /// Number of fixed validation pairs.
    pub valid_pairs: usize,
    /// How source and target frames are paired.
    #[serde(default)]
    pub pairs: Pairing,
    /// Broader Gaussian heatmaps early in training (see [`InvStdWarmup`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inv_std_warmup: Option<InvStdWarmup>,
    /// Weight of the temporal keypoint-consistency term (0: the reference loss alone; see
    /// [`consistency_loss`]).
    #[serde(default)]
    pub consistency: f64,
    /// Restart dead keypoints at every validation (see [`PerceptionRun::revive_dead_keypoints`]).
    #[serde(default)]
    pub revive_dead: bool,
    /// Weight of the keypoint-appearance term (0: off; see [`appearance_loss`]).
    #[serde(default)]
    pub appearance: f64,
    /// Train on a lossy-video copy of every training episode as well (see
    /// [`super::codec`]; its draws are seeded by `seed`).
    #[serde(default)]
    pub augment_codec: bool,
}

impl PerceptionTrainOptions {
    /// Checks the loss weights against each other and the batch.
    pub fn validate(&self) -> Result<()> {
        self.architecture.validate().map_err(Error::invalid)?;
        if !(self.batch >= 1 && self.steps >= 1 && self.lr.is_finite() && self.lr > 0.0) {
            return Err(Error::invalid(format!(
                "training needs a batch and steps of at least 1 and a positive learning rate, got {}, {} and {}",
                self.batch, self.steps, self.lr
            )));
        }
        for (name, w) in [
            ("consistency", self.consistency),
            ("appearance", self.appearance),
        ] {
            if !(w.is_finite() && w >= 0.0) {
                return Err(Error::invalid(format!(
                    "the {name} weight must be a non-negative number, not {w}"
                )));
            }
        }
        // A training step keeps about twenty feature maps of `nf` channels at the input size
        // for the source and the target of every pair (forward and backward).
        let a = &self.architecture;
        crate::io::check_memory(
            (self.batch * 2 * a.image_size * a.image_size * a.nf * 4 * 20) as f64,
            &format!(
                "a training step at batch {} on {}x{} inputs with nf {}",
                self.batch, a.image_size, a.image_size, a.nf
            ),
        )?;
        if self.consistency > 0.0 && !self.batch.is_multiple_of(2) {
            return Err(Error::invalid(format!(
                "the consistency term pairs batch items: the batch must be even, not {}",
                self.batch
            )));
        }
        Ok(())
    }
}

/// A schedule for the heatmaps' `inv_std`: it starts at `start` at step `from_step` and grows
/// geometrically to the architecture's value over `steps` steps, then stays there.
///
/// Why: a keypoint whose Gaussian overlaps no ball changes nothing in the reconstruction, so it
/// gets no gradient and stays where it is (a "dead" keypoint, typically at the image centre).
/// A broad Gaussian reaches the balls nearby, so moving towards an uncovered ball lowers the
/// loss; narrowing it afterwards gives the sharp keypoints of the final model.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InvStdWarmup {
    /// The `inv_std` up to step `from_step`.
    pub start: f64,
    /// Step at which the growth starts.
    pub from_step: usize,
    /// Steps over which it grows to the architecture's value (0: no warm-up).
    pub steps: usize,
}

impl InvStdWarmup {
    /// The `inv_std` to train step `step` with, for the final value `target`.
    pub fn at(&self, step: usize, target: f64) -> f64 {
        if self.steps == 0 || step >= self.from_step + self.steps {
            return target;
        }
        let t = step.saturating_sub(self.from_step) as f64 / self.steps as f64;
        self.start * (target / self.start).powf(t)
    }
}

/// How a training pair is drawn.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum Pairing {
    /// Source and target are independent random frames of random episodes (the reference's way).
    #[default]
    Any,
    /// Source and target are random frames of one random episode (the same scene).
    SameEpisode,
}

impl Pairing {
    /// Draws one (source, target) pair of frame indices.
    pub fn draw(self, bank: &FrameBank, rng: &mut impl Rng) -> (usize, usize) {
        match self {
            Pairing::Any => (random_frame(bank, rng), random_frame(bank, rng)),
            Pairing::SameEpisode => {
                let (start, len) = bank.episodes[rng.random_range(0..bank.episodes.len())];
                (
                    start + rng.random_range(0..len),
                    start + rng.random_range(0..len),
                )
            }
        }
    }
}

/// What a finished or interrupted run reports.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct RunSummary {
    /// Optimiser steps taken so far, over every session of the run.
    pub steps_done: usize,
    /// The reference loss (`10 * MSE`) of the last training step, without the extra terms (NaN
    /// before the first step).
    pub last_train_loss: f64,
    /// The validation loss of the last validation (`None` before the first, or without validation
    /// frames).
    pub last_valid_loss: Option<f64>,
    /// Wall-clock seconds spent training, summed over resumed sessions.
    pub train_secs: f64,
    /// Whether the session stopped on Ctrl-C before `steps`.
    pub interrupted: bool,
}

/// Receives progress; the command line draws it (progress bar, Rerun curves).
pub trait TrainObserver {
    /// After every step.
    fn on_step(&mut self, _step: usize, _total: usize, _loss: f64) {}
    /// After every validation, with the model to inspect.
    fn on_validation(&mut self, _step: usize, _valid_loss: f64, _model: &Transporter) {}
    /// A line worth telling the user (a restarted keypoint, ...).
    fn on_note(&mut self, _line: &str) {}
}

/// How each keypoint behaves over probe pairs of neighbouring frames (evaluation mode).
#[derive(Debug, Clone, PartialEq)]
pub struct KeypointUsage {
    /// Per keypoint, the root-mean-square deviation of its position from its mean over the
    /// probe frames (normalised units; a keypoint that never leaves one spot is near 0).
    pub spread: Vec<f64>,
    /// Per keypoint, the mean squared jump between neighbouring frames (hops between objects
    /// make it large).
    pub hops: Vec<f64>,
    /// `positions[t][k]`, the probe keypoints.
    pub positions: Vec<Vec<[f64; 2]>>,
}

/// Why a keypoint is restarted.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Restart {
    /// It barely moves over the probe frames (spread below [`DEAD_SPREAD`]).
    Dead,
    /// Follows the given lower-numbered keypoint.
    Duplicate(usize),
}

/// Training batches averaged by [`PerceptionRun::recalibrate_batch_norm`].
pub const RECALIBRATION_BATCHES: usize = 32;

/// Below this spread a keypoint counts as dead: the balls of the Ball world range over most
/// of the image (spread ~0.3-0.5), a dead keypoint sits at the image centre (~0.01-0.05).
pub const DEAD_SPREAD: f64 = 0.1;

/// Two keypoints closer than this (normalised units; a ball's radius is 0.075, so two balls'
/// centres are never closer than 0.15) sit on the same object in that frame.
pub const DUPLICATE_DISTANCE: f64 = 0.1;

/// Two keypoints that sit on the same object ([`DUPLICATE_DISTANCE`]) in at least this
/// fraction of the probe frames duplicate each other. Not all of them: in a world of varying
/// ball counts a keypoint may double up on one ball in the videos of many balls and float
/// in the others (measured: a spare keypoint on the black ball beside another, 0.06 apart,
/// in the third of the probes that had one).
pub const DUPLICATE_FRACTION: f64 = 0.25;

impl KeypointUsage {
    /// From keypoints `[2P, K, 2]` of P (frame, next frame) pairs, interleaved.
    pub fn measure(keypoints: &Tensor) -> candle_core::Result<Self> {
        let (n, k, _) = keypoints.dims3()?;
        let kp: Vec<Vec<Vec<f32>>> = keypoints.to_vec3()?;
        let positions: Vec<Vec<[f64; 2]>> = kp
            .iter()
            .map(|f| f.iter().map(|p| [p[0] as f64, p[1] as f64]).collect())
            .collect();
        let mut spread = vec![0.0; k];
        let mut hops = vec![0.0; k];
        for j in 0..k {
            let mean = |c: usize| positions.iter().map(|f| f[j][c]).sum::<f64>() / n as f64;
            let (mx, my) = (mean(0), mean(1));
            let var = positions
                .iter()
                .map(|f| (f[j][0] - mx).powi(2) + (f[j][1] - my).powi(2))
                .sum::<f64>()
                / n as f64;
            spread[j] = var.sqrt();
            let pairs = n / 2;
            hops[j] = (0..pairs)
                .map(|p| {
                    let (a, b) = (positions[2 * p][j], positions[2 * p + 1][j]);
                    (a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)
                })
                .sum::<f64>()
                / pairs.max(1) as f64;
        }
        Ok(KeypointUsage {
            spread,
            hops,
            positions,
        })
    }

    /// The fraction of probe frames in which keypoints `a` and `b` are within
    /// [`DUPLICATE_DISTANCE`] of each other.
    pub fn together(&self, a: usize, b: usize) -> f64 {
        let n = self.positions.len().max(1) as f64;
        self.positions
            .iter()
            .filter(|f| {
                ((f[a][0] - f[b][0]).powi(2) + (f[a][1] - f[b][1]).powi(2)).sqrt()
                    < DUPLICATE_DISTANCE
            })
            .count() as f64
            / n
    }

    /// Mean distance between keypoints `a` and `b` over the probe frames.
    pub fn distance(&self, a: usize, b: usize) -> f64 {
        let n = self.positions.len().max(1) as f64;
        self.positions
            .iter()
            .map(|f| ((f[a][0] - f[b][0]).powi(2) + (f[a][1] - f[b][1]).powi(2)).sqrt())
            .sum::<f64>()
            / n
    }

    /// The keypoints to restart: dead ones, and each live one that duplicates a live
    /// lower-numbered one; none while every keypoint is dead (a network that has not started
    /// to learn).
    pub fn restarts(&self) -> Vec<(usize, Restart)> {
        let k = self.spread.len();
        let live = |j: usize| self.spread[j] >= DEAD_SPREAD;
        // Before any keypoint moves, nothing has been learnt to restart from.
        if !(0..k).any(live) {
            return Vec::new();
        }
        (0..k)
            .filter_map(|j| {
                if !live(j) {
                    return Some((j, Restart::Dead));
                }
                (0..j)
                    .find(|&i| live(i) && self.together(i, j) >= DUPLICATE_FRACTION)
                    .map(|i| (j, Restart::Duplicate(i)))
            })
            .collect()
    }
}

/// A heatmap-head row (weights, bias) that detects features like `seed` (the detector's
/// features at a poorly reconstructed object) against the average feature `mean` and against
/// every feature of `taken` (what the live keypoints sit on): the least-norm row whose logit
/// at `seed` exceeds the others' by at least 10, so the softmax concentrates on such places,
/// found by coordinate ascent on the dual of that hard-margin problem. Without `taken` it is
/// `10 (seed - mean) / |seed - mean|^2`; a margin that cannot be met (a seed that mixes the
/// others) is approached as far as 200 sweeps get. `i` and a little noise from `rng` set
/// restarted keypoints of one call apart.
pub fn separating_head_row(
    seed: &[f32],
    mean: &[f32],
    taken: &[Vec<f32>],
    rng: &mut impl Rng,
    i: usize,
) -> (Vec<f32>, f32) {
    const GAP: f32 = 10.0;
    let diffs: Vec<Vec<f32>> = std::iter::once(mean)
        .chain(taken.iter().map(Vec::as_slice))
        .map(|n| seed.iter().zip(n).map(|(s, v)| s - v).collect())
        .collect();
    let dot = |a: &[f32], b: &[f32]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
    let norms: Vec<f32> = diffs.iter().map(|d| dot(d, d).max(1e-12)).collect();
    let mut alpha = vec![0.0f32; diffs.len()];
    let mut w = vec![0.0f32; seed.len()];
    for _ in 0..200 {
        let mut moved = 0.0f32;
        for (j, d) in diffs.iter().enumerate() {
            let next = (alpha[j] + (GAP - dot(&w, d)) / norms[j]).max(0.0);
            let step = next - alpha[j];
            if step != 0.0 {
                for (wv, dv) in w.iter_mut().zip(d) {
                    *wv += step * dv;
                }
                alpha[j] = next;
                moved += step.abs();
            }
        }
        if moved < 1e-6 {
            break;
        }
    }
    let jitter = 0.02 * (1 + i) as f32;
    let row: Vec<f32> = w
        .iter()
        .map(|v| v * (1.0 + jitter * rng.random_range(-1.0f32..1.0)))
        .collect();
    let bias = -dot(&row, mean);
    (row, bias)
}

/// Parameters that receive gradients (BatchNorm running statistics do not).
fn trainable(varmap: &VarMap) -> Vec<(String, candle_core::Var)> {
    let data = varmap.data().lock().expect("var map lock");
    let mut vars: Vec<(String, candle_core::Var)> = data
        .iter()
        .filter(|(k, _)| !k.ends_with("running_mean") && !k.ends_with("running_var"))
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    vars
}

/// The weights of `model`/`varmap` in the reference's layout: parameters, BatchNorm
/// statistics, `num_batches_tracked` and the position grids, with architecture metadata.
pub fn perception_tensors(
    varmap: &VarMap,
    model: &Transporter,
    step: usize,
) -> Result<HashMap<String, Tensor>> {
    let mut out: HashMap<String, Tensor> = varmap
        .data()
        .lock()
        .expect("var map lock")
        .iter()
        .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
        .collect();
    out.insert(
        "keypoint_predictor.integrater.pos_x".into(),
        model.keypoint_predictor.pos_x.clone(),
    );
    out.insert(
        "keypoint_predictor.integrater.pos_y".into(),
        model.keypoint_predictor.pos_y.clone(),
    );
    let tracked: Vec<String> = out
        .keys()
        .filter_map(|k| {
            k.strip_suffix(".running_mean")
                .map(|p| format!("{p}.num_batches_tracked"))
        })
        .collect();
    for key in tracked {
        let t = Tensor::new(&[step as i64], &Device::Cpu).map_err(Error::from)?;
        out.insert(key, t);
    }
    Ok(out)
}

fn metadata(cfg: &PerceptionConfig, step: usize) -> HashMap<String, String> {
    HashMap::from([
        ("n_kp".to_string(), cfg.num_keypoints.to_string()),
        ("nf_hidden_kp".to_string(), cfg.nf.to_string()),
        ("inv_std".to_string(), cfg.inv_std.to_string()),
        ("image_size".to_string(), cfg.image_size.to_string()),
        ("step".to_string(), step.to_string()),
        ("source".to_string(), format!("vcdn {} perception checkpoint", env!("CARGO_PKG_VERSION"))),
        ("layout".to_string(), "PyTorch names and layouts: Conv2d weight [out,in,kh,kw], ConvTranspose2d weight [in,out,kh,kw]".to_string()),
    ])
}

/// What [`PerceptionRun::init_from`] started a run from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct StartedFrom {
    /// The source's keypoint count (at most the run's).
    pub keypoints: usize,
    /// FNV-1a fingerprint of the source file's bytes.
    pub fingerprint: u64,
}

/// A training run in progress.
pub struct PerceptionRun {
    /// The run's folder: weights, optimizer state and `config.json`.
    pub out: PathBuf,
    /// The run's options (saved in `config.json`, so that `--resume` needs nothing else).
    pub options: PerceptionTrainOptions,
    /// The trained variables, under the reference's parameter names.
    pub varmap: VarMap,
    /// The network the variables back.
    pub model: Transporter,
    /// The optimiser with its state.
    pub adam: Adam,
    /// Free-form description stored in `config.json` (command, data, ...).
    pub record: serde_json::Map<String, serde_json::Value>,
    /// Seconds trained in earlier sessions of this run (read back from `config.json` on resume).
    pub train_secs: f64,
}

impl PerceptionRun {
    /// A fresh run writing into `out`.
    pub fn new(out: &Path, options: PerceptionTrainOptions, device: &Device) -> Result<Self> {
        // Fail before training, not at the first checkpoint.
        CheckpointConfig::read(out)?;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let model = Transporter::new(options.architecture, vb).map_err(Error::from)?;
        seeded_init(&varmap, options.seed)?;
        let adam = Adam::new(
            trainable(&varmap),
            AdamConfig {
                lr: options.lr,
                ..Default::default()
            },
        )
        .map_err(Error::from)?;
        Ok(PerceptionRun {
            out: out.into(),
            options,
            varmap,
            model,
            adam,
            record: Default::default(),
            train_secs: 0.0,
        })
    }

    /// Continues the run saved in `out`; `steps` (when given) replaces the planned total.
    pub fn resume(out: &Path, device: &Device) -> Result<Self> {
        let cfg = CheckpointConfig::read(out)?;
        let section = cfg.perception.ok_or_else(|| {
            Error::format(out.join("config.json"), "no perception section to resume")
        })?;
        let options: PerceptionTrainOptions =
            serde_json::from_value(section.record.get("training").cloned().ok_or_else(|| {
                Error::format(out.join("config.json"), "no training options to resume")
            })?)
            .map_err(|e| {
                Error::format(out.join("config.json"), format!("training options: {e}"))
            })?;
        options.validate().map_err(|e| {
            Error::format(out.join("config.json"), format!("training options: {e}"))
        })?;
        let mut run = Self::new(out, options, device)?;
        super::resume::restore(
            &run.varmap,
            &mut run.adam,
            &out.join(PERCEPTION_FILE),
            &out.join(OPTIMIZER_FILE),
        )?;
        run.record = section.record;
        run.train_secs = super::resume::recorded_train_secs(&run.record);
        Ok(run)
    }

    /// Sets the planned total of a resumed run; it must lie beyond the current step.
    pub fn set_steps(&mut self, steps: usize) -> Result<()> {
        super::resume::check_steps_beyond(steps, self.adam.step)?;
        self.options.steps = steps;
        Ok(())
    }

    /// Starts this (fresh) run from the weights of a trained perception in `source` (a
    /// `.safetensors` file in the reference layout), a fine-tune: every tensor is copied by
    /// name and must have this run's shape, except the keypoint head, which may have fewer
    /// keypoints than this run. Its rows are copied and the rows beyond stay zero: a keypoint
    /// whose head row is zero has a flat heatmap, sits still at the centre and is restarted
    /// by `revive_dead` on the object the model reconstructs worst, i.e. one the source's
    /// keypoints do not cover. Returns the source's keypoint count and the fingerprint of the
    /// file as read (for the run's record).
    pub fn init_from(&mut self, source: &Path) -> Result<StartedFrom> {
        let bytes = std::fs::read(source).map_err(|e| Error::io(source, e))?;
        let (tensors, _) = parse_safetensors(&bytes, source)?;
        let head = |n: &str| n == HEAD_WEIGHT || n == HEAD_BIAS;
        let mut source_keypoints = self.options.architecture.num_keypoints;
        let data = self.varmap.data().lock().expect("var map lock");
        for (name, var) in data.iter() {
            let t = tensors
                .get(name)
                .ok_or_else(|| Error::format(source, format!("no tensor {name} to start from")))?;
            let (have, want) = (t.dims(), var.dims());
            let t = if have == want {
                t.clone()
            } else if head(name)
                && have.len() == want.len()
                && have[1..] == want[1..]
                && have[0] < want[0]
            {
                source_keypoints = have[0];
                let extra = var
                    .zeros_like()
                    .map_err(Error::from)?
                    .narrow(0, 0, want[0] - have[0]);
                Tensor::cat(&[t, &extra.map_err(Error::from)?], 0).map_err(Error::from)?
            } else {
                return Err(Error::format(
                    source,
                    format!(
                        "tensor {name} has shape {have:?}, this run needs {want:?} (only the keypoint head may be smaller)"
                    ),
                ));
            };
            var.set(&t.to_device(var.device()).map_err(Error::from)?)
                .map_err(|e| Error::format(source, crate::error::candle_message(&e)))?;
        }
        Ok(StartedFrom {
            keypoints: source_keypoints,
            fingerprint: crate::model::checkpoint::fnv1a(
                &bytes,
                crate::model::checkpoint::FNV_OFFSET,
            ),
        })
    }

    /// Sets the learning rate from the next step on.
    pub fn set_lr(&mut self, lr: f64) {
        self.options.lr = lr;
        self.adam.config.lr = lr;
    }

    /// Writes weights, optimizer state and `config.json` (the options and `summary` merged
    /// into the record, metrics recorded by `vcdn eval --record-as` kept).
    pub fn save(&mut self, summary: &RunSummary) -> Result<()> {
        // A config.json that cannot be read is an error, not a blank to overwrite (its other
        // sections would be lost); read before any weights are written.
        let mut cfg = CheckpointConfig::read(&self.out)?;
        std::fs::create_dir_all(&self.out).map_err(|e| Error::io(&self.out, e))?;
        let step = self.adam.step;
        let meta = metadata(&self.options.architecture, step);
        let opt_bytes = safetensors_bytes(
            &self.adam.state(),
            HashMap::from([("step".to_string(), step.to_string())]),
        )?;
        let weights = perception_tensors(&self.varmap, &self.model, step)?;
        super::resume::save_pair(
            &self.out.join(PERCEPTION_FILE),
            &safetensors_bytes(&weights, meta)?,
            &self.out.join(OPTIMIZER_FILE),
            &opt_bytes,
        )?;
        // Metrics recorded by `vcdn eval --record-as` stay.
        if let Some(metrics) = cfg
            .perception
            .as_ref()
            .and_then(|p| p.record.get("metrics"))
        {
            self.record.insert("metrics".into(), metrics.clone());
        }
        self.record.insert(
            "training".into(),
            serde_json::to_value(&self.options).expect("options serialise"),
        );
        self.record.insert(
            "summary".into(),
            serde_json::to_value(summary).expect("summary serialises"),
        );
        cfg.perception = Some(PerceptionSection {
            architecture: self.options.architecture,
            // New weights place their keypoints in a frame of their own: a sub-pixel map
            // fitted to earlier ones no longer holds (`vcdn calibrate --subpixel fit` again).
            subpixel: None,
            record: self.record.clone(),
        });
        cfg.write(&self.out)
    }

    /// Validation loss over fixed pairs `(source, target)` of `bank` (evaluation mode).
    pub fn validation_loss(
        &self,
        bank: &FrameBank,
        pairs: &[(usize, usize)],
        device: &Device,
    ) -> Result<f64> {
        let e = |e: candle_core::Error| Error::invalid(format!("validation: {e}"));
        let mut total = 0.0;
        for chunk in pairs.chunks(self.options.batch.max(1)) {
            let src: Vec<usize> = chunk.iter().map(|p| p.0).collect();
            let tgt: Vec<usize> = chunk.iter().map(|p| p.1).collect();
            let (s, t) = (
                bank.batch(&src, device).map_err(e)?,
                bank.batch(&tgt, device).map_err(e)?,
            );
            let rec = self.model.reconstruct(&s, &t, false).map_err(e)?;
            let loss = Transporter::loss(&rec.output, &t)
                .map_err(e)?
                .to_scalar::<f32>()
                .map_err(e)?;
            total += loss as f64 * chunk.len() as f64;
        }
        Ok(total / pairs.len().max(1) as f64)
    }

    /// Restarts every dead keypoint (spread under [`DEAD_SPREAD`] over 64 probe pairs of the
    /// validation frames) and every duplicate (a keypoint within [`DUPLICATE_DISTANCE`] of a
    /// lower-numbered one in [`DUPLICATE_FRACTION`] of the probes) on the object the model
    /// reconstructs worst: its row of the 1x1 heatmap head becomes a detector of the features
    /// found at the worst-reconstructed cell of the probe targets that miss an object most
    /// clearly, told apart from what the live keypoints sit on ([`separating_head_row`]). One
    /// keypoint per call. Returns a line per restart and keeps them in the run's record.
    ///
    /// Why: a dead keypoint's Gaussian covers no object, so the reconstruction gives it no
    /// gradient and it stays dead for good (a dead cluster in k-means); two keypoints on one
    /// object get the same gradient and stay together. Meanwhile some object is covered by no
    /// keypoint, and it is where the reconstruction fails (measured on Ball: the pale violet
    /// ball, uncovered for 1,000 steps while two keypoints shared the blue one). Seeding at the
    /// worst-fitted point is k-means++'s cure.
    pub fn revive_dead_keypoints(
        &mut self,
        bank: &FrameBank,
        device: &Device,
    ) -> Result<Vec<String>> {
        let e = |e: candle_core::Error| Error::invalid(format!("keypoint restart: {e}"));
        let mut rng = ChaCha8Rng::seed_from_u64(self.options.seed ^ 0xDEAD ^ self.adam.step as u64);
        let mut ids = Vec::with_capacity(128);
        for _ in 0..64 {
            let (start, len) = bank.episodes[rng.random_range(0..bank.episodes.len())];
            if len < 2 {
                continue;
            }
            let f = start + rng.random_range(0..len - 1);
            ids.extend([f, f + 1]);
        }
        if ids.is_empty() {
            return Ok(Vec::new());
        }
        let detector = &self.model.keypoint_predictor;
        let mut keypoints = Vec::new();
        let mut seeds: Vec<Vec<f32>> = Vec::new();
        let mut seed_errors: Vec<f32> = Vec::new();
        let mut means: Vec<Vec<f32>> = Vec::new();
        // `at_keypoints[probe][k]`: the features under keypoint `k` in that probe.
        let mut at_keypoints: Vec<Vec<Vec<f32>>> = Vec::new();
        // Chunks hold whole (frame, next frame) pairs: `ids` comes in pairs, 32 is even.
        for chunk in ids.chunks(32) {
            // Each frame is reconstructed from a frame of another probe pair (mostly another
            // episode, as in training), so an object no keypoint covers is missing at its own
            // place in full: there the error is largest. (Between neighbouring frames it would
            // move by a pixel or two and its error could hide behind small offsets elsewhere.)
            let n = chunk.len();
            if n < 4 {
                continue;
            }
            let src = bank.batch(chunk, device).map_err(e)?;
            let order: Vec<u32> = (0..n as u32).map(|i| (i + 2) % n as u32).collect();
            let other = src
                .index_select(&Tensor::new(order.as_slice(), device).map_err(e)?, 0)
                .map_err(e)?;
            let rec = self.model.reconstruct(&other, &src, false).map_err(e)?;
            // The target keypoints are the probe frames' own keypoints.
            keypoints.push(rec.target_keypoints.clone());
            let features = detector.encoder.forward_t(&src, false).map_err(e)?; // [n, F, h, w]
            let (_, f, h, w) = features.dims4().map_err(e)?;
            let cell = self.options.architecture.image_size / h;
            // Weighted by how far the frame is from a white background (`1 - v` per channel,
            // 0 on white), so the worst cell is an object missing from the reconstruction,
            // not the ghost of the other frame's uncovered object on empty background.
            let error = ((rec.output - &src).map_err(e)?.sqr().map_err(e)?
                * src.affine(-1.0, 1.0).map_err(e)?)
            .map_err(e)?
            .sum_keepdim(1)
            .map_err(e)?
            .avg_pool2d(cell)
            .map_err(e)?
            .reshape((n, h * w))
            .map_err(e)?;
            let worst: Vec<u32> = error.argmax(1).map_err(e)?.to_vec1().map_err(e)?;
            seed_errors.extend(error.max(1).map_err(e)?.to_vec1::<f32>().map_err(e)?);
            let features: Vec<Vec<Vec<f32>>> = features
                .reshape((n, f, h * w))
                .map_err(e)?
                .to_vec3()
                .map_err(e)?;
            let kp: Vec<Vec<Vec<f32>>> = rec.target_keypoints.to_vec3().map_err(e)?;
            let cell_of = |p: &[f32]| {
                let at = |v: f32, n: usize| {
                    (((v + 1.0) / 2.0 * (n - 1) as f32).round().max(0.0) as usize).min(n - 1)
                };
                at(p[1], h) * w + at(p[0], w)
            };
            for (img, points) in features.iter().zip(&kp) {
                at_keypoints.push(
                    points
                        .iter()
                        .map(|p| img.iter().map(|ch| ch[cell_of(p)]).collect())
                        .collect(),
                );
            }
            for (img, &at) in features.iter().zip(&worst) {
                seeds.push(img.iter().map(|ch| ch[at as usize]).collect());
                means.push(
                    img.iter()
                        .map(|ch| ch.iter().sum::<f32>() / ch.len() as f32)
                        .collect(),
                );
            }
        }
        if keypoints.is_empty() {
            return Ok(Vec::new());
        }
        let keypoints = Tensor::cat(&keypoints, 0).map_err(e)?;
        let usage = KeypointUsage::measure(&keypoints).map_err(e)?;
        // One at a time: the worst-reconstructed object is one object, and two keypoints
        // seeded on it would be duplicates again. The next validation takes the next one.
        let restarts: Vec<(usize, Restart)> = usage.restarts().into_iter().take(1).collect();
        if restarts.is_empty() {
            return Ok(Vec::new());
        }
        let average = |rows: &[Vec<f32>]| -> Vec<f32> {
            (0..rows[0].len())
                .map(|j| rows.iter().map(|r| r[j]).sum::<f32>() / rows.len() as f32)
                .collect()
        };
        // The seed is the features at the worst cell of all probes, averaged over those that
        // miss the same object as the worst probe does: the ones whose worst cell is at least
        // half as bad and whose features point the same way (cosine at least 0.9). Frames
        // where every object is covered have their worst cell on some object's fringe, and
        // frames that miss objects of different colours (a world with more balls than the
        // keypoints cover) would blend them into a detector of none of them.
        let worst_probe = (0..seeds.len())
            .max_by(|&a, &b| seed_errors[a].total_cmp(&seed_errors[b]))
            .unwrap_or(0);
        // Each probe's worst features against its own frame's mean: what sets the missed object
        // apart (the raw features of any two cells point much the same way).
        let apart: Vec<Vec<f32>> = seeds
            .iter()
            .zip(&means)
            .map(|(s, m)| s.iter().zip(m).map(|(a, b)| a - b).collect())
            .collect();
        let top = &apart[worst_probe];
        let cosine = |a: &[f32], b: &[f32]| {
            let dot = a.iter().zip(b).map(|(x, y)| x * y).sum::<f32>();
            let norm = |v: &[f32]| v.iter().map(|x| x * x).sum::<f32>().sqrt().max(1e-12);
            dot / (norm(a) * norm(b))
        };
        let missing: Vec<Vec<f32>> = seeds
            .iter()
            .zip(&apart)
            .zip(&seed_errors)
            .filter(|((_, a), &err)| err >= 0.5 * seed_errors[worst_probe] && cosine(a, top) >= 0.9)
            .map(|((s, _), _)| s.clone())
            .collect();
        let (seed, mean) = (average(&missing), average(&means));
        let data = self.varmap.data().lock().expect("var map lock");
        let head = |what: &str| {
            data.get(what)
                .cloned()
                .ok_or_else(|| Error::invalid(format!("keypoint restart: no head {what}")))
        };
        let (weight, bias) = (head(HEAD_WEIGHT)?, head(HEAD_BIAS)?);
        let mut wv: Vec<Vec<f32>> = weight
            .as_tensor()
            .flatten_from(1)
            .map_err(e)?
            .to_vec2()
            .map_err(e)?;
        let mut bv: Vec<f32> = bias.as_tensor().to_vec1().map_err(e)?;
        let mut lines = Vec::new();
        for (i, &(k, why)) in restarts.iter().enumerate() {
            // What the live keypoints sit on, so that the new one is told apart from them: a
            // detector of the seed against the average alone also fires on a covered object
            // that resembles the missed one more strongly than the missed one itself (on Ball,
            // the chocolate ball outscored the tomato one it was seeded on, every restart).
            let taken: Vec<Vec<f32>> = (0..usage.spread.len())
                .filter(|&j| j != k && usage.spread[j] >= DEAD_SPREAD)
                .map(|j| {
                    let rows: Vec<Vec<f32>> = at_keypoints.iter().map(|p| p[j].clone()).collect();
                    average(&rows)
                })
                .collect();
            let (row, b) = separating_head_row(&seed, &mean, &taken, &mut rng, i);
            wv[k] = row;
            bv[k] = b;
            let why = match why {
                Restart::Dead => format!("dead (spread {:.3})", usage.spread[k]),
                Restart::Duplicate(of) => format!(
                    "a duplicate of keypoint {of} (within {DUPLICATE_DISTANCE} of it in {:.0}% of the probes)",
                    100.0 * usage.together(k, of)
                ),
            };
            lines.push(format!(
                "step {}: keypoint {k} was {why}; restarted on the worst-reconstructed object",
                self.adam.step
            ));
        }
        let flat: Vec<f32> = wv.into_iter().flatten().collect();
        weight
            .set(&Tensor::from_vec(flat, weight.shape(), device).map_err(e)?)
            .map_err(e)?;
        bias.set(&Tensor::from_vec(bv, bias.shape(), device).map_err(e)?)
            .map_err(e)?;
        drop(data);
        let list = self
            .record
            .entry("keypoint_restarts")
            .or_insert_with(|| serde_json::json!([]));
        if let Some(list) = list.as_array_mut() {
            list.extend(lines.iter().map(|l| serde_json::Value::from(l.as_str())));
        }
        Ok(lines)
    }

    /// Re-estimates every BatchNorm's running statistics at the current weights as the exact
    /// average over [`RECALIBRATION_BATCHES`] training batches (drawn from the run seed and the
    /// step, so a resumed run gets the same statistics as an uninterrupted one).
    ///
    /// Why: training normalises with batch statistics, so the running statistics matter only
    /// in evaluation mode, and with momentum 0.1 they average the last few dozen steps'
    /// weights. While the weights still move fast they lag: measured on a fresh Ball run at
    /// step 1,572, keypoints in evaluation mode scored MSE 0.22 against 0.12 with batch
    /// statistics, and 0.12 again after this re-estimate; its validation loss jumped between
    /// 0.02 and 0.07 from one validation to the next. The weights are untouched, so training
    /// itself is unchanged.
    pub fn recalibrate_batch_norm(&self, bank: &FrameBank, device: &Device) -> Result<()> {
        let e = |e: candle_core::Error| Error::invalid(format!("BatchNorm re-estimate: {e}"));
        if bank.is_empty() {
            return Ok(());
        }
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.options.seed ^ 0xB47C_4A0B ^ (self.adam.step as u64).wrapping_mul(0x9E37_79B9),
        );
        for i in 0..RECALIBRATION_BATCHES {
            let (src, tgt): (Vec<usize>, Vec<usize>) = (0..self.options.batch.max(2))
                .map(|_| self.options.pairs.draw(bank, &mut rng))
                .unzip();
            let (s, t) = (
                bank.batch(&src, device).map_err(e)?,
                bank.batch(&tgt, device).map_err(e)?,
            );
            with_batch_norm_momentum(1.0 / (i + 1) as f64, || {
                self.model.reconstruct(&s.detach(), &t.detach(), true)
            })
            .map_err(e)?;
        }
        Ok(())
    }

    /// Trains until `options.steps`, `Ctrl-C`, or an error; checkpoints as configured.
    pub fn train(
        &mut self,
        train: &FrameBank,
        valid: &FrameBank,
        observer: &mut dyn TrainObserver,
        device: &Device,
    ) -> Result<RunSummary> {
        if train.is_empty() {
            return Err(Error::invalid("no training frames"));
        }
        self.options.validate()?;
        let e = |e: candle_core::Error| Error::invalid(format!("training step: {e}"));
        let valid_pairs = fixed_pairs(
            valid,
            self.options.valid_pairs,
            self.options.seed ^ 0xA11D,
            self.options.pairs,
        );
        let mut summary = RunSummary {
            steps_done: self.adam.step,
            last_train_loss: f64::NAN,
            last_valid_loss: None,
            train_secs: self.train_secs,
            interrupted: false,
        };
        let mut since_save = Instant::now();
        let mut clock = super::clock::StepClock::default();
        let mut recalibrated_at = None;
        while self.adam.step < self.options.steps {
            if crate::interrupt::interrupted() {
                summary.interrupted = true;
                break;
            }
            let step = self.adam.step;
            let target_inv_std = self.options.architecture.inv_std;
            self.model.config.inv_std = self
                .options
                .inv_std_warmup
                .map_or(target_inv_std, |w| w.at(step, target_inv_std));
            let mut rng = ChaCha8Rng::seed_from_u64(
                self.options
                    .seed
                    .wrapping_mul(0x9E37_79B9)
                    .wrapping_add(step as u64),
            );
            let (mut src, mut tgt): (Vec<usize>, Vec<usize>) = (0..self.options.batch)
                .map(|_| self.options.pairs.draw(train, &mut rng))
                .unzip();
            let consistency = self.options.consistency;
            if consistency > 0.0 {
                pair_neighbouring_targets(train, &mut src, &mut tgt, self.options.pairs, &mut rng);
            }
            let (s, t) = (
                train.batch(&src, device).map_err(e)?,
                train.batch(&tgt, device).map_err(e)?,
            );
            let rec = self.model.reconstruct(&s, &t, true).map_err(e)?;
            let reconstruction = Transporter::loss(&rec.output, &t).map_err(e)?;
            let mut total = reconstruction.clone();
            if consistency > 0.0 {
                let c = consistency_loss(&rec.target_keypoints).map_err(e)?;
                total = (total + (c * consistency).map_err(e)?).map_err(e)?;
            }
            if self.options.appearance > 0.0 {
                let keypoints =
                    Tensor::cat(&[&rec.source_keypoints, &rec.target_keypoints], 0).map_err(e)?;
                let images = Tensor::cat(&[&s, &t], 0).map_err(e)?;
                // At the final width even while the reconstruction's Gaussians are broadened:
                // broad paint blurs neighbouring balls' colours together and barely tells one
                // identity from another (measured on true positions: a swap of identities
                // costs 4% more at inv_std 2.5, 69% more at 10).
                let a = appearance_loss(&keypoints, &images, self.options.architecture.inv_std)?;
                total = (total + (a * self.options.appearance).map_err(e)?).map_err(e)?;
            }
            let grads = total.backward().map_err(e)?;
            self.adam.step(&grads).map_err(e)?;
            // The reported loss is the reference's, comparable with the validation loss.
            let loss = reconstruction.to_scalar::<f32>().map_err(e)? as f64;
            if !loss.is_finite() {
                return Err(Error::invalid(format!(
                    "training diverged at step {step}: loss {loss}"
                )));
            }
            summary.last_train_loss = loss;
            summary.steps_done = self.adam.step;
            summary.train_secs += clock.tick();
            observer.on_step(self.adam.step, self.options.steps, loss);
            let done = self.adam.step == self.options.steps;
            let at = self.adam.step;
            let every = |n: usize| n > 0 && at.is_multiple_of(n);
            let validate = (every(self.options.valid_every) || done) && !valid_pairs.is_empty();
            let checkpoint =
                every(self.options.checkpoint_every) || since_save.elapsed().as_secs() > 600;
            if validate || checkpoint {
                self.recalibrate_batch_norm(train, device)?;
                recalibrated_at = Some(self.adam.step);
            }
            if validate {
                let v = self.validation_loss(valid, &valid_pairs, device)?;
                summary.last_valid_loss = Some(v);
                observer.on_validation(self.adam.step, v, &self.model);
                if self.options.revive_dead && !done {
                    for line in self.revive_dead_keypoints(valid, device)? {
                        observer.on_note(&line);
                    }
                }
                clock.restart();
            }
            if checkpoint {
                self.save(&summary)?;
                since_save = Instant::now();
                clock.restart();
            }
        }
        self.model.config.inv_std = self.options.architecture.inv_std;
        if recalibrated_at != Some(self.adam.step) {
            self.recalibrate_batch_norm(train, device)?;
        }
        self.save(&summary)?;
        Ok(summary)
    }
}

/// Re-draws every convolution's parameters from a generator seeded by the run seed and the
/// parameter's name (candle's own initialisers draw from an unseeded generator), with
/// PyTorch's default bound `1 / sqrt(fan_in)`, `fan_in = dims[1] * kh * kw` (for this
/// network's transposed convolutions, whose input and output widths are equal, the same).
/// BatchNorm parameters keep their constant initialisation.
fn seeded_init(varmap: &VarMap, seed: u64) -> Result<()> {
    let data = varmap.data().lock().expect("var map lock");
    let fan_in = |prefix: &str| -> Option<usize> {
        let w = data.get(&format!("{prefix}.weight"))?;
        let d = w.dims();
        (d.len() == 4).then(|| d[1] * d[2] * d[3])
    };
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let Some((prefix, _)) = name.rsplit_once('.') else {
            continue;
        };
        let Some(fan) = fan_in(prefix) else { continue };
        let var = &data[name];
        let bound = 1.0 / (fan as f64).sqrt();
        let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        });
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ hash);
        let values: Vec<f32> = (0..var.elem_count())
            .map(|_| rng.random_range(-bound..bound) as f32)
            .collect();
        let t = Tensor::from_vec(values, var.shape(), var.device()).map_err(Error::from)?;
        var.set(&t).map_err(Error::from)?;
    }
    Ok(())
}

/// `10 * MSE` of the images `[B, 3, S, S]` painted from their keypoints `[B, K, 2]` alone: a
/// background colour and one colour per keypoint, shared by the whole batch, blended by each
/// keypoint's Gaussian (`inv_std`, at image resolution): `bg * (1 - sum_k G_k) + sum_k c_k G_k`.
/// The colours are the least-squares fit to the batch (closed form, held constant), so the
/// gradient only moves keypoints.
///
/// Why: the Transporter's own loss sums the keypoints' heatmaps and carries features along,
/// so it cannot tell which keypoint covers which object; a keypoint may follow one ball in one
/// frame and another in the next. Here keypoint `k` paints one colour in every frame of the
/// batch (frames of different episodes): it pays for every frame in which it sits on an
/// object of another colour, so each keypoint settles on one object, as a tracker must. The
/// objects of the Ball world are uniformly coloured disks; for textured scenes the term is a
/// weaker hint and is left off.
pub fn appearance_loss(keypoints: &Tensor, images: &Tensor, inv_std: f64) -> Result<Tensor> {
    let e = |e: candle_core::Error| Error::invalid(format!("appearance term: {e}"));
    let (b, k, _) = keypoints.dims3().map_err(e)?;
    let (_, c, h, w) = images.dims4().map_err(e)?;
    let device = images.device();
    let (xs, ys) = crate::model::perception::position_grid(h, device).map_err(e)?;
    let mu_x = keypoints.narrow(2, 0, 1).map_err(e)?; // [B, K, 1]
    let mu_y = keypoints.narrow(2, 1, 1).map_err(e)?;
    let dx = xs
        .reshape((1, 1, h * w))
        .map_err(e)?
        .broadcast_sub(&mu_x)
        .map_err(e)?;
    let dy = ys
        .reshape((1, 1, h * w))
        .map_err(e)?
        .broadcast_sub(&mu_y)
        .map_err(e)?;
    let g = ((dx.sqr().map_err(e)? + dy.sqr().map_err(e)?).map_err(e)? * -(inv_std * inv_std))
        .map_err(e)?
        .exp()
        .map_err(e)?; // [B, K, HW]
    let background = g.sum_keepdim(1).map_err(e)?.affine(-1.0, 1.0).map_err(e)?;
    let basis = Tensor::cat(&[&background, &g], 1).map_err(e)?; // [B, K+1, HW]
    let target = images.reshape((b, c, h * w)).map_err(e)?;
    // Normal equations of the shared colours, summed over the batch (constants).
    let detached = basis.detach();
    let gram: Vec<Vec<f32>> = detached
        .matmul(&detached.transpose(1, 2).map_err(e)?)
        .map_err(e)?
        .sum(0)
        .map_err(e)?
        .to_vec2()
        .map_err(e)?;
    let rhs: Vec<Vec<f32>> = detached
        .matmul(&target.transpose(1, 2).map_err(e)?.contiguous().map_err(e)?)
        .map_err(e)?
        .sum(0)
        .map_err(e)?
        .to_vec2()
        .map_err(e)?;
    let colours = solve_ridge(&gram, &rhs); // [K+1][C]
    let flat: Vec<f32> = (0..c)
        .flat_map(|ch| colours.iter().map(move |row| row[ch] as f32))
        .collect();
    let colours = Tensor::from_vec(flat, (1, c, k + 1), device)
        .map_err(e)?
        .broadcast_as((b, c, k + 1))
        .map_err(e)?
        .contiguous()
        .map_err(e)?;
    let painted = colours.matmul(&basis).map_err(e)?; // [B, C, HW]
    ((painted - target)
        .map_err(e)?
        .sqr()
        .map_err(e)?
        .mean_all()
        .map_err(e)?
        * 10.0)
        .map_err(e)
}

/// Solves `(A + r I) X = B` for symmetric positive semi-definite `A` (`n x n`) and `B`
/// (`n x m`) by Gaussian elimination with partial pivoting, `r = 1e-6 * trace(A) / n + 1e-9`
/// keeping it regular when a keypoint's Gaussian is empty.
fn solve_ridge(a: &[Vec<f32>], b: &[Vec<f32>]) -> Vec<Vec<f64>> {
    let n = a.len();
    let m = b.first().map_or(0, Vec::len);
    let trace: f64 = (0..n).map(|i| a[i][i] as f64).sum();
    let ridge = 1e-6 * trace / n.max(1) as f64 + 1e-9;
    let mut aug: Vec<Vec<f64>> = (0..n)
        .map(|i| {
            let mut row: Vec<f64> = a[i].iter().map(|&v| v as f64).collect();
            row[i] += ridge;
            row.extend(b[i].iter().map(|&v| v as f64));
            row
        })
        .collect();
    for col in 0..n {
        let pivot = (col..n)
            .max_by(|&i, &j| aug[i][col].abs().total_cmp(&aug[j][col].abs()))
            .unwrap_or(col);
        aug.swap(col, pivot);
        let p = aug[col][col];
        if p.abs() < 1e-300 {
            continue;
        }
        let pivot_row = aug[col].clone();
        for (r, row) in aug.iter_mut().enumerate() {
            if r != col {
                let f = row[col] / p;
                if f != 0.0 {
                    for (v, pv) in row.iter_mut().zip(&pivot_row).skip(col) {
                        *v -= f * pv;
                    }
                }
            }
        }
    }
    (0..n)
        .map(|i| {
            let p = aug[i][i];
            (0..m)
                .map(|j| {
                    if p.abs() < 1e-300 {
                        0.0
                    } else {
                        aug[i][n + j] / p
                    }
                })
                .collect()
        })
        .collect()
}

/// Mean squared distance between the keypoints of consecutive batch items `2i` and `2i + 1`
/// (`[B, K, 2]`, B even), whose targets are neighbouring frames of one episode.
///
/// Why: the reconstruction loss only asks that every moving object be covered by *some*
/// keypoint in each frame, so a keypoint may hop between similar-looking balls from frame to
/// frame at no cost, and keypoint-to-ball tracking fails. Between neighbouring frames a ball
/// moves a few hundredths of the image, while a hop to another ball moves a keypoint by tenths:
/// this term makes hops expensive and leaves true motion almost free.
pub fn consistency_loss(keypoints: &Tensor) -> candle_core::Result<Tensor> {
    let (b, k, c) = keypoints.dims3()?;
    let paired = keypoints.reshape((b / 2, 2, k, c))?;
    let diff = (paired.narrow(1, 0, 1)? - paired.narrow(1, 1, 1)?)?;
    diff.sqr()?.mean_all()
}

/// Makes the target of every odd batch item the frame after (or, at an episode's end, before)
/// the target of the item before it, for [`consistency_loss`]. With same-episode pairing the
/// odd item's source is redrawn from that episode.
pub fn pair_neighbouring_targets(
    bank: &FrameBank,
    src: &mut [usize],
    tgt: &mut [usize],
    pairing: Pairing,
    rng: &mut impl Rng,
) {
    for i in (1..tgt.len()).step_by(2) {
        let frame = tgt[i - 1];
        let e = bank.episodes.partition_point(|&(start, _)| start <= frame) - 1;
        let (start, len) = bank.episodes[e];
        tgt[i] = if frame + 1 < start + len {
            frame + 1
        } else {
            frame.saturating_sub(1).max(start)
        };
        if pairing == Pairing::SameEpisode {
            src[i] = start + rng.random_range(0..len);
        }
    }
}

fn random_frame(bank: &FrameBank, rng: &mut impl Rng) -> usize {
    let (start, len) = bank.episodes[rng.random_range(0..bank.episodes.len())];
    start + rng.random_range(0..len)
}

/// `n` reproducible (source, target) pairs of `bank`.
pub fn fixed_pairs(bank: &FrameBank, n: usize, seed: u64, pairing: Pairing) -> Vec<(usize, usize)> {
    if bank.is_empty() {
        return Vec::new();
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    (0..n).map(|_| pairing.draw(bank, &mut rng)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Options for a 3-keypoint, nf-4, 32-px Transporter with every extra term off.
    fn tiny_options(batch: usize, seed: u64) -> PerceptionTrainOptions {
        PerceptionTrainOptions {
            architecture: PerceptionConfig {
                num_keypoints: 3,
                nf: 4,
                inv_std: 10.0,
                image_size: 32,
            },
            steps: 1,
            batch,
            lr: 1e-3,
            seed,
            valid_every: 0,
            checkpoint_every: 0,
            valid_pairs: 0,
            pairs: Pairing::Any,
            inv_std_warmup: None,
            consistency: 0.0,
            revive_dead: false,
            appearance: 0.0,
            augment_codec: false,
        }
    }

    #[test]
    fn inv_std_warmup_grows_geometrically_to_the_target() {
        let w = InvStdWarmup {
            start: 2.5,
            from_step: 100,
            steps: 200,
        };
        assert_eq!(w.at(0, 10.0), 2.5);
        assert_eq!(w.at(100, 10.0), 2.5);
        assert!((w.at(200, 10.0) - 5.0).abs() < 1e-12);
        assert_eq!(w.at(300, 10.0), 10.0);
        assert_eq!(w.at(10_000, 10.0), 10.0);
        let none = InvStdWarmup { steps: 0, ..w };
        assert_eq!(none.at(150, 10.0), 10.0);
    }

    #[test]
    fn neighbouring_targets_stay_in_their_episode_and_differ_by_one_frame() {
        let bank = FrameBank {
            size: 1,
            frames: vec![vec![0; 3]; 10],
            episodes: vec![(0, 3), (3, 7)],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let episode = |i: usize| usize::from(i >= 3);
        for pairing in [Pairing::Any, Pairing::SameEpisode] {
            for _ in 0..100 {
                let (mut src, mut tgt): (Vec<usize>, Vec<usize>) =
                    (0..6).map(|_| pairing.draw(&bank, &mut rng)).unzip();
                pair_neighbouring_targets(&bank, &mut src, &mut tgt, pairing, &mut rng);
                for i in (1..6).step_by(2) {
                    assert_eq!(tgt[i].abs_diff(tgt[i - 1]), 1, "{tgt:?}");
                    assert_eq!(episode(tgt[i]), episode(tgt[i - 1]));
                    if pairing == Pairing::SameEpisode {
                        assert_eq!(episode(src[i]), episode(tgt[i]));
                    }
                }
            }
        }
    }

    #[test]
    fn dead_and_duplicate_keypoints_are_restarted() {
        let dev = Device::Cpu;
        // Four keypoints over 3 pairs: 0 tracks smoothly, 1 hops, 2 sits at the centre, 3
        // follows keypoint 0 within 0.01.
        let frames: [[[f32; 2]; 4]; 6] = [
            [[-0.5, -0.5], [0.6, 0.6], [0.0, 0.01], [-0.49, -0.5]],
            [[-0.48, -0.5], [-0.6, 0.2], [0.0, 0.0], [-0.47, -0.5]],
            [[0.1, 0.3], [0.5, -0.5], [0.01, 0.0], [0.1, 0.31]],
            [[0.12, 0.3], [0.0, 0.7], [0.0, 0.0], [0.12, 0.29]],
            [[0.5, 0.6], [-0.4, -0.4], [0.0, 0.0], [0.51, 0.6]],
            [[0.5, 0.62], [0.4, 0.5], [0.0, 0.01], [0.5, 0.61]],
        ];
        let kp = Tensor::new(&frames, &dev).unwrap();
        let usage = KeypointUsage::measure(&kp).unwrap();
        assert!(usage.spread[2] < DEAD_SPREAD && usage.spread[0] > DEAD_SPREAD);
        assert!(usage.hops[1] > 10.0 * usage.hops[0], "{usage:?}");
        assert!(usage.distance(0, 3) < 0.02 && usage.distance(0, 1) > 0.5);
        assert_eq!((usage.together(0, 3), usage.together(0, 1)), (1.0, 0.0));
        assert_eq!(
            usage.restarts(),
            vec![(2, Restart::Dead), (3, Restart::Duplicate(0))]
        );
        let all_apart = KeypointUsage::measure(&kp.narrow(1, 0, 2).unwrap()).unwrap();
        assert!(all_apart.restarts().is_empty());
    }

    #[test]
    fn a_seeded_head_row_prefers_the_seed_features_by_a_logit_gap_of_ten() {
        let seed = [1.0f32, 0.0, 2.0, -1.0];
        let mean = [0.5f32, 0.5, 0.5, 0.5];
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let (row, bias) = separating_head_row(&seed, &mean, &[], &mut rng, 0);
        let logit = |f: &[f32]| row.iter().zip(f).map(|(w, v)| w * v).sum::<f32>() + bias;
        assert!(logit(&mean).abs() < 0.3, "{}", logit(&mean));
        let gap = logit(&seed) - logit(&mean);
        assert!((gap - 10.0).abs() < 0.3, "gap {gap}");
    }

    #[test]
    fn a_seeded_head_row_is_told_apart_from_what_live_keypoints_sit_on() {
        // A covered object `look_alike` lies along the seed's direction from the mean, further
        // out: a detector of the seed against the mean alone scores it higher than the seed.
        let mean = [0.0f32, 0.0, 0.0];
        let seed = [1.0f32, 1.0, 0.0];
        let look_alike = vec![2.0f32, 1.6, 0.2];
        let other = vec![0.0f32, -1.0, 1.0];
        let logit = |(row, bias): &(Vec<f32>, f32), f: &[f32]| {
            row.iter().zip(f).map(|(w, v)| w * v).sum::<f32>() + bias
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let plain = separating_head_row(&seed, &mean, &[], &mut rng, 0);
        assert!(logit(&plain, &look_alike) > logit(&plain, &seed));
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let apart = separating_head_row(
            &seed,
            &mean,
            &[look_alike.clone(), other.clone()],
            &mut rng,
            0,
        );
        let s = logit(&apart, &seed);
        for f in [&mean[..], &look_alike, &other] {
            assert!(s - logit(&apart, f) > 9.5, "{} vs {}", s, logit(&apart, f));
        }
    }

    #[test]
    fn a_run_starts_from_a_trained_model_with_more_keypoints() {
        let dev = Device::Cpu;
        let dir = tempfile::tempdir().unwrap();
        let (a, b) = (dir.path().join("a"), dir.path().join("b"));
        let mut source = PerceptionRun::new(&a, tiny_options(2, 1), &dev).unwrap();
        source
            .save(&RunSummary {
                steps_done: 0,
                last_train_loss: f64::NAN,
                last_valid_loss: None,
                train_secs: 0.0,
                interrupted: false,
            })
            .unwrap();
        let file = a.join(PERCEPTION_FILE);
        let tensor = |run: &PerceptionRun, name: &str| -> Vec<f32> {
            run.varmap.data().lock().unwrap()[name]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        // Five keypoints from three: the source's rows, then zero rows; the rest copied.
        let mut wider = tiny_options(2, 7);
        wider.architecture.num_keypoints = 5;
        let mut run = PerceptionRun::new(&b, wider, &dev).unwrap();
        assert_eq!(run.init_from(&file).unwrap().keypoints, 3);
        let (w, w0) = (tensor(&run, HEAD_WEIGHT), tensor(&source, HEAD_WEIGHT));
        let row = w0.len() / 3;
        assert_eq!(&w[..3 * row], &w0[..]);
        assert!(w[3 * row..].iter().all(|v| *v == 0.0));
        let bias = tensor(&run, HEAD_BIAS);
        assert_eq!(&bias[..3], &tensor(&source, HEAD_BIAS)[..]);
        assert_eq!(&bias[3..], &[0.0, 0.0]);
        let names: Vec<String> = run.varmap.data().lock().unwrap().keys().cloned().collect();
        for name in names
            .iter()
            .filter(|n| *n != HEAD_WEIGHT && *n != HEAD_BIAS)
        {
            assert_eq!(tensor(&run, name), tensor(&source, name), "{name}");
        }
        // Another width, or fewer keypoints than the source, is refused with the tensor named.
        let mut other = tiny_options(2, 7);
        other.architecture.nf = 8;
        let err = PerceptionRun::new(&dir.path().join("c"), other, &dev)
            .unwrap()
            .init_from(&file)
            .unwrap_err()
            .to_string();
        assert!(err.contains("has shape"), "{err}");
        let mut fewer = tiny_options(2, 7);
        fewer.architecture.num_keypoints = 2;
        let err = PerceptionRun::new(&dir.path().join("d"), fewer, &dev)
            .unwrap()
            .init_from(&file)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains(HEAD_WEIGHT) || err.contains(HEAD_BIAS),
            "{err}"
        );
    }

    #[test]
    fn without_a_live_keypoint_nothing_is_restarted() {
        // A freshly initialised network's keypoints barely move: all count as dead, nothing
        // has been learnt to restart from, so the run's head stays as it is.
        let dev = Device::Cpu;
        let options = PerceptionTrainOptions {
            revive_dead: true,
            ..tiny_options(2, 0)
        };
        let dir = tempfile::tempdir().unwrap();
        let mut run = PerceptionRun::new(dir.path(), options, &dev).unwrap();
        let head = |run: &PerceptionRun| -> Vec<f32> {
            run.varmap.data().lock().unwrap()[HEAD_WEIGHT]
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1()
                .unwrap()
        };
        let before = head(&run);
        let bank = FrameBank {
            size: 32,
            frames: (0..8u8).map(|f| vec![f * 30; 3 * 32 * 32]).collect(),
            episodes: vec![(0, 8)],
        };
        let lines = run.revive_dead_keypoints(&bank, &dev).unwrap();
        assert!(lines.is_empty(), "{lines:?}");
        assert_eq!(head(&run), before);
        assert!(!run.record.contains_key("keypoint_restarts"));
    }

    #[test]
    fn batch_norm_recalibration_forgets_the_old_statistics_and_fits_the_weights() {
        let dev = Device::Cpu;
        let options = tiny_options(4, 2);
        let dir = tempfile::tempdir().unwrap();
        let run = PerceptionRun::new(dir.path(), options, &dev).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(9);
        let bank = FrameBank {
            size: 32,
            frames: (0..12)
                .map(|_| (0..3 * 32 * 32).map(|_| rng.random::<u8>()).collect())
                .collect(),
            episodes: vec![(0, 6), (6, 6)],
        };
        let stats = |run: &PerceptionRun| -> Vec<f32> {
            let data = run.varmap.data().lock().unwrap();
            let mut names: Vec<&String> = data.keys().filter(|k| k.contains("running_")).collect();
            names.sort();
            names
                .iter()
                .flat_map(|k| data[*k].as_tensor().to_vec1::<f32>().unwrap())
                .collect()
        };
        let spoil = |run: &PerceptionRun, mean: f32, var: f32| {
            let data = run.varmap.data().lock().unwrap();
            for (k, v) in data.iter() {
                let value = if k.ends_with("running_mean") {
                    mean
                } else {
                    var
                };
                if k.contains("running_") {
                    v.set(&Tensor::full(value, v.shape(), &dev).unwrap())
                        .unwrap();
                }
            }
        };
        let eval_loss = |run: &PerceptionRun| -> f32 {
            let (s, t) = (
                bank.batch(&[0, 1, 2, 3], &dev).unwrap(),
                bank.batch(&[6, 7, 8, 9], &dev).unwrap(),
            );
            let rec = run.model.reconstruct(&s, &t, false).unwrap();
            Transporter::loss(&rec.output, &t)
                .unwrap()
                .to_scalar()
                .unwrap()
        };
        spoil(&run, 5.0, 0.01);
        let spoiled = eval_loss(&run);
        run.recalibrate_batch_norm(&bank, &dev).unwrap();
        let first = stats(&run);
        let fitted = eval_loss(&run);
        spoil(&run, -3.0, 40.0);
        run.recalibrate_batch_norm(&bank, &dev).unwrap();
        assert_eq!(
            stats(&run),
            first,
            "the re-estimate depends on the old statistics"
        );
        assert!(first.iter().all(|v| v.is_finite()));
        assert!(
            fitted < spoiled,
            "loss {fitted} after, {spoiled} with spoilt statistics"
        );
    }

    #[test]
    fn ridge_solve_recovers_a_known_solution() {
        let a = vec![
            vec![4.0f32, 1.0, 0.0],
            vec![1.0, 3.0, 1.0],
            vec![0.0, 1.0, 2.0],
        ];
        let x = [[1.0f64, -2.0], [0.5, 3.0], [-1.0, 0.25]];
        let b: Vec<Vec<f32>> = (0..3)
            .map(|i| {
                (0..2)
                    .map(|j| (0..3).map(|k| a[i][k] as f64 * x[k][j]).sum::<f64>() as f32)
                    .collect()
            })
            .collect();
        let got = solve_ridge(&a, &b);
        for i in 0..3 {
            for j in 0..2 {
                assert!((got[i][j] - x[i][j]).abs() < 1e-4, "{got:?}");
            }
        }
    }

    #[test]
    fn the_appearance_term_prefers_keypoints_that_keep_their_object() {
        // Two frames of a white image with a red and a blue 3x3 dot that swap places; keypoints
        // that follow the dots score lower than keypoints that stay at the same places (and so
        // swap objects between the frames).
        let dev = Device::Cpu;
        let size = 16;
        let (red, blue) = ([1.0f32, -1.0, -1.0], [-1.0f32, -1.0, 1.0]);
        let at = |p: f32| ((p + 1.0) / 2.0 * (size - 1) as f32).round() as usize;
        let paint = |dots: &[([f32; 2], [f32; 3])]| -> Vec<f32> {
            let mut img = vec![1.0f32; 3 * size * size];
            for (pos, col) in dots {
                let (cx, cy) = (at(pos[0]), at(pos[1]));
                for (ch, v) in col.iter().enumerate() {
                    for y in cy - 1..=cy + 1 {
                        for x in cx - 1..=cx + 1 {
                            img[ch * size * size + y * size + x] = *v;
                        }
                    }
                }
            }
            img
        };
        let (p, q) = ([-0.6f32, 0.0], [0.6f32, 0.0]);
        let frames = [paint(&[(p, red), (q, blue)]), paint(&[(q, red), (p, blue)])];
        let images = Tensor::from_vec(frames.concat(), (2, 3, size, size), &dev).unwrap();
        let kp = |a: [[f32; 2]; 2], b: [[f32; 2]; 2]| Tensor::new(&[a, b], &dev).unwrap();
        let following = kp([p, q], [q, p]);
        let staying = kp([p, q], [p, q]);
        let loss = |k: &Tensor| {
            appearance_loss(k, &images, 5.0)
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let (follow, stay) = (loss(&following), loss(&staying));
        assert!(follow < 0.7 * stay, "following {follow}, staying {stay}");
        // And it has a gradient towards the objects.
        let var = candle_core::Var::from_tensor(&staying).unwrap();
        let grads = appearance_loss(var.as_tensor(), &images, 5.0)
            .unwrap()
            .backward()
            .unwrap();
        let g = grads.get(var.as_tensor()).unwrap();
        assert!(
            g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        );
    }

    #[test]
    fn consistency_loss_is_zero_for_still_keypoints_and_grows_with_hops() {
        let dev = Device::Cpu;
        // Two pairs of two keypoints: the first pair still, the second hops by (0.3, 0.4).
        let kp = Tensor::new(
            &[
                [[0.1f32, 0.2], [0.5, 0.5]],
                [[0.1, 0.2], [0.5, 0.5]],
                [[0.0, 0.0], [0.2, 0.2]],
                [[0.3, 0.4], [0.2, 0.2]],
            ],
            &dev,
        )
        .unwrap();
        let l = consistency_loss(&kp).unwrap().to_scalar::<f32>().unwrap();
        // Squared differences 0.09 and 0.16 over 2 pairs x 2 keypoints x 2 coordinates.
        assert!((l - 0.25 / 8.0).abs() < 1e-6, "{l}");
        let still = consistency_loss(&kp.narrow(0, 0, 2).unwrap())
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert_eq!(still, 0.0);
    }

    #[test]
    fn same_episode_pairs_stay_within_one_episode() {
        let bank = FrameBank {
            size: 1,
            frames: vec![vec![0; 3]; 10],
            episodes: vec![(0, 3), (3, 7)],
        };
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let episode = |i: usize| usize::from(i >= 3);
        let mut crossed = false;
        for _ in 0..200 {
            let (s, t) = Pairing::SameEpisode.draw(&bank, &mut rng);
            assert_eq!(episode(s), episode(t));
            let (s, t) = Pairing::Any.draw(&bank, &mut rng);
            crossed |= episode(s) != episode(t);
        }
        assert!(crossed, "independent pairs never crossed episodes");
    }
}
