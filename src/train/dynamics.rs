//! Training the inference and dynamics modules jointly (or the no-inference baseline) on
//! keypoint tracks, resumably.
//!
//! Each step draws `batch` episodes; from each, an observed window (its length drawn once per
//! step between `min_observed` and the episode length) for the inference module, and a
//! window of `history + rollout` frames for the dynamics module. The loss is the reference's:
//! `10 x` Gaussian negative log-likelihood of the rolled-out keypoints plus
//! `KL(posterior || prior)` per node; edge types are Gumbel-softmax samples (soft).

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use candle_core::{DType, Device, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::adam::{Adam, AdamConfig};
use crate::data::relation::RelationKind;
use crate::error::{Error, Result};
use crate::model::checkpoint::{self, safetensors_bytes, Checkpoint, CheckpointConfig};
use crate::model::discovery::{
    infer_graphs, sample, CausalConfig, CausalModel, CausalSection, Variant,
};
use crate::model::dynamics::{
    gaussian_nll, gumbel_softmax, kl_to_prior, marginal_kl, mean_type_entropy, EdgeGraph,
};
use crate::model::graph::{one_hot, seeded_linear_init, Topology};
use crate::model::tracks::{frames_tensor, Track};
use crate::stats::{best_names, ParamCalibration};

/// Everything that defines a run (stored in `config.json` so that `--resume` needs nothing).
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DynamicsTrainOptions {
    /// The model to train, with its graph prior.
    pub architecture: CausalConfig,
    /// Inference + dynamics, or the no-inference baseline.
    pub variant: Variant,
    /// Optimiser steps in all (a resumed run continues up to it).
    pub steps: usize,
    /// Windows per step, each from a random track (the tracks of one step share their number of
    /// keypoints).
    pub batch: usize,
    /// Adam's learning rate.
    pub lr: f64,
    /// Seed of the initialisation and of every step's draws (step `s` draws from its own stream, so
    /// a resumed run continues the same sequence).
    pub seed: u64,
    /// Fewest observed frames drawn for the inference module.
    pub min_observed: usize,
    /// Most observed frames drawn (None: the episode length). The inference module's cost
    /// grows with the frames and the pairs; long cloth episodes with 10 keypoints need a cap.
    #[serde(default)]
    pub max_observed: Option<usize>,
    /// Rollout steps of the loss.
    pub rollout: usize,
    /// Curriculum: the rollout starts at 2 steps and grows by one every this many optimiser
    /// steps up to `rollout` (0: full length from the start). Long rollouts of an untrained
    /// model diverge, and the likelihood then rewards maximal uncertainty instead of a
    /// better mean.
    #[serde(default)]
    pub curriculum_every: usize,
    /// Weight of the KL term.
    pub kl_weight: f64,
    /// Edge-parameter warm-up: for this many optimiser steps the dynamics sees the edge
    /// parameter as 0, so that only the edge types can carry the relations. Trained with the
    /// parameter from the start, one learned type took every pair and the parameter alone
    /// encoded what each relation does (measured: 100 of 120 pairs "rod", edge accuracy at
    /// chance, parameter |r| 0.82).
    #[serde(default)]
    pub param_warmup: usize,
    /// Weight of the marginal KL: the batch's average posterior against the prior (see
    /// [`marginal_kl`]); 0 turns it off.
    #[serde(default)]
    pub marginal_kl_weight: f64,
    /// Weight of the mean per-pair entropy of the edge-type posterior (see
    /// [`mean_type_entropy`]); 0 turns it off.
    #[serde(default)]
    pub type_entropy_weight: f64,
    /// Diagnostic probe, not unsupervised discovery: weight of a cross-entropy between the
    /// edge-type logits and the true relations of the training tracks (type k = relation k:
    /// none, spring, rod). It measures whether the inference module can tell the relations
    /// apart from its inputs at all; 0 (the default) turns it off.
    #[serde(default)]
    pub supervise_types_weight: f64,
    /// The dynamics windows (history and future) read the true positions of the balls the
    /// keypoints follow, while the inference module still observes the detected keypoints:
    /// the inference learns to read relations through perception noise, and the likelihood
    /// is not swamped by the noise of second differences of detected keypoints (measured:
    /// trained on true positions alone, edge accuracy fell from 60% to 32% on detected
    /// ones). It uses simulated positions, never the graph.
    #[serde(default)]
    pub targets_from_truth: bool,
    /// Only the inference module learns; the dynamics module's weights stay as they are.
    /// Why: trained on detected keypoints, the inference module's graphs are wrong more often
    /// than on true positions, and a dynamics module trained under wrong graphs learns to
    /// need its relations less, which weakens the likelihood that refines the graphs
    /// (measured on the Ball validation tracks from pixels: 87% edge accuracy after
    /// refinement with the dynamics trained on true positions, 82% after 600 further joint
    /// steps on detected keypoints).
    #[serde(default)]
    pub freeze_dynamics: bool,
    /// Validate every this many optimiser steps (0: only at the end).
    pub valid_every: usize,
    /// Save every this many optimiser steps (0: none by count); a run also saves every 10 minutes,
    /// at the end and on Ctrl-C.
    pub checkpoint_every: usize,
}

/// Counts and losses of a run, stored in `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct DynamicsSummary {
    /// Optimiser steps taken so far, over every session of the run.
    pub steps_done: usize,
    /// The training loss (10 times the negative log-likelihood, plus the weighted KL and other
    /// terms) of the last optimiser step (NaN before the first).
    pub last_train_loss: f64,
    /// Mean negative log-likelihood over fixed windows of the validation tracks at the last
    /// validation (`None` before the first, or without long enough validation tracks).
    pub last_valid_nll: Option<f64>,
    /// Edge accuracy on the validation tracks under the current naming (when they have truth).
    pub last_valid_edge_accuracy: Option<f64>,
    /// Seconds spent training, summed over every session of the run (pauses not counted).
    pub train_secs: f64,
    /// Whether the session stopped on Ctrl-C before `steps`.
    pub interrupted: bool,
}

/// Progress callbacks.
pub trait DynamicsObserver {
    /// Called after every optimiser step `step` of `total`, with that step's training loss.
    fn on_step(&mut self, step: usize, total: usize, loss: f64);
    /// Called after each validation at step `step`, with the validation NLL and the edge accuracy
    /// (`None` for the baseline or without ground truth).
    fn on_validation(&mut self, step: usize, nll: f64, edge_accuracy: Option<f64>);
}

impl DynamicsTrainOptions {
    /// Rollout steps of the loss at optimiser step `step`.
    pub fn rollout_at(&self, step: usize) -> usize {
        match self.curriculum_every {
            0 => self.rollout,
            n => (2 + step / n).min(self.rollout),
        }
    }
}

/// The optimizer state file of a variant.
pub fn optimizer_file(variant: Variant) -> String {
    format!("{}.optimizer.safetensors", variant.section())
}

/// A training run in progress.
pub struct DynamicsRun {
    /// The run's folder: weights, optimizer state and `config.json`.
    pub out: PathBuf,
    /// The run's options (saved in `config.json`, so that `--resume` needs nothing else).
    pub options: DynamicsTrainOptions,
    /// The trained variables (`inference.*`, `dynamics.*`).
    pub varmap: VarMap,
    /// The model the variables back.
    pub model: CausalModel,
    /// The optimiser with its state.
    pub adam: Adam,
    /// What each learned edge type is, once named on the training data (`None` before, and for the
    /// baseline).
    pub relation_names: Option<Vec<RelationKind>>,
    /// The edge parameter's calibration to world units per relation kind, fitted with the naming.
    pub param_calibration: Option<Vec<ParamCalibration>>,
    /// The other keys of the variant's `config.json` section (training options, summary, recorded
    /// metrics), kept across saves.
    pub record: serde_json::Map<String, serde_json::Value>,
    /// Seconds trained in earlier sessions of this run (read back from `config.json` on resume).
    pub train_secs: f64,
}

impl DynamicsRun {
    /// A fresh run writing into `out`: the model initialised from `options.seed`, Adam at
    /// `options.lr`, nothing named yet; nothing is written until [`DynamicsRun::save`].
    pub fn new(out: &Path, options: DynamicsTrainOptions, device: &Device) -> Result<Self> {
        // Fail before training, not at the first checkpoint.
        CheckpointConfig::read(out)?;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, device);
        let model = CausalModel::new(options.architecture.clone(), options.variant, vb)?;
        seeded_linear_init(&varmap, options.seed)?;
        let mut vars: Vec<(String, candle_core::Var)> = varmap
            .data()
            .lock()
            .expect("var map lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        let adam = Adam::new(
            vars,
            AdamConfig {
                lr: options.lr,
                ..Default::default()
            },
        )?;
        Ok(DynamicsRun {
            out: out.into(),
            options,
            varmap,
            model,
            adam,
            relation_names: None,
            param_calibration: None,
            record: Default::default(),
            train_secs: 0.0,
        })
    }

    /// Continues the run of `variant` saved in `out`; `steps` replaces the planned total.
    pub fn resume(out: &Path, variant: Variant, device: &Device) -> Result<Self> {
        Ok(Self::resume_with_passes(out, variant, device, None)?.0)
    }

    /// [`DynamicsRun::resume`], with the dynamics grown to `passes` correction passes (see
    /// `DynamicsConfig::passes`) where that is more than the run has: the new passes start
    /// from their initialisation (gates at zero, so the model predicts what it did), the
    /// rest from the saved weights and optimizer state. Also returns the passes the saved
    /// run had.
    pub fn resume_with_passes(
        out: &Path,
        variant: Variant,
        device: &Device,
        passes: Option<usize>,
    ) -> Result<(Self, usize)> {
        let cfg = CheckpointConfig::read(out)?;
        let config_path = out.join(checkpoint::CONFIG_FILE);
        let section = CausalSection::read(&cfg, variant, &Checkpoint::Folder(out.to_path_buf()))?
            .ok_or_else(|| {
            Error::format(
                &config_path,
                format!("no {} section to resume", variant.section()),
            )
        })?;
        let options: DynamicsTrainOptions = serde_json::from_value(
            section
                .record
                .get("training")
                .cloned()
                .ok_or_else(|| Error::format(&config_path, "no training options to resume"))?,
        )
        .map_err(|e| Error::format(&config_path, format!("training options: {e}")))?;
        let mut options = options;
        let saved_passes = options.architecture.dynamics.passes;
        if let Some(p) = passes {
            if p < saved_passes {
                return Err(Error::usage(format!(
                    "--passes {p}: the run has {saved_passes} correction passes, which cannot be removed"
                )));
            }
            options.architecture.dynamics.passes = p;
        }
        options
            .architecture
            .validate()
            .map_err(|m| Error::format(&config_path, format!("architecture: {m}")))?;
        let mut run = Self::new(out, options, device)?;
        // The tensors of passes the saved run did not have.
        let added = |name: &str| {
            name.strip_prefix("dynamics.correction.")
                .and_then(|rest| rest.split('.').next())
                .and_then(|p| p.parse::<usize>().ok())
                .is_some_and(|p| p >= saved_passes)
        };
        super::resume::restore_extended(
            &run.varmap,
            &mut run.adam,
            &out.join(variant.file()),
            &out.join(optimizer_file(variant)),
            &added,
        )?;
        run.relation_names = section.relation_names;
        run.param_calibration = section.param_calibration;
        run.record = section.record;
        run.train_secs = super::resume::recorded_train_secs(&run.record);
        Ok((run, saved_passes))
    }

    /// Sets the planned total of a resumed run; it must lie beyond the current step.
    pub fn set_steps(&mut self, steps: usize) -> Result<()> {
        super::resume::check_steps_beyond(steps, self.adam.step)?;
        self.options.steps = steps;
        Ok(())
    }

    /// Sets the learning rate from the next step on.
    pub fn set_lr(&mut self, lr: f64) {
        self.options.lr = lr;
        self.adam.config.lr = lr;
    }

    /// Writes weights, optimizer state and this variant's `config.json` section.
    pub fn save(&mut self, summary: &DynamicsSummary) -> Result<()> {
        // A config.json that cannot be read is an error, not a blank to overwrite (its other
        // sections would be lost); read before any weights are written.
        let mut cfg = CheckpointConfig::read(&self.out)?;
        std::fs::create_dir_all(&self.out).map_err(|e| Error::io(&self.out, e))?;
        let variant = self.options.variant;
        let step = self.adam.step;
        let meta = HashMap::from([
            ("step".to_string(), step.to_string()),
            ("variant".to_string(), variant.section().to_string()),
            (
                "source".to_string(),
                format!("vcdn {}", env!("CARGO_PKG_VERSION")),
            ),
        ]);
        let opt = safetensors_bytes(
            &self.adam.state(),
            HashMap::from([("step".to_string(), step.to_string())]),
        )?;
        let weights: HashMap<String, Tensor> = self
            .varmap
            .data()
            .lock()
            .expect("var map lock")
            .iter()
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        super::resume::save_pair(
            &self.out.join(variant.file()),
            &safetensors_bytes(&weights, meta)?,
            &self.out.join(optimizer_file(variant)),
            &opt,
        )?;
        if let Some(old) =
            CausalSection::read(&cfg, variant, &Checkpoint::Folder(self.out.clone()))?
        {
            if let Some(m) = old.record.get("metrics") {
                self.record.insert("metrics".into(), m.clone());
            }
        }
        self.record.insert(
            "training".into(),
            serde_json::to_value(&self.options).expect("options serialise"),
        );
        self.record.insert(
            "summary".into(),
            serde_json::to_value(summary).expect("summary serialises"),
        );
        let section = CausalSection {
            architecture: self.options.architecture.clone(),
            relation_names: self.relation_names.clone(),
            param_calibration: self.param_calibration.clone(),
            record: self.record.clone(),
        };
        cfg.other.insert(
            variant.section().into(),
            serde_json::to_value(section).expect("section serialises"),
        );
        cfg.write(&self.out)
    }

    /// One batch: observed windows, history, actions, future. Every track of `group` has the
    /// same number of keypoints.
    fn batch(
        &self,
        group: &[&Track],
        rollout: usize,
        rng: &mut impl Rng,
        device: &Device,
    ) -> Result<Batch> {
        let o = &self.options;
        let h = o.architecture.dynamics.history;
        let span = h + rollout;
        let shortest = group.iter().map(|t| t.num_frames()).min().unwrap_or(0);
        let min_obs = self
            .model
            .min_observed_frames()
            .max(o.min_observed)
            .min(shortest);
        let longest = o
            .max_observed
            .map_or(shortest, |m| m.clamp(min_obs, shortest));
        let observed = rng.random_range(min_obs..=longest);
        let mut parts: [Vec<Tensor>; 5] = Default::default();
        let (mut labels, mut known) = (Vec::new(), Vec::new());
        for _ in 0..o.batch {
            let track = group[rng.random_range(0..group.len())];
            if o.supervise_types_weight > 0.0 {
                let pairs = track.num_nodes() * track.num_nodes().saturating_sub(1) / 2;
                let truth = track.truth.as_ref().map(|t| t.pairs.as_slice());
                for p in 0..pairs {
                    let kind = truth.and_then(|t| t.get(p).copied().flatten());
                    labels.push(kind.map_or(0, |(k, _)| k.code() as u32));
                    known.push(if kind.is_some() { 1f32 } else { 0.0 });
                }
            }
            let t = track.num_frames();
            let s_obs = rng.random_range(0..=t - observed);
            let s_dyn = rng.random_range(0..=t - span);
            let (k, a) = track.window(s_obs, observed, device)?;
            parts[0].push(k);
            parts[1].push(a);
            let truth = if o.targets_from_truth {
                track.truth_at_nodes(s_dyn..s_dyn + span)
            } else {
                None
            };
            let frames = truth
                .as_deref()
                .unwrap_or(&track.keypoints[s_dyn..s_dyn + span]);
            parts[2].push(frames_tensor(&frames[..h], device)?);
            parts[3].push(frames_tensor(
                &track.actions[s_dyn..s_dyn + span - 1],
                device,
            )?);
            parts[4].push(frames_tensor(&frames[h..], device)?);
        }
        let [a, b, c, d, e] = parts.map(|p| Tensor::cat(&p, 0));
        let type_labels = if labels.is_empty() {
            None
        } else {
            let shape = (o.batch, labels.len() / o.batch);
            Some((
                Tensor::from_vec(labels, shape, device)?,
                Tensor::from_vec(known, shape, device)?,
            ))
        };
        Ok(Batch {
            type_labels,
            rollout,
            observed: a?,
            observed_actions: b?,
            history: c?,
            actions: d?,
            future: e?,
        })
    }

    /// Loss of one batch (`train`: Gumbel-softmax samples; otherwise the hard graph) and
    /// its mean negative log-likelihood.
    fn loss(
        &self,
        topology: &Topology,
        batch: &Batch,
        train: bool,
        rng: &mut impl Rng,
    ) -> Result<(Tensor, f64)> {
        let o = &self.options;
        let cfg = &o.architecture;
        let post = self
            .model
            .posterior(topology, &batch.observed, &batch.observed_actions)?;
        let mut graph = match (self.model.variant, train) {
            (Variant::Full, true) => EdgeGraph {
                weights: gumbel_softmax(&post.logits, cfg.temperature, rng)?,
                param: post.param.clone(),
            },
            (Variant::Full, false) => self.model.hard_graph(&post, rng)?,
            (Variant::Baseline, _) => {
                let (b, p, k) = post.logits.dims3()?;
                let draws: Vec<Vec<usize>> = (0..b)
                    .map(|_| (0..p).map(|_| sample(&cfg.prior, rng)).collect())
                    .collect();
                EdgeGraph {
                    weights: one_hot(&draws, k, post.logits.device())?,
                    param: post.param.clone(),
                }
            }
        };
        if self.adam.step < o.param_warmup {
            graph.param = graph.param.zeros_like()?;
        }
        let preds = self.model.dynamics.training_rollout(
            topology,
            &batch.history,
            &batch.actions,
            &graph,
            batch.rollout,
        )?;
        let mut nll_sum: Option<Tensor> = None;
        for (s, p) in preds.iter().enumerate() {
            let truth = batch.future.narrow(1, s, 1)?.squeeze(1)?;
            let nll = gaussian_nll(p, &truth)?.mean_all()?;
            nll_sum = Some(match nll_sum {
                Some(acc) => (acc + nll)?,
                None => nll,
            });
        }
        let nll = (nll_sum.expect("rollout of at least one step") / batch.rollout as f64)?;
        let nll_value = nll.to_scalar::<f32>()? as f64;
        let mut loss = (nll * 10.0)?;
        if self.model.variant == Variant::Full {
            let kl = (kl_to_prior(&post.logits, &cfg.prior)?.mean_all()? / topology.nodes as f64)?;
            loss = (loss + (kl * o.kl_weight)?)?;
            if o.marginal_kl_weight > 0.0 {
                let m = marginal_kl(&post.logits, &cfg.prior)?;
                loss = (loss + (m * o.marginal_kl_weight)?)?;
            }
            if let (Some((labels, known)), true) =
                (&batch.type_labels, o.supervise_types_weight > 0.0)
            {
                let log_q = candle_nn::ops::log_softmax(&post.logits, candle_core::D::Minus1)?;
                let picked = log_q.gather(&labels.unsqueeze(2)?, 2)?.squeeze(2)?;
                let ce = ((picked * known)?.sum_all()?.neg()?
                    / known.sum_all()?.to_scalar::<f32>()?.max(1.0) as f64)?;
                loss = (loss + (ce * o.supervise_types_weight)?)?;
            }
            if o.type_entropy_weight > 0.0 {
                let h = mean_type_entropy(&post.logits)?;
                loss = (loss + (h * o.type_entropy_weight)?)?;
            }
        }
        Ok((loss, nll_value))
    }

    /// Names the learned edge types by the best label permutation against the truth of
    /// `tracks` (graphs inferred from all their frames); returns the agreement, or `None`
    /// when no track has truth.
    pub fn name_relations(&mut self, tracks: &[Track], device: &Device) -> Result<Option<f64>> {
        if self.model.variant == Variant::Baseline {
            return Ok(None);
        }
        let samples = edge_samples(&self.model, tracks, device)?;
        if samples.is_empty() {
            return Ok(None);
        }
        let (names, acc, calibration) =
            name_and_calibrate(&samples, self.options.architecture.prior.len());
        self.relation_names = Some(names);
        self.param_calibration = Some(calibration);
        Ok(Some(acc))
    }

    /// Trains until `options.steps` or Ctrl-C; validates, names relations and checkpoints.
    pub fn train(
        &mut self,
        train: &[Track],
        valid: &[Track],
        observer: &mut dyn DynamicsObserver,
        device: &Device,
    ) -> Result<DynamicsSummary> {
        let o = self.options.clone();
        let span = o.architecture.dynamics.history + o.rollout;
        let usable: Vec<&Track> = train
            .iter()
            .filter(|t| t.num_frames() >= span.max(self.model.min_observed_frames()))
            .collect();
        if usable.is_empty() {
            return Err(Error::invalid(format!(
                "no training episode has the {} frames a step needs",
                span.max(self.model.min_observed_frames())
            )));
        }
        let mut groups: HashMap<usize, Vec<&Track>> = HashMap::new();
        for t in &usable {
            groups.entry(t.num_nodes()).or_default().push(t);
        }
        let mut topologies: HashMap<usize, Topology> = HashMap::new();
        for &n in groups.keys() {
            topologies.insert(n, Topology::new(n, device)?);
        }
        let valid_usable: Vec<&Track> = valid.iter().filter(|t| t.num_frames() >= span).collect();
        let mut summary = DynamicsSummary {
            steps_done: self.adam.step,
            last_train_loss: f64::NAN,
            last_valid_nll: None,
            last_valid_edge_accuracy: None,
            train_secs: self.train_secs,
            interrupted: false,
        };
        let mut since_save = Instant::now();
        let mut clock = super::clock::StepClock::default();
        while self.adam.step < o.steps {
            if crate::interrupt::interrupted() {
                summary.interrupted = true;
                break;
            }
            let step = self.adam.step;
            let mut rng = ChaCha8Rng::seed_from_u64(
                o.seed.wrapping_mul(0x9E37_79B9).wrapping_add(step as u64),
            );
            let pick = usable[rng.random_range(0..usable.len())].num_nodes();
            let group = &groups[&pick];
            let batch = self.batch(group, o.rollout_at(step), &mut rng, device)?;
            let (loss, _) = self.loss(&topologies[&pick], &batch, true, &mut rng)?;
            let mut grads = loss.backward()?;
            if o.freeze_dynamics {
                for (name, var) in self.varmap.data().lock().expect("var map lock").iter() {
                    if name.starts_with("dynamics.") {
                        grads.remove(var.as_tensor());
                    }
                }
            }
            self.adam.step(&grads)?;
            let loss = loss.to_scalar::<f32>()? as f64;
            if !loss.is_finite() {
                return Err(Error::invalid(format!(
                    "training diverged at step {step}: loss {loss}"
                )));
            }
            summary.last_train_loss = loss;
            summary.steps_done = self.adam.step;
            summary.train_secs += clock.tick();
            observer.on_step(self.adam.step, o.steps, loss);
            let done = self.adam.step == o.steps;
            let every = |n: usize| n > 0 && self.adam.step.is_multiple_of(n);
            if (every(o.valid_every) || done) && !valid_usable.is_empty() {
                let measured = (|| {
                    let nll = self.validation_nll(&valid_usable, device)?;
                    Ok((nll, self.validation_accuracy(valid, device)?))
                })();
                let Some((nll, acc)) = unless_interrupted(measured)? else {
                    summary.interrupted = true;
                    break;
                };
                summary.last_valid_nll = Some(nll);
                summary.last_valid_edge_accuracy = acc;
                observer.on_validation(self.adam.step, nll, acc);
                clock.restart();
            }
            if every(o.checkpoint_every) || since_save.elapsed().as_secs() > 600 {
                if unless_interrupted(self.name_relations(train, device))?.is_none() {
                    summary.interrupted = true;
                    break;
                }
                self.save(&summary)?;
                since_save = Instant::now();
                clock.restart();
            }
        }
        // Trained on several ball counts, the fewest is what matters downstream: a perception
        // with more keypoints than that has keypoints to spare in some videos.
        let mut counts: Vec<usize> = groups.keys().copied().collect();
        counts.sort_unstable();
        self.record.insert("num_keypoints".into(), counts[0].into());
        if counts.len() > 1 {
            self.record.insert("node_counts".into(), counts.into());
        }
        // Stopped by a signal, the run saves at once: naming the relations refines graphs
        // and would stop at the same signal (the naming of the last checkpoint stays).
        let agreement = match summary.interrupted {
            true => None,
            false => unless_interrupted(self.name_relations(train, device))?.flatten(),
        };
        summary.interrupted |= crate::interrupt::interrupted();
        if let Some(a) = agreement {
            self.record
                .insert("naming_agreement_on_training_data".into(), a.into());
        }
        self.save(&summary)?;
        Ok(summary)
    }

    /// Mean negative log-likelihood over fixed windows of the validation tracks (hard graph).
    fn validation_nll(&self, valid: &[&Track], device: &Device) -> Result<f64> {
        let mut rng = ChaCha8Rng::seed_from_u64(self.options.seed ^ 0x5EED);
        let mut total = 0.0;
        let mut count = 0;
        let mut groups: HashMap<usize, Vec<&Track>> = HashMap::new();
        for t in valid {
            groups.entry(t.num_nodes()).or_default().push(t);
        }
        let mut keys: Vec<usize> = groups.keys().copied().collect();
        keys.sort();
        for n in keys {
            let topology = Topology::new(n, device)?;
            for _ in 0..4 {
                let batch = self.batch(&groups[&n], self.options.rollout, &mut rng, device)?;
                let (_, nll) = self.loss(&topology, &batch, false, &mut rng)?;
                total += nll;
                count += 1;
            }
        }
        Ok(total / count.max(1) as f64)
    }

    /// Edge accuracy on `valid` under the current naming (the best one on `valid` when none
    /// is set yet).
    fn validation_accuracy(&self, valid: &[Track], device: &Device) -> Result<Option<f64>> {
        if self.model.variant == Variant::Baseline {
            return Ok(None);
        }
        let samples = edge_samples(&self.model, valid, device)?;
        if samples.is_empty() {
            return Ok(None);
        }
        Ok(Some(match &self.relation_names {
            Some(names) => {
                samples
                    .iter()
                    .filter(|s| names[s.learned] == s.kind)
                    .count() as f64
                    / samples.len() as f64
            }
            None => name_and_calibrate(&samples, self.options.architecture.prior.len()).1,
        }))
    }
}

/// `None` where a signal stopped the work (the run then saves what it has and stops, instead
/// of losing the steps since its last checkpoint); other errors pass.
fn unless_interrupted<T>(r: Result<T>) -> Result<Option<T>> {
    match r {
        Err(Error::Interrupted(_)) => Ok(None),
        r => r.map(Some),
    }
}

/// One pair with ground truth: what the model inferred and what is true.
#[derive(Debug, Clone, Copy)]
pub struct EdgeSample {
    /// The learned edge type inferred for the pair.
    pub learned: usize,
    /// The pair's true relation.
    pub kind: RelationKind,
    /// The inferred edge parameter (model units).
    pub param: f64,
    /// The true parameter (world units: a spring's rest length, a rod's length; 0 for none).
    pub true_param: f64,
}

/// Every pair with truth of `tracks`, graphs inferred from all frames of each track (at most
/// 100).
pub fn edge_samples(
    model: &CausalModel,
    tracks: &[Track],
    device: &Device,
) -> Result<Vec<EdgeSample>> {
    let mut by_shape: HashMap<(usize, usize), Vec<&Track>> = HashMap::new();
    for t in tracks.iter().filter(|t| t.truth.is_some()) {
        let len = t.num_frames().min(100);
        if len >= model.min_observed_frames() {
            by_shape.entry((t.num_nodes(), len)).or_default().push(t);
        }
    }
    let mut keys: Vec<(usize, usize)> = by_shape.keys().copied().collect();
    keys.sort();
    let mut samples = Vec::new();
    for key in keys {
        let group = &by_shape[&key];
        let graphs = infer_graphs(model, group, 0, key.1, device)?;
        for (track, g) in group.iter().zip(graphs) {
            let truth = track.truth.as_ref().expect("filtered");
            for (p, t) in truth.pairs.iter().enumerate() {
                if let Some((kind, true_param)) = t {
                    samples.push(EdgeSample {
                        learned: g.types[p],
                        kind: *kind,
                        param: g.params[p] as f64,
                        true_param: *true_param,
                    });
                }
            }
        }
    }
    Ok(samples)
}

/// Names and parameter calibrations from `samples`.
pub fn name_and_calibrate(
    samples: &[EdgeSample],
    k: usize,
) -> (Vec<RelationKind>, f64, Vec<ParamCalibration>) {
    let pairs: Vec<(usize, RelationKind)> = samples.iter().map(|s| (s.learned, s.kind)).collect();
    let (names, acc) = best_names(&pairs, k);
    let calibration = [RelationKind::Spring, RelationKind::Rod]
        .into_iter()
        .filter_map(|kind| {
            let of: Vec<&EdgeSample> = samples.iter().filter(|s| s.kind == kind).collect();
            let x: Vec<f64> = of.iter().map(|s| s.param).collect();
            let y: Vec<f64> = of.iter().map(|s| s.true_param).collect();
            ParamCalibration::fit(kind, &x, &y)
        })
        .collect();
    (names, acc, calibration)
}

struct Batch {
    /// For the supervised probe: per pair the true relation `[B, P]` (u32) and whether it is
    /// known `[B, P]` (f32 0/1).
    type_labels: Option<(Tensor, Tensor)>,
    rollout: usize,
    observed: Tensor,
    observed_actions: Tensor,
    history: Tensor,
    actions: Tensor,
    future: Tensor,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::episode::Episode;
    use crate::sim::multibody::{simulate, MultiBodyConfig};

    /// A simulated 30-frame episode of `balls` balls.
    fn episode(balls: usize, seed: u64) -> Episode {
        let cfg = MultiBodyConfig {
            num_balls: balls,
            num_frames: 30,
            ..Default::default()
        };
        simulate(&cfg, seed).unwrap()
    }

    /// Options of a tiny model (width 8), every extra term off.
    fn tiny_options() -> DynamicsTrainOptions {
        let mut architecture = CausalConfig::ball();
        architecture.inference.hidden = 8;
        architecture.dynamics.hidden = 8;
        DynamicsTrainOptions {
            architecture,
            variant: Variant::Full,
            steps: 1,
            batch: 2,
            lr: 1e-3,
            seed: 0,
            min_observed: 12,
            rollout: 2,
            curriculum_every: 0,
            kl_weight: 0.0,
            param_warmup: 0,
            marginal_kl_weight: 0.0,
            type_entropy_weight: 0.0,
            supervise_types_weight: 0.0,
            targets_from_truth: false,
            freeze_dynamics: false,
            max_observed: None,
            valid_every: 0,
            checkpoint_every: 0,
        }
    }

    /// With `targets_from_truth`, the inference module observes the detected keypoints and
    /// the dynamics windows hold the true positions of the balls they follow.
    #[test]
    fn truth_targets_replace_only_the_dynamics_windows() {
        let dev = Device::Cpu;
        let ep = episode(3, 3);
        let truth = Track::ground_truth("t".into(), &ep);
        let shifted: Vec<Vec<[f32; 2]>> = truth
            .keypoints
            .iter()
            .map(|f| f.iter().map(|p| [p[0] + 0.03, p[1]]).collect())
            .collect();
        let detected = Track::detected("d".into(), shifted, &ep).unwrap();
        let mut means = Vec::new();
        for from_truth in [false, true] {
            let options = DynamicsTrainOptions {
                targets_from_truth: from_truth,
                ..tiny_options()
            };
            let dir = tempfile::tempdir().unwrap();
            let run = DynamicsRun::new(dir.path(), options, &dev).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let b = run.batch(&[&detected], 2, &mut rng, &dev).unwrap();
            let mean_x = |t: &Tensor| {
                t.narrow(3, 0, 1)
                    .unwrap()
                    .mean_all()
                    .unwrap()
                    .to_scalar::<f32>()
                    .unwrap()
            };
            means.push([mean_x(&b.observed), mean_x(&b.history), mean_x(&b.future)]);
        }
        // Same draws: the observed windows agree, the dynamics windows lose the 0.03 shift.
        assert_eq!(means[0][0], means[1][0]);
        for w in 1..3 {
            assert!((means[0][w] - means[1][w] - 0.03).abs() < 1e-5, "{means:?}");
        }
    }

    struct Quiet;
    impl DynamicsObserver for Quiet {
        fn on_step(&mut self, _: usize, _: usize, _: f64) {}
        fn on_validation(&mut self, _: usize, _: f64, _: Option<f64>) {}
    }

    /// With `freeze_dynamics` training moves the inference module's weights and leaves every
    /// dynamics weight as it was; without it both move.
    #[test]
    fn a_frozen_dynamics_module_keeps_its_weights() {
        let dev = Device::Cpu;
        let tracks: Vec<Track> = (0..2)
            .map(|s| Track::ground_truth(s.to_string(), &episode(3, s)))
            .collect();
        for freeze in [false, true] {
            let options = DynamicsTrainOptions {
                steps: 3,
                freeze_dynamics: freeze,
                ..tiny_options()
            };
            let dir = tempfile::tempdir().unwrap();
            let mut run = DynamicsRun::new(dir.path(), options, &dev).unwrap();
            let weights = |run: &DynamicsRun| -> Vec<(String, Vec<f32>)> {
                let data = run.varmap.data().lock().unwrap();
                let mut v: Vec<(String, Vec<f32>)> = data
                    .iter()
                    .map(|(n, var)| (n.clone(), var.flatten_all().unwrap().to_vec1().unwrap()))
                    .collect();
                v.sort_by(|a, b| a.0.cmp(&b.0));
                v
            };
            let before = weights(&run);
            run.train(&tracks, &[], &mut Quiet, &dev).unwrap();
            let after = weights(&run);
            let moved = |prefix: &str| {
                before
                    .iter()
                    .zip(&after)
                    .filter(|(b, a)| b.0.starts_with(prefix) && b.1 != a.1)
                    .count()
            };
            assert!(moved("inference.") > 0);
            assert_eq!(moved("dynamics.") == 0, freeze, "freeze {freeze}");
        }
    }

    #[test]
    fn the_likelihood_reaches_the_inference_module_through_the_gumbel_softmax() {
        let dev = Device::Cpu;
        let options = DynamicsTrainOptions {
            min_observed: 10,
            rollout: 3,
            ..tiny_options()
        };
        let dir = tempfile::tempdir().unwrap();
        let run = DynamicsRun::new(dir.path(), options, &dev).unwrap();
        let ep = episode(3, 1);
        let track = Track::ground_truth("0".into(), &ep);
        let mut rng = ChaCha8Rng::seed_from_u64(0);
        let topology = Topology::new(3, &dev).unwrap();
        let batch = run.batch(&[&track], 3, &mut rng, &dev).unwrap();
        let (loss, _) = run.loss(&topology, &batch, true, &mut rng).unwrap();
        let grads = loss.backward().unwrap();
        let data = run.varmap.data().lock().unwrap();
        let mut reached = 0;
        for (name, var) in data.iter().filter(|(n, _)| n.starts_with("inference.")) {
            let g = grads
                .get(var)
                .unwrap_or_else(|| panic!("no gradient for {name}"));
            if g.abs()
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
            {
                reached += 1;
            }
        }
        assert!(
            reached > 10,
            "only {reached} inference tensors got a gradient"
        );
    }

    /// The supervised probe's labels are the true relation codes of the batch's tracks, in
    /// the posterior's pair order, and its cross-entropy moves the loss.
    #[test]
    fn the_supervised_probe_labels_follow_the_true_relations() {
        let dev = Device::Cpu;
        let options = |w: f64| DynamicsTrainOptions {
            min_observed: 12,
            rollout: 2,
            supervise_types_weight: w,
            ..tiny_options()
        };
        let ep = episode(4, 2);
        let track = Track::ground_truth("0".into(), &ep);
        let truth: Vec<u32> = track
            .truth
            .as_ref()
            .unwrap()
            .pairs
            .iter()
            .map(|p| p.unwrap().0.code() as u32)
            .collect();
        let topology = Topology::new(4, &dev).unwrap();
        let mut losses = Vec::new();
        for w in [0.0, 100.0] {
            let dir = tempfile::tempdir().unwrap();
            let run = DynamicsRun::new(dir.path(), options(w), &dev).unwrap();
            let mut rng = ChaCha8Rng::seed_from_u64(0);
            let batch = run.batch(&[&track], 2, &mut rng, &dev).unwrap();
            match &batch.type_labels {
                None => assert_eq!(w, 0.0),
                Some((labels, known)) => {
                    let labels = labels.to_vec2::<u32>().unwrap();
                    assert_eq!(labels, vec![truth.clone(), truth.clone()]);
                    let known = known.to_vec2::<f32>().unwrap();
                    assert!(known.iter().flatten().all(|&k| k == 1.0));
                }
            }
            let mut rng = ChaCha8Rng::seed_from_u64(5);
            let (loss, _) = run.loss(&topology, &batch, false, &mut rng).unwrap();
            losses.push(loss.to_scalar::<f32>().unwrap());
        }
        // Same seed, same weights: only the probe's term differs (cross-entropy > 0).
        assert!(losses[1] > losses[0] + 1.0, "{losses:?}");
    }
}
