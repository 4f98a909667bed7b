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
    self, safetensors_bytes, CheckpointConfig, PerceptionSection, PERCEPTION_FILE,
};
use crate::model::perception::{PerceptionConfig, Transporter};

/// File name of the optimizer state inside a checkpoint folder.
pub const OPTIMIZER_FILE: &str = "optimizer.safetensors";

/// Everything a perception training run needs.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PerceptionTrainOptions {
    pub architecture: PerceptionConfig,
    pub steps: usize,
    pub batch: usize,
    pub lr: f64,
    pub seed: u64,
    /// Validation every this many steps (0: only at the end).
    pub valid_every: usize,
    /// Checkpoint every this many steps (0: only at the end).
    pub checkpoint_every: usize,
    /// Number of fixed validation pairs.
    pub valid_pairs: usize,
    /// How source and target frames are paired.
    #[serde(default)]
    pub pairs: Pairing,
    /// Broader Gaussian heatmaps early in training (see [`InvStdWarmup`]).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub inv_std_warmup: Option<InvStdWarmup>,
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
    pub start: f64,
    pub from_step: usize,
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
    pub steps_done: usize,
    pub last_train_loss: f64,
    pub last_valid_loss: Option<f64>,
    /// Wall-clock seconds spent training, summed over resumed sessions.
    pub train_secs: f64,
    pub interrupted: bool,
}

/// Receives progress; the command line draws it (progress bar, Rerun curves).
pub trait TrainObserver {
    /// After every step.
    fn on_step(&mut self, _step: usize, _total: usize, _loss: f64) {}
    /// After every validation, with the model to inspect.
    fn on_validation(&mut self, _step: usize, _valid_loss: f64, _model: &Transporter) {}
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

/// A training run in progress.
pub struct PerceptionRun {
    pub out: PathBuf,
    pub options: PerceptionTrainOptions,
    pub varmap: VarMap,
    pub model: Transporter,
    pub adam: Adam,
    /// Free-form description stored in `config.json` (command, data, ...).
    pub record: serde_json::Map<String, serde_json::Value>,
    pub train_secs: f64,
}

impl PerceptionRun {
    /// A fresh run writing into `out`.
    pub fn new(out: &Path, options: PerceptionTrainOptions, device: &Device) -> Result<Self> {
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
    pub fn resume(out: &Path, steps: Option<usize>, device: &Device) -> Result<Self> {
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
        let mut run = Self::new(out, options, device)?;
        if let Some(s) = steps {
            run.options.steps = s;
        }
        super::resume::restore(
            &run.varmap,
            &mut run.adam,
            &out.join(PERCEPTION_FILE),
            &out.join(OPTIMIZER_FILE),
        )?;
        run.record = section.record;
        run.train_secs = run
            .record
            .get("summary")
            .and_then(|s| s.get("train_secs"))
            .and_then(|v| v.as_f64())
            .unwrap_or(0.0);
        Ok(run)
    }

    /// Writes weights, optimizer state and `config.json` (with `extra` merged into the record).
    pub fn save(&mut self, summary: &RunSummary) -> Result<()> {
        std::fs::create_dir_all(&self.out).map_err(|e| Error::io(&self.out, e))?;
        let step = self.adam.step;
        let meta = metadata(&self.options.architecture, step);
        let opt_bytes = safetensors_bytes(
            &self.adam.state(),
            HashMap::from([("step".to_string(), step.to_string())]),
        )?;
        checkpoint::write_atomic(&self.out.join(OPTIMIZER_FILE), &opt_bytes)?;
        let weights = perception_tensors(&self.varmap, &self.model, step)?;
        checkpoint::write_atomic(
            &self.out.join(PERCEPTION_FILE),
            &safetensors_bytes(&weights, meta)?,
        )?;
        let mut cfg = CheckpointConfig::read(&self.out).unwrap_or_default();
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
            let (src, tgt): (Vec<usize>, Vec<usize>) = (0..self.options.batch)
                .map(|_| self.options.pairs.draw(train, &mut rng))
                .unzip();
            let (s, t) = (
                train.batch(&src, device).map_err(e)?,
                train.batch(&tgt, device).map_err(e)?,
            );
            let rec = self.model.reconstruct(&s, &t, true).map_err(e)?;
            let loss = Transporter::loss(&rec.output, &t).map_err(e)?;
            let grads = loss.backward().map_err(e)?;
            self.adam.step(&grads).map_err(e)?;
            let loss = loss.to_scalar::<f32>().map_err(e)? as f64;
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
            let every = |n: usize| n > 0 && self.adam.step.is_multiple_of(n);
            if (every(self.options.valid_every) || done) && !valid_pairs.is_empty() {
                let v = self.validation_loss(valid, &valid_pairs, device)?;
                summary.last_valid_loss = Some(v);
                observer.on_validation(self.adam.step, v, &self.model);
                clock.restart();
            }
            if every(self.options.checkpoint_every) || since_save.elapsed().as_secs() > 600 {
                self.save(&summary)?;
                since_save = Instant::now();
                clock.restart();
            }
        }
        self.model.config.inv_std = self.options.architecture.inv_std;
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
