//! Causal discovery: the inference module and the dynamics module together, as one
//! checkpoint file (`dynamics.safetensors`, tensors `inference.*` and `dynamics.*`), and the
//! no-inference baseline (`baseline.safetensors`, `dynamics.*` only: its graph is drawn from
//! the prior). `config.json` holds each one's section (`dynamics`, `baseline`): sizes, prior,
//! the names of the learned edge types, and the training record.

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use rand::Rng;
use serde::{Deserialize, Serialize};

use super::checkpoint::{
    check_weights, parse_safetensors, Checkpoint, CheckpointConfig, CONFIG_FILE,
};
use super::dynamics::{hard_types, DynamicsConfig, DynamicsModule, EdgeGraph, RelationForm};
use super::graph::{one_hot, Topology};
use super::inference::{EdgePosterior, InferenceConfig, InferenceModule};
use super::refine::{refine_types, Proposal, RefineConfig};
use crate::data::edit::Edit;
use crate::data::relation::{self, RelationKind};
use crate::error::{Error, Result};
use crate::stats::ParamCalibration;

/// Weights of the inference + dynamics model.
pub const DYNAMICS_FILE: &str = "dynamics.safetensors";
/// Weights of the no-inference baseline.
pub const BASELINE_FILE: &str = "baseline.safetensors";

/// With or without the inference module.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum Variant {
    /// Inference + dynamics: the graph is inferred from the observed frames.
    Full,
    /// Dynamics only, the graph drawn from the prior (the reference's "without inference").
    Baseline,
}

impl Variant {
    /// The checkpoint file of this variant.
    pub fn file(self) -> &'static str {
        match self {
            Variant::Full => DYNAMICS_FILE,
            Variant::Baseline => BASELINE_FILE,
        }
    }

    /// The `config.json` section of this variant.
    pub fn section(self) -> &'static str {
        match self {
            Variant::Full => "dynamics",
            Variant::Baseline => "baseline",
        }
    }
}

/// Architecture and graph prior.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct CausalConfig {
    /// Sizes of the inference module (unused by the baseline).
    pub inference: InferenceConfig,
    /// Sizes and relation form of the dynamics module.
    pub dynamics: DynamicsConfig,
    /// Prior over edge types (type 0 = no relation).
    pub prior: Vec<f64>,
    /// Gumbel-softmax temperature in training.
    pub temperature: f64,
    /// How inferred graphs are refined by the dynamics' likelihood of the observed frames
    /// (none: the inference module's most likely types, as older checkpoints).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub refine: Option<RefineConfig>,
}

impl CausalConfig {
    /// The sizes chosen for the Multi-Body world on a 2-core CPU (see the README).
    pub fn ball() -> Self {
        CausalConfig {
            inference: InferenceConfig {
                hidden: 64,
                edge_types: 3,
                kernel: 5,
                temporal_layers: 2,
                steps: 2,
                accelerations: true,
                param_offset: Some(super::inference::DEFAULT_PARAM_OFFSET),
                smoothing: 0,
            },
            // The state is Markov in (position, velocity), so two frames suffice; a longer
            // history lets the dynamics extrapolate the last acceleration and ignore the
            // graph (measured: with 10 frames the edge accuracy stayed at chance for 1,800
            // steps while the likelihood improved).
            dynamics: DynamicsConfig {
                hidden: 64,
                edge_types: 3,
                history: 2,
                steps: 2,
                edge_param: true,
                log_std_max: super::dynamics::LOG_STD_RANGE.1,
                relations: RelationForm::Central,
                sided_law: true,
                passes: 0,
            },
            prior: vec![0.4, 0.3, 0.3],
            temperature: 0.5,
            refine: Some(RefineConfig::default()),
        }
    }

    /// Checks sizes that the modules cannot work with.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let (i, d) = (&self.inference, &self.dynamics);
        if i.edge_types != d.edge_types || self.prior.len() != i.edge_types {
            return Err(format!(
                "edge types disagree: inference {}, dynamics {}, prior {}",
                i.edge_types,
                d.edge_types,
                self.prior.len()
            ));
        }
        if !(2..=3).contains(&i.edge_types)
            || !(1..=1024).contains(&i.hidden)
            || !(1..=1024).contains(&d.hidden)
            || !(1..=15).contains(&i.kernel)
            || i.temporal_layers > 8
            || i.steps > 8
            || d.steps > 8
            || d.passes > 8
        {
            return Err(format!(
                "sizes out of range: 2 or 3 edge types, widths 1..=1024, kernel 1..=15, at most 8 layers, steps or passes (got {i:?}, {d:?})"
            ));
        }
        if d.passes > 0 && d.relations != RelationForm::Central {
            return Err(format!(
                "correction passes need the central dynamics, got {} with {:?} relations",
                d.passes, d.relations
            ));
        }
        if !(2..=50).contains(&d.history) {
            return Err(format!(
                "the dynamics history must be 2 to 50 frames, got {}",
                d.history
            ));
        }
        if i.smoothing > 50 || i.param_offset.is_some_and(|o| !(o.is_finite() && o >= 0.0)) {
            return Err(format!(
                "smoothing must be at most 50 frames and the parameter offset a length >= 0, got {} and {:?}",
                i.smoothing, i.param_offset
            ));
        }
        if !(d.log_std_max.is_finite() && self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(format!(
                "log_std_max and the temperature must be finite (the temperature positive), got {} and {}",
                d.log_std_max, self.temperature
            ));
        }
        if let Some(r) = &self.refine {
            r.validate()?;
            if !r.bias.is_empty() && r.bias.len() != self.prior.len() {
                return Err(format!(
                    "the refinement's type offsets need one per edge type ({}), got {:?}",
                    self.prior.len(),
                    r.bias
                ));
            }
            if r.searched_types
                .iter()
                .any(|&t| t == 0 || t >= self.prior.len())
            {
                return Err(format!(
                    "the refinement's searched types must be relations, 1 to {}, got {:?}",
                    self.prior.len() - 1,
                    r.searched_types
                ));
            }
            if let Some(bad) = r
                .param_ranges
                .iter()
                .find(|b| b.edge_type >= self.prior.len())
            {
                return Err(format!(
                    "the refinement's parameter range is for edge type {}, but the model has {} types",
                    bad.edge_type,
                    self.prior.len()
                ));
            }
        }
        let sum: f64 = self.prior.iter().sum();
        let finite = sum.is_finite() && self.prior.iter().all(|p| p.is_finite());
        if !finite || (sum - 1.0).abs() > 1e-6 || self.prior.iter().any(|&p| p <= 0.0) {
            return Err(format!(
                "the prior must be positive and sum to 1, got {:?}",
                self.prior
            ));
        }
        Ok(())
    }
}

/// One variant's section of `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CausalSection {
    /// The model's architecture and graph prior.
    pub architecture: CausalConfig,
    /// `relation_names[k]`: what learned edge type `k` is (set after training by the best
    /// label permutation on the training data).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub relation_names: Option<Vec<RelationKind>>,
    /// Linear maps from the learned edge parameter to world units per relation kind, fitted
    /// on the training data with the naming.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub param_calibration: Option<Vec<crate::stats::ParamCalibration>>,
    /// Every other key of the section, kept as written: the training options (`training`), the
    /// run's summary (`summary`), recorded metrics (`metrics`), ...
    #[serde(default, flatten)]
    pub record: serde_json::Map<String, serde_json::Value>,
}

impl CausalSection {
    /// The section of `variant` in `cfg` (the config of `checkpoint`), if present.
    pub fn read(
        cfg: &CheckpointConfig,
        variant: Variant,
        checkpoint: &Checkpoint,
    ) -> Result<Option<Self>> {
        cfg.other
            .get(variant.section())
            .map(|v| {
                serde_json::from_value(v.clone()).map_err(|e| {
                    Error::format(
                        checkpoint.path_of(CONFIG_FILE),
                        format!("malformed {} section: {e}", variant.section()),
                    )
                })
            })
            .transpose()
    }
}

/// The inference module (absent in the baseline) and the dynamics module.
#[derive(Debug, Clone)]
pub struct CausalModel {
    /// Architecture, prior and refinement settings.
    pub config: CausalConfig,
    /// With or without the inference module.
    pub variant: Variant,
    /// The inference module (`None` for the baseline).
    pub inference: Option<InferenceModule>,
    /// The dynamics module.
    pub dynamics: DynamicsModule,
}

impl CausalModel {
    /// Builds the modules of `variant` under `vb` (`inference.*`, `dynamics.*`); `vb` either holds
    /// the weights (inference) or backs a `VarMap` (training). Fails on an invalid `config`.
    pub fn new(config: CausalConfig, variant: Variant, vb: VarBuilder) -> Result<Self> {
        config.validate().map_err(Error::invalid)?;
        let inference = match variant {
            Variant::Full => Some(InferenceModule::new(config.inference, vb.pp("inference"))?),
            Variant::Baseline => None,
        };
        let dynamics = DynamicsModule::new(config.dynamics, vb.pp("dynamics"))?;
        Ok(CausalModel {
            config,
            variant,
            inference,
            dynamics,
        })
    }

    /// Frames the model must observe to infer a graph.
    pub fn min_observed_frames(&self) -> usize {
        self.inference.as_ref().map_or(0, |i| i.config.min_frames())
    }

    /// Refines `graph`, inferred from `frames` of `track`, against the same frames by the
    /// dynamics' likelihood (see [`super::refine`]). A model without refinement settings, or
    /// frames too few for one step, give the graph back unchanged.
    pub fn refine(
        &self,
        track: &super::tracks::Track,
        frames: std::ops::Range<usize>,
        graph: InferredGraph,
        device: &Device,
    ) -> Result<InferredGraph> {
        let Some(config) = &self.config.refine else {
            return Ok(graph);
        };
        let proposal = Proposal {
            types: &graph.types,
            params: &graph.params,
        };
        let refined = refine_types(
            &self.dynamics,
            &self.config.prior,
            config,
            track,
            frames,
            proposal,
            device,
        )?;
        Ok(match refined {
            Some(r) => InferredGraph {
                probs: r.probs,
                types: r.types,
                params: r.params,
                evidence: Some(r.evidence),
            },
            None => graph,
        })
    }

    /// The posterior over the graph from keypoints and actions `[B, T, N, 2]`; for the
    /// baseline, the prior itself.
    pub fn posterior(
        &self,
        topology: &Topology,
        keypoints: &Tensor,
        actions: &Tensor,
    ) -> Result<EdgePosterior> {
        match &self.inference {
            Some(inf) => Ok(inf.forward(topology, keypoints, actions)?),
            None => {
                let b = keypoints.dim(0)?;
                let p = topology.num_pairs();
                let k = self.config.prior.len();
                let logp: Vec<f32> = (0..b * p)
                    .flat_map(|_| self.config.prior.iter().map(|q| q.ln() as f32))
                    .collect();
                Ok(EdgePosterior {
                    logits: Tensor::from_vec(logp, (b, p, k), keypoints.device())?,
                    param: Tensor::zeros((b, p, 1), DType::F32, keypoints.device())?,
                })
            }
        }
    }

    /// The graph used at evaluation: the most likely type per pair, or for the baseline a
    /// graph drawn from the prior with `rng`.
    pub fn hard_graph(&self, posterior: &EdgePosterior, rng: &mut impl Rng) -> Result<EdgeGraph> {
        let weights = match self.variant {
            Variant::Full => hard_types(&posterior.logits)?,
            Variant::Baseline => {
                let (b, p, k) = posterior.logits.dims3()?;
                let draws = (0..b)
                    .map(|_| (0..p).map(|_| sample(&self.config.prior, rng)).collect())
                    .collect::<Vec<Vec<usize>>>();
                one_hot(&draws, k, posterior.logits.device())?
            }
        };
        Ok(EdgeGraph {
            weights,
            param: posterior.param.clone(),
        })
    }
}

/// A draw from a categorical distribution.
pub fn sample(probs: &[f64], rng: &mut impl Rng) -> usize {
    let u: f64 = rng.random_range(0.0..1.0);
    let mut acc = 0.0;
    for (k, p) in probs.iter().enumerate() {
        acc += p;
        if u < acc {
            return k;
        }
    }
    probs.len() - 1
}

/// A loaded model with its names for the edge types.
pub struct LoadedCausal {
    /// The model, its weights loaded.
    pub model: CausalModel,
    /// `relation_names[k]`: what learned edge type `k` is (the checkpoint's naming; without one,
    /// none, spring, rod in order).
    pub relation_names: Vec<RelationKind>,
    /// The variant's `config.json` section (architecture, naming, calibration, training record).
    pub section: CausalSection,
}

/// Loads `variant` from `checkpoint`, strictly: the section must exist in `config.json`,
/// every tensor must be present with the right shape.
pub fn load_causal(
    checkpoint: &Checkpoint,
    variant: Variant,
    device: &Device,
) -> Result<LoadedCausal> {
    let cfg = CheckpointConfig::read_from(checkpoint)?;
    let weights = checkpoint.path_of(variant.file());
    let section = CausalSection::read(&cfg, variant, checkpoint)?.ok_or_else(|| {
        Error::invalid(format!(
            "checkpoint {} has no {} weights (no '{}' section in config.json; train them with `vcdn train dynamics`)",
            checkpoint.label(),
            match variant {
                Variant::Full => "inference + dynamics",
                Variant::Baseline => "baseline",
            },
            variant.section()
        ))
    })?;
    let bytes = checkpoint.read(variant.file())?.ok_or_else(|| {
        Error::invalid(format!(
            "checkpoint {} lacks {}",
            checkpoint.label(),
            variant.file()
        ))
    })?;
    section.architecture.validate().map_err(|m| {
        Error::format(
            checkpoint.path_of(CONFIG_FILE),
            format!("{}: {m}", variant.section()),
        )
    })?;
    let (tensors, _) = parse_safetensors(&bytes, &weights)?;
    check_weights(&tensors, &weights)?;
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    let model = CausalModel::new(section.architecture.clone(), variant, vb).map_err(|e| {
        Error::format(
            &weights,
            format!("weights do not fit the model: {}", strip(&e.to_string())),
        )
    })?;
    let k = section.architecture.prior.len();
    let relation_names = section
        .relation_names
        .clone()
        .unwrap_or_else(|| RelationKind::ALL.iter().copied().take(k).collect());
    if relation_names.len() != k {
        return Err(Error::format(
            checkpoint.path_of(CONFIG_FILE),
            format!("{} relation names for {k} edge types", relation_names.len()),
        ));
    }
    Ok(LoadedCausal {
        model,
        relation_names,
        section,
    })
}

fn strip(message: &str) -> String {
    message.lines().next().unwrap_or(message).to_string()
}

/// The inferred graph of one track, per unordered pair (reference order).
#[derive(Debug, Clone, Serialize)]
pub struct InferredGraph {
    /// Probability of each learned edge type.
    pub probs: Vec<Vec<f32>>,
    /// Most likely learned type.
    pub types: Vec<usize>,
    /// The continuous edge parameter.
    pub params: Vec<f32>,
    /// What a refined graph's probabilities come from (none for the inference module's own).
    #[serde(skip)]
    pub evidence: Option<super::refine::Evidence>,
}

/// Infers the graphs of `tracks` (all with the same number of keypoints) from frames
/// `start..start + len` of each, refined against the same frames when the model says so
/// (see [`super::refine`]). Each track is inferred on its own, so that a graph does not
/// depend on which other tracks were inferred with it (the refinement, which costs far more,
/// runs per track anyway).
pub fn infer_graphs(
    model: &CausalModel,
    tracks: &[&super::tracks::Track],
    start: usize,
    len: usize,
    device: &Device,
) -> Result<Vec<InferredGraph>> {
    let mut out = Vec::with_capacity(tracks.len());
    let Some(first) = tracks.first() else {
        return Ok(out);
    };
    let topology = Topology::new(first.num_nodes(), device)?;
    for chunk in tracks.chunks(1) {
        let mut kps = Vec::new();
        let mut acts = Vec::new();
        for t in chunk {
            let (k, a) = t.window(start, len, device)?;
            kps.push(k);
            acts.push(a);
        }
        let post = model.posterior(&topology, &Tensor::cat(&kps, 0)?, &Tensor::cat(&acts, 0)?)?;
        let probs: Vec<Vec<Vec<f32>>> =
            candle_nn::ops::softmax(&post.logits, candle_core::D::Minus1)?.to_vec3()?;
        let params: Vec<Vec<Vec<f32>>> = post.param.to_vec3()?;
        for ((p, q), track) in probs.into_iter().zip(params).zip(chunk) {
            let types = p
                .iter()
                .map(|row| {
                    row.iter()
                        .enumerate()
                        .max_by(|a, b| a.1.total_cmp(b.1))
                        .map_or(0, |(k, _)| k)
                })
                .collect();
            let proposal = InferredGraph {
                probs: p,
                types,
                params: q.into_iter().map(|v| v[0]).collect(),
                evidence: None,
            };
            out.push(model.refine(track, start..start + len, proposal, device)?);
        }
    }
    Ok(out)
}

/// A definite graph over the unordered pairs: a learned edge type and a parameter each, as
/// inferred (most likely type) or as edited by a user.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairGraph {
    /// `types[p]`: the learned edge type of pair `p` (reference pair order).
    pub types: Vec<usize>,
    /// `params[p]`: its edge parameter (model units).
    pub params: Vec<f32>,
}

impl PairGraph {
    /// The graph with `edits` applied: relation names to the model's learned types (`names`),
    /// lengths to its parameter through `calibration`. An edit that gives no length keeps the
    /// pair's parameter when its type stays, and otherwise starts the new relation at the
    /// keypoints' distance in `last_keypoints` (the last history frame).
    pub fn edited(
        &self,
        edits: &[Edit],
        names: &[RelationKind],
        calibration: &[ParamCalibration],
        last_keypoints: &[[f32; 2]],
    ) -> Result<PairGraph> {
        let base = self;
        let mut g = base.clone();
        for e in edits {
            let p = relation::pair_index(e.i, e.j);
            let learned = names.iter().position(|n| *n == e.kind).ok_or_else(|| {
                Error::invalid(format!(
                    "the model has no edge type named {} (its types: {names:?})",
                    e.kind
                ))
            })?;
            let calibration = calibration.iter().find(|c| c.kind == e.kind);
            let param = match (e.param, calibration) {
            (Some(v), Some(c)) => c.to_model(v) as f32,
            (Some(_), None) if e.kind != RelationKind::None => {
                return Err(Error::invalid(format!(
                    "the checkpoint has no calibration of {} lengths, so '{}' cannot be set; leave the length out",
                    e.kind,
                    match e.kind {
                        RelationKind::Spring => "rest",
                        _ => "length",
                    }
                )))
            }
            _ if names[base.types[p]] == e.kind => base.params[p],
            (None, Some(c)) => {
                // A new relation at the keypoints' current distance.
                let last = last_keypoints;
                let d = ((last[e.i][0] - last[e.j][0]).powi(2)
                    + (last[e.i][1] - last[e.j][1]).powi(2))
                .sqrt();
                c.to_model(d as f64 * 80.0) as f32
            }
            _ => base.params[p],
        };
            g.types[p] = learned;
            g.params[p] = param;
        }
        Ok(g)
    }

    /// The most likely graph of an inference.
    pub fn from_inferred(g: &InferredGraph) -> Self {
        PairGraph {
            types: g.types.clone(),
            params: g.params.clone(),
        }
    }

    /// As the dynamics module's input (batch of one), with `k` edge types.
    pub fn to_edge_graph(&self, k: usize, device: &Device) -> Result<EdgeGraph> {
        let p = self.types.len();
        Ok(EdgeGraph {
            weights: one_hot(std::slice::from_ref(&self.types), k, device)?,
            param: Tensor::from_vec(self.params.clone(), (1, p, 1), device)?,
        })
    }
}

/// A predicted future: per step, per keypoint, the mean and the Cholesky factor
/// `(log l11, log l22, l21)` of its Gaussian (in units of `1 / ACCELERATION_SCALE`).
#[derive(Debug, Clone, Serialize)]
pub struct Rollout {
    /// Frame index of the first predicted frame.
    pub first_frame: usize,
    /// `means[step][keypoint]`: the predicted position (normalised keypoint coordinates, x right, y
    /// down).
    pub means: Vec<Vec<[f32; 2]>>,
    /// `cholesky[step][keypoint]`: the Cholesky factor `(log l11, log l22, l21)` of the position's
    /// covariance, in units of `1 / ACCELERATION_SCALE`.
    pub cholesky: Vec<Vec<[f32; 3]>>,
    /// `spread[step][keypoint]`: the covariance `[c11, c12, c22]` (normalised units squared)
    /// of [`SPREAD_SAMPLES`] futures drawn from the model: the uncertainty of the whole
    /// rollout up to that step, where `cholesky` is one step's given the steps before.
    #[serde(skip)]
    pub spread: Vec<Vec<[f32; 3]>>,
}

/// Futures drawn to measure a rollout's spread.
pub const SPREAD_SAMPLES: usize = 64;

/// Rolls `model`'s dynamics out for `steps` frames after the history
/// `history_start..history_start + H` of `track`, under `graph`. Actions come from the track
/// (zero beyond its end).
pub fn rollout_track(
    model: &CausalModel,
    track: &super::tracks::Track,
    history_start: usize,
    steps: usize,
    graph: &PairGraph,
    device: &Device,
) -> Result<Rollout> {
    let h = model.dynamics.config.history;
    let n = track.num_nodes();
    if history_start + h > track.num_frames() {
        return Err(Error::invalid(format!(
            "the history {}..{} lies beyond the {} frames",
            history_start,
            history_start + h,
            track.num_frames()
        )));
    }
    if graph.types.len() != n * (n - 1) / 2 {
        return Err(Error::invalid(format!(
            "a graph of {} pairs does not fit {n} keypoints",
            graph.types.len()
        )));
    }
    let topology = Topology::new(n, device)?;
    let (hist, _) = track.window(history_start, h, device)?;
    let actions: Vec<Vec<[f32; 2]>> = (history_start..history_start + h + steps - 1)
        .map(|t| {
            track
                .actions
                .get(t)
                .cloned()
                .unwrap_or_else(|| vec![[0.0; 2]; n])
        })
        .collect();
    let actions = super::tracks::frames_tensor(&actions, device)?;
    let edge_graph = graph.to_edge_graph(model.config.prior.len(), device)?;
    let preds = model
        .dynamics
        .rollout(&topology, &hist, &actions, &edge_graph, steps)?;
    let mut means = Vec::with_capacity(steps);
    let mut cholesky = Vec::with_capacity(steps);
    for p in preds {
        let m: Vec<Vec<f32>> = p.mean.squeeze(0)?.to_vec2()?;
        let c: Vec<Vec<f32>> = p.cholesky.squeeze(0)?.to_vec2()?;
        means.push(m.into_iter().map(|v| [v[0], v[1]]).collect());
        cholesky.push(c.into_iter().map(|v| [v[0], v[1], v[2]]).collect());
    }
    let spread = model.dynamics.sampled_spread(
        &topology,
        &hist,
        &actions,
        &edge_graph,
        steps,
        SPREAD_SAMPLES,
        0,
    )?;
    Ok(Rollout {
        first_frame: history_start + h,
        means,
        cholesky,
        spread,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::dynamics::{gaussian_nll, Prediction};
    use crate::model::graph::seeded_linear_init;
    use crate::model::refine::ParamRange;
    use candle_core::IndexOp;
    use candle_nn::VarMap;

    /// The full model of `config`, its linear layers seeded with `seed`.
    fn seeded_model(config: CausalConfig, seed: u64) -> CausalModel {
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &Device::Cpu);
        let model = CausalModel::new(config, Variant::Full, vb).unwrap();
        seeded_linear_init(&varmap, seed).unwrap();
        model
    }

    fn tiny() -> CausalConfig {
        let mut c = CausalConfig::ball();
        c.inference.hidden = 8;
        c.dynamics.hidden = 8;
        c.dynamics.history = 3;
        c
    }

    #[test]
    fn one_set_of_weights_runs_on_every_graph_size() {
        let dev = Device::Cpu;
        let model = seeded_model(tiny(), 1);
        let need = model.min_observed_frames();
        // Two differencing frames (velocity, acceleration), then two windows of 5.
        assert_eq!(need, 11);
        let mut rng = rand::rng();
        for n in [2usize, 3, 6] {
            let topo = Topology::new(n, &dev).unwrap();
            for t in [need, 37] {
                let kp = Tensor::randn(0f32, 0.3, (2, t, n, 2), &dev).unwrap();
                let act = Tensor::zeros((2, t, n, 2), DType::F32, &dev).unwrap();
                let post = model.posterior(&topo, &kp, &act).unwrap();
                assert_eq!(post.logits.dims(), &[2, n * (n - 1) / 2, 3]);
                assert_eq!(post.param.dims(), &[2, n * (n - 1) / 2, 1]);
                let graph = model.hard_graph(&post, &mut rng).unwrap();
                let hist = kp.narrow(1, 0, 3).unwrap();
                let acts = act.narrow(1, 0, 3 + 4).unwrap();
                let preds = model
                    .dynamics
                    .rollout(&topo, &hist, &acts, &graph, 5)
                    .unwrap();
                assert_eq!(preds.len(), 5);
                assert_eq!(preds[4].mean.dims(), &[2, n, 2]);
                assert_eq!(preds[4].cholesky.dims(), &[2, n, 3]);
            }
        }
        // Too few frames is an error that says how many are needed.
        let topo = Topology::new(3, &dev).unwrap();
        let kp = Tensor::zeros((1, need - 1, 3, 2), DType::F32, &dev).unwrap();
        let err = model.posterior(&topo, &kp, &kp).unwrap_err().to_string();
        assert!(err.contains(&format!("at least {need}")), "{err}");
    }

    #[test]
    fn the_sampled_spread_starts_at_one_steps_noise_and_grows() {
        let dev = Device::Cpu;
        let model = seeded_model(tiny(), 3);
        let n = 3;
        let topo = Topology::new(n, &dev).unwrap();
        // Positions spread over the frame, moving a few hundredths of a unit per frame like
        // the balls do (a rollout moves a keypoint at most `MAX_STEP` per frame).
        let base = Tensor::randn(0f32, 0.3, (1, 1, n, 2), &dev).unwrap();
        let vel = Tensor::randn(0f32, 0.03, (1, 1, n, 2), &dev).unwrap();
        let hist = Tensor::cat(
            &[
                &base,
                &(&base + &vel).unwrap(),
                &(&base + (&vel * 2.0).unwrap()).unwrap(),
            ],
            1,
        )
        .unwrap();
        let acts = Tensor::zeros((1, 3 + 9, n, 2), DType::F32, &dev).unwrap();
        let graph = PairGraph {
            types: vec![1, 0, 2],
            params: vec![0.0; 3],
        }
        .to_edge_graph(3, &dev)
        .unwrap();
        let first = model
            .dynamics
            .step(&topo, &hist, &acts.narrow(1, 0, 3).unwrap(), &graph);
        let chol: Vec<Vec<f32>> = first
            .unwrap()
            .cholesky
            .squeeze(0)
            .unwrap()
            .to_vec2()
            .unwrap();
        let spread = |seed| {
            model
                .dynamics
                .sampled_spread(&topo, &hist, &acts, &graph, 10, 2000, seed)
                .unwrap()
        };
        let s = spread(0);
        assert_eq!(s.len(), 10);
        // Step 1: the predicted Gaussian itself (2000 draws: within 10% of its variance).
        for (k, c) in chol.iter().enumerate() {
            let var_x = (c[0].exp() / crate::model::features::ACCELERATION_SCALE as f32).powi(2);
            assert!(
                (s[0][k][0] / var_x - 1.0).abs() < 0.1,
                "{k}: {} vs {var_x}",
                s[0][k][0]
            );
        }
        // Fed back through the dynamics, the uncertainty grows.
        for k in 0..n {
            assert!(
                s[9][k][0] > 4.0 * s[0][k][0],
                "{k}: {:?}",
                s.iter().map(|r| r[k][0]).collect::<Vec<_>>()
            );
        }
        // Seeded: the same draws give the same spread.
        assert_eq!(s, spread(0));
    }

    #[test]
    fn the_likelihood_is_the_gaussian_one() {
        let dev = Device::Cpu;
        // Unit covariance: nll = |e|^2 / 2 with e in units of 1 / ACCELERATION_SCALE.
        let s = crate::model::features::ACCELERATION_SCALE as f32;
        let mean = Tensor::new(&[[[0f32, 0.0]]], &dev).unwrap();
        let p = Prediction {
            mean: mean.clone(),
            cholesky: Tensor::new(&[[[0f32, 0.0, 0.0]]], &dev).unwrap(),
        };
        let truth = Tensor::new(&[[[3.0 / s, 4.0 / s]]], &dev).unwrap();
        let v: f32 = gaussian_nll(&p, &truth)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()[0];
        assert!((v - 12.5).abs() < 1e-4, "{v}");
        // L = [[2, 0], [1, 1]]: z1 = 3/2, z2 = (4 - 1.5) / 1 = 2.5; nll = (2.25 + 6.25)/2 + ln 2.
        let p = Prediction {
            mean,
            cholesky: Tensor::new(&[[[2f32.ln(), 0.0, 1.0]]], &dev).unwrap(),
        };
        let v: f32 = gaussian_nll(&p, &truth)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap()[0];
        assert!((v - (4.25 + 2f32.ln())).abs() < 1e-4, "{v}");
    }

    #[test]
    fn without_the_edge_parameter_the_dynamics_ignores_it() {
        let dev = Device::Cpu;
        for edge_param in [true, false] {
            let mut cfg = tiny();
            cfg.dynamics.edge_param = edge_param;
            let model = seeded_model(cfg, 2);
            let topo = Topology::new(3, &dev).unwrap();
            let hist = Tensor::randn(0f32, 0.3, (1, 3, 3, 2), &dev).unwrap();
            let acts = Tensor::zeros((1, 3, 3, 2), DType::F32, &dev).unwrap();
            let mean = |param: f32| {
                let g = PairGraph {
                    types: vec![1, 2, 1],
                    params: vec![param; 3],
                }
                .to_edge_graph(3, &dev)
                .unwrap();
                let p = model.dynamics.step(&topo, &hist, &acts, &g).unwrap();
                p.mean.flatten_all().unwrap().to_vec1::<f32>().unwrap()
            };
            assert_eq!(mean(0.1) == mean(2.0), !edge_param);
        }
    }

    /// Central forces: changing a pair's parameter changes only that pair's force, which is
    /// equal and opposite on its two keypoints and along the line between them; a pair of
    /// type 0 ignores its parameter; the parameter stays inside its range.
    #[test]
    fn central_forces_are_equal_opposite_and_along_the_pair() {
        let dev = Device::Cpu;
        let mut cfg = tiny();
        cfg.dynamics.relations = RelationForm::Central;
        cfg.inference.param_offset = Some(0.5);
        let model = seeded_model(cfg, 4);
        let topo = Topology::new(3, &dev).unwrap();
        let hist = Tensor::randn(0f32, 0.3, (1, 3, 3, 2), &dev).unwrap();
        let acts = Tensor::randn(0f32, 300.0, (1, 3, 3, 2), &dev).unwrap();
        let mean = |types: Vec<usize>, params: Vec<f32>| {
            let g = PairGraph { types, params }.to_edge_graph(3, &dev).unwrap();
            let p = model.dynamics.step(&topo, &hist, &acts, &g).unwrap();
            p.mean.squeeze(0).unwrap().to_vec2::<f32>().unwrap()
        };
        // Pair 0 is (1, 0); node 2 takes part only in pairs of type 0.
        let a = mean(vec![2, 0, 0], vec![0.2, 0.5, 0.5]);
        let b = mean(vec![2, 0, 0], vec![1.1, 0.5, 0.5]);
        let diff: Vec<[f32; 2]> = (0..3)
            .map(|i| [b[i][0] - a[i][0], b[i][1] - a[i][1]])
            .collect();
        assert!(diff[0][0].abs() + diff[0][1].abs() > 1e-6, "{diff:?}");
        for c in 0..2 {
            assert!((diff[0][c] + diff[1][c]).abs() < 1e-6, "{diff:?}");
            assert_eq!(diff[2][c], 0.0);
        }
        let last: Vec<Vec<f32>> = hist.i((0, 2)).unwrap().to_vec2().unwrap();
        let (dx, dy) = (last[1][0] - last[0][0], last[1][1] - last[0][1]);
        let sine =
            (diff[0][0] * dy - diff[0][1] * dx) / (diff[0][0].hypot(diff[0][1]) * dx.hypot(dy));
        assert!(
            sine.abs() < 1e-3,
            "the force is not along the pair: sine {sine}"
        );
        // Type 0 ignores the parameter.
        assert_eq!(
            mean(vec![0, 1, 2], vec![0.2, 0.5, 0.5]),
            mean(vec![0, 1, 2], vec![1.9, 0.5, 0.5])
        );
        // The inferred parameter lies within the offset of the pair's mean distance.
        let kp = Tensor::randn(0f32, 0.5, (2, 20, 3, 2), &dev).unwrap();
        let post = model
            .posterior(&topo, &kp, &kp.zeros_like().unwrap())
            .unwrap();
        let params: Vec<Vec<Vec<f32>>> = post.param.to_vec3().unwrap();
        for (b, episode_params) in params.iter().enumerate() {
            let episode: Vec<Vec<Vec<f32>>> = kp.i(b).unwrap().to_vec3().unwrap();
            for (p, (i, j)) in [(1, 0), (2, 0), (2, 1)].into_iter().enumerate() {
                let mean: f32 = episode
                    .iter()
                    .map(|f| (f[i][0] - f[j][0]).hypot(f[i][1] - f[j][1]))
                    .sum::<f32>()
                    / episode.len() as f32;
                let offset = episode_params[p][0] - mean;
                assert!(offset.abs() < 0.5, "{offset}");
            }
        }
    }

    #[test]
    fn configs_that_cannot_work_are_refused() {
        let mut c = tiny();
        c.prior = vec![0.5, 0.5];
        assert!(c.validate().unwrap_err().contains("edge types disagree"));
        let mut c = tiny();
        c.prior = vec![0.5, 0.3, 0.3];
        assert!(c.validate().unwrap_err().contains("sum to 1"));
        let mut c = tiny();
        c.refine = Some(RefineConfig {
            bias: vec![0.0, 1.0],
            ..RefineConfig::default()
        });
        assert!(c.validate().unwrap_err().contains("type offsets"));
        if let Some(r) = c.refine.as_mut() {
            r.bias.push(-1.0);
        }
        assert!(c.validate().is_ok());
        for bad in [vec![0], vec![3]] {
            if let Some(r) = c.refine.as_mut() {
                r.searched_types = bad;
            }
            assert!(c.validate().unwrap_err().contains("searched types"));
        }
        if let Some(r) = c.refine.as_mut() {
            r.searched_types = vec![2];
        }
        for (edge_type, min, max, says) in [
            (3, 0.1, 1.0, "edge type 3"),
            (0, 0.1, 1.0, "parameter ranges"),
            (2, 1.0, 0.5, "parameter ranges"),
            (2, f64::NAN, 0.5, "parameter ranges"),
        ] {
            if let Some(r) = c.refine.as_mut() {
                r.param_ranges = vec![ParamRange {
                    edge_type,
                    min,
                    max,
                }];
            }
            let err = c.validate().unwrap_err();
            assert!(err.contains(says), "{err}");
        }
    }

    /// With a parameter search the refinement keeps the parameters of pairs without a
    /// relation, moves the others to the grid's best (within its reach, positive), and its
    /// reported probabilities still choose each pair's type under the parameters found.
    #[test]
    fn the_parameter_search_moves_only_related_pairs_and_within_reach() {
        let dev = Device::Cpu;
        let track = circling_track(4, 30);
        let mut config = tiny();
        config.refine = Some(RefineConfig {
            rollout: 3,
            sweeps: 4,
            stride: 2,
            smoothing: 0,
            ..RefineConfig::default()
        });
        let plain = seeded_model(config.clone(), 3);
        let before = infer_graphs(&plain, &[&track], 0, 30, &dev)
            .unwrap()
            .remove(0);
        if let Some(r) = config.refine.as_mut() {
            r.param_search = 2;
        }
        let searching = seeded_model(config, 3);
        let proposal = infer_graphs(&searching, &[&track], 0, 30, &dev);
        let searched = proposal.unwrap().remove(0);
        let mut moved = 0;
        for p in 0..searched.types.len() {
            let (a, b) = (before.params[p], searched.params[p]);
            if searched.types[p] == 0 {
                assert_eq!(a, b, "pair {p} has no relation");
            } else {
                // Two steps of 0.1 and three of 0.025 at most.
                assert!((a - b).abs() <= 0.2 + 0.075 + 1e-5 && b > 0.0, "{a} -> {b}");
                moved += (a != b) as usize;
            }
            let best = searched.probs[p]
                .iter()
                .enumerate()
                .max_by(|x, y| x.1.total_cmp(y.1))
                .unwrap()
                .0;
            assert_eq!(best, searched.types[p]);
        }
        assert!(
            moved > 0 || searched.types.iter().all(|&t| t == 0),
            "{searched:?}"
        );
        // Restricted to type 2, the pairs of type 1 keep their parameters.
        let mut config = tiny();
        config.refine = Some(RefineConfig {
            rollout: 3,
            sweeps: 4,
            stride: 2,
            smoothing: 0,
            param_search: 2,
            searched_types: vec![2],
            ..RefineConfig::default()
        });
        let only = infer_graphs(&seeded_model(config.clone(), 3), &[&track], 0, 30, &dev)
            .unwrap()
            .remove(0);
        for p in 0..only.types.len() {
            if only.types[p] != 2 {
                assert_eq!(only.params[p], before.params[p], "pair {p}");
            }
        }
        // With a range for type 2 around its searched values' lower end, every pair kept as
        // type 2 reports a parameter inside it, and the other pairs keep theirs.
        let of_two: Vec<f32> = (0..only.types.len())
            .filter(|&p| only.types[p] == 2)
            .map(|p| only.params[p])
            .collect();
        let (lo, hi) = of_two
            .iter()
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), &v| {
                (a.min(v), b.max(v))
            });
        let max = if of_two.is_empty() {
            0.3
        } else {
            lo + 0.5 * (hi - lo)
        };
        if let Some(r) = config.refine.as_mut() {
            r.param_ranges = vec![ParamRange {
                edge_type: 2,
                min: 0.01,
                max: max as f64,
            }];
        }
        config.validate().unwrap();
        let ranged = infer_graphs(&seeded_model(config, 3), &[&track], 0, 30, &dev)
            .unwrap()
            .remove(0);
        for p in 0..ranged.types.len() {
            match ranged.types[p] {
                2 => assert!(
                    (0.01..=max).contains(&ranged.params[p]),
                    "pair {p}: {} outside 0.01..={max}",
                    ranged.params[p]
                ),
                _ => assert_eq!(ranged.params[p], before.params[p], "pair {p}"),
            }
        }
    }

    /// The likelihood averaged over a range of one length is the likelihood at that length:
    /// with the range closed to one value, scoring over a grid gives the graph, parameters
    /// and scores of scoring at it. Over a real range, every pair ends as a type it scores
    /// best as and a searched relation's parameter inside its range.
    #[test]
    fn the_marginal_over_a_single_length_is_the_likelihood_at_it() {
        let dev = Device::Cpu;
        let track = circling_track(4, 30);
        let refined = |marginal: usize, min: f64, max: f64| {
            let mut config = tiny();
            config.refine = Some(RefineConfig {
                rollout: 3,
                sweeps: 4,
                stride: 2,
                smoothing: 0,
                temperature: 2.0,
                param_search: 2,
                searched_types: vec![2],
                param_ranges: vec![ParamRange {
                    edge_type: 2,
                    min,
                    max,
                }],
                marginal,
                ..RefineConfig::default()
            });
            config.validate().unwrap();
            infer_graphs(&seeded_model(config, 3), &[&track], 0, 30, &dev)
                .unwrap()
                .remove(0)
        };
        let point = refined(0, 0.4, 0.4);
        let averaged = refined(5, 0.4, 0.4);
        assert_eq!(point.types, averaged.types);
        assert_eq!(point.params, averaged.params);
        assert_eq!(point.evidence, averaged.evidence);
        let wide = refined(6, 0.1, 1.0);
        let evidence = wide.evidence.as_ref().unwrap();
        for p in 0..wide.types.len() {
            let scores = &evidence.scores[p];
            let t = wide.types[p];
            let best = wide.probs[p]
                .iter()
                .enumerate()
                .max_by(|x, y| x.1.total_cmp(y.1))
                .unwrap()
                .0;
            assert_eq!(best, t, "pair {p}: {scores:?}");
            if t == 2 {
                assert!((0.1..=1.0).contains(&wide.params[p]), "{}", wide.params[p]);
            }
        }
        // A marginal needs a parameter search to report a parameter from.
        let mut config = tiny();
        config.refine = Some(RefineConfig {
            marginal: 4,
            ..RefineConfig::default()
        });
        assert!(config.validate().is_err());
    }

    /// A track of `n` keypoints on circles of different speeds, `frames` long (no simulator:
    /// the model layer never imports one).
    fn circling_track(n: usize, frames: usize) -> crate::model::tracks::Track {
        let keypoints = (0..frames)
            .map(|t| {
                (0..n)
                    .map(|k| {
                        let a = 0.05 * (k + 1) as f32 * t as f32 + k as f32;
                        let c = -0.6 + 0.4 * k as f32;
                        [c + 0.2 * a.cos(), 0.3 * a.sin()]
                    })
                    .collect()
            })
            .collect();
        crate::model::tracks::Track::from_keypoints("circles".into(), keypoints)
    }

    /// The refined graph is a coordinate-wise optimum of its score: every pair's reported
    /// probabilities are a distribution whose most likely type is the pair's type, and a
    /// second refinement from it changes nothing. Without settings the proposal comes back.
    #[test]
    fn refinement_ends_where_no_single_pair_can_improve() {
        let dev = Device::Cpu;
        let track = circling_track(4, 30);
        let mut plain_config = tiny();
        plain_config.refine = None;
        let plain = seeded_model(plain_config.clone(), 3);
        let proposal = infer_graphs(&plain, &[&track], 0, 30, &dev)
            .unwrap()
            .remove(0);
        let mut refining_config = plain_config;
        refining_config.refine = Some(RefineConfig {
            rollout: 3,
            sweeps: 10,
            stride: 2,
            smoothing: 0,
            ..RefineConfig::default()
        });
        let refining = seeded_model(refining_config, 3);
        // Same seed, same weights: the refining model proposes the same graph.
        let refined = infer_graphs(&refining, &[&track], 0, 30, &dev)
            .unwrap()
            .remove(0);
        assert_eq!(refined.params, proposal.params);
        assert_ne!(refined.probs, proposal.probs);
        for (probs, &t) in refined.probs.iter().zip(&refined.types) {
            let sum: f32 = probs.iter().sum();
            assert!((sum - 1.0).abs() < 1e-4, "{probs:?}");
            let best = probs
                .iter()
                .enumerate()
                .max_by(|a, b| a.1.total_cmp(b.1))
                .unwrap()
                .0;
            assert_eq!(best, t, "{probs:?}");
        }
        let again = refining
            .refine(&track, 0..30, refined.clone(), &dev)
            .unwrap();
        assert_eq!(again.types, refined.types);
        let untouched = plain.refine(&track, 0..30, proposal.clone(), &dev).unwrap();
        assert_eq!(untouched.types, proposal.types);
        assert_eq!(untouched.probs, proposal.probs);
        // Too few frames for one step after the history: unchanged.
        let short = refining
            .refine(&track, 0..2, proposal.clone(), &dev)
            .unwrap();
        assert_eq!(short.probs, proposal.probs);
    }
}
