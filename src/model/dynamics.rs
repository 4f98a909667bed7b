//! The dynamics module: from a history window of keypoints (and actions) and a causal graph to
//! the next keypoint positions, each with a 2-D Gaussian (mean and Cholesky factor of its
//! covariance) as in the reference; rollouts feed the predicted means back in.
//!
//! Two forms of relation, both with one relation encoder per edge type (type 0, "no
//! relation", sends nothing), chosen by [`RelationForm`]:
//! - `message`: an interaction network propagates learned message vectors into node
//!   embeddings; a decoder predicts each node's change of velocity (in units of
//!   [`ACCELERATION_SCALE`]) and the covariance factor of the error;
//! - `central`: each relation encoder gives the magnitude of a force along the line between
//!   the two keypoints, equal and opposite on its two ends, from the stretch `d - L` against
//!   the edge parameter `L`; a node decoder adds what acts on one keypoint alone (actions,
//!   the boundary) and gives the covariance.

use candle_core::{IndexOp, Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::dynamics_fused::{FusedCentral, FusedPass, FusedRollout, Inputs};
use super::features::{edge_features, lengths, ACCELERATION_SCALE, ACTION_SCALE, VELOCITY_SCALE};
use super::graph::{EdgeTypes, GraphBlock, GraphBlockConfig, Mlp, Topology};

/// Log standard deviations are squashed into `[LOG_STD_RANGE.0, LOG_STD_RANGE.1]` (in units
/// of `1 / ACCELERATION_SCALE`), which keeps the likelihood finite. The upper bound matters:
/// with room for a large variance, early diverging rollouts make "predict huge uncertainty"
/// a trap where the mean gets no gradient (measured: the loss stalled at the bound).
pub const LOG_STD_RANGE: (f64, f64) = (-4.0, 3.0);

/// A rollout's predicted positions are held within `[-POSITION_LIMIT, POSITION_LIMIT]`
/// (normalised units; the frame spans [-1, 1] and the Multi-Body walls hold the balls near
/// ±0.9), and each step moves a keypoint at most [`MAX_STEP`] per axis. A history frame that
/// is wrong (a ball leaving the picture, its keypoint found elsewhere for a few frames) hands
/// the force laws a velocity and a stretch far outside anything they were trained on, and a
/// rollout can then diverge to infinity within a few steps (measured: NaN errors by step 10
/// on one held-out episode of 50); held in bounds, it stays the poor but finite prediction
/// of one keypoint.
pub const POSITION_LIMIT: f64 = 3.0;

/// The most a keypoint moves per frame and axis in a rollout: the fastest ball of the 380
/// training episodes moves 0.151 units per frame along an axis (the 99.9th percentile of
/// all steps 0.111), so this bound never binds on motion the model has seen.
pub const MAX_STEP: f64 = 0.25;

/// `mean` held within [`MAX_STEP`] of `last` per axis and within [`POSITION_LIMIT`].
fn bounded(last: &Tensor, mean: &Tensor) -> Result<Tensor> {
    (last + (mean - last)?.clamp(-MAX_STEP, MAX_STEP)?)?.clamp(-POSITION_LIMIT, POSITION_LIMIT)
}

/// How an edge acts on its two keypoints.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum RelationForm {
    /// Interaction network: learned message vectors, propagated `steps` times.
    #[default]
    Message,
    /// Central forces: per edge type, a restoring force along the line between the two
    /// keypoints, the stretch `d - L` times a learned non-negative stiffness of the
    /// stretch's size, the radial relative velocity and the centripetal term (never `d` or
    /// `L` alone). Why: with a free message, one edge type plus the
    /// continuous parameter can imitate every relation (measured: one type took every pair,
    /// edge accuracy at chance). A force of `d - L` cannot imitate "no relation" (for a
    /// moving pair `d - L` is not constant) and one law cannot be both a spring's linear
    /// pull and a rod's stiff, dead-zoned one, so the edge types have to carry the relation.
    Central,
}

/// The stretch `d - L` (keypoint units) enters the force encoders multiplied by this: a
/// rod's slack of 5 world units is about 0.06 keypoint units.
const STRETCH_SCALE: f64 = 10.0;

/// Sizes of the dynamics module.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DynamicsConfig {
    /// Width of the hidden layers.
    pub hidden: usize,
    /// Edge types (type 0 sends no message).
    pub edge_types: usize,
    /// History frames per prediction.
    pub history: usize,
    /// Propagation steps.
    pub steps: usize,
    /// Whether the edge parameter reaches the relation encoders. Off is an ablation: the
    /// continuous parameter can otherwise carry what the edge types should.
    #[serde(default = "default_true")]
    pub edge_param: bool,
    /// Upper bound of the predicted log standard deviation (units of
    /// `1 / ACCELERATION_SCALE`). A low bound keeps the likelihood from explaining
    /// interactions away as noise: the mean must then model them, which is what makes the
    /// edge types matter (NRI trains with a small fixed variance for the same reason).
    #[serde(default = "default_log_std_max")]
    pub log_std_max: f64,
    /// How edges act (older checkpoints: `message`).
    #[serde(default)]
    pub relations: RelationForm,
    /// Central form: whether the force laws also see which side of the length parameter the
    /// pair is on (the signed stretch, and the radial velocity signed away from the length).
    /// Why: a rod acts only at the ends of its band and only on a pair moving outward there
    /// (a pair at its longest, separating, is pulled back; one at its longest, closing, is
    /// left alone), which a law of the stretch's size and the radial velocity cannot tell
    /// apart, so it could only learn the average of the two. Off in older checkpoints.
    #[serde(default, skip_serializing_if = "is_false")]
    pub sided_law: bool,
    /// Central form: correction passes after the forces (0 in older checkpoints). Each pass
    /// moves the keypoints to where the forces so far take them and adds, per edge type, a
    /// learned law of the stretch *there*, scaled by a gate that starts at 0 (so a pass added to
    /// trained weights changes nothing until it is trained). Why: a ball held by several
    /// rods is moved by all of them at once, and the sum of what each rod alone would do
    /// overshoots or falls short; the forces of one pass, each from the pair's own state,
    /// cannot see that, a pass on the moved positions can (a Jacobi step of a constraint
    /// solver).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub passes: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

fn is_false(v: &bool) -> bool {
    !*v
}

fn default_true() -> bool {
    true
}

fn default_log_std_max() -> f64 {
    LOG_STD_RANGE.1
}

/// A graph over the unordered pairs: type weights (one-hot or soft) and the edge parameter.
#[derive(Debug, Clone)]
pub struct EdgeGraph {
    /// `[B, P, K]`.
    pub weights: Tensor,
    /// `[B, P, 1]`.
    pub param: Tensor,
}

/// One predicted step: Gaussian per keypoint.
#[derive(Debug, Clone)]
pub struct Prediction {
    /// `[B, N, 2]` predicted positions.
    pub mean: Tensor,
    /// `[B, N, 3]` Cholesky factor `(log l11, log l22, l21)` of the covariance, in units of
    /// `1 / ACCELERATION_SCALE`.
    pub cholesky: Tensor,
}

/// The dynamics module.
#[derive(Debug, Clone)]
pub struct DynamicsModule {
    /// Sizes and relation form.
    pub config: DynamicsConfig,
    body: Body,
}

/// The learned parts of each [`RelationForm`].
#[derive(Debug, Clone)]
enum Body {
    Message {
        graph: GraphBlock,
        decoder: Mlp,
    },
    Central {
        /// Per node: keypoint state and actions to its own change of velocity and the
        /// covariance factor. It never sees the graph (given the edge types it took part in,
        /// it learned their typical effect and made the forces matter less).
        node_decoder: Mlp,
        /// Per active edge type (1..K): edge features to a force magnitude.
        force_encoders: Vec<Mlp>,
        /// [`DynamicsConfig::passes`], in order.
        corrections: Vec<CorrectionPass>,
    },
}

/// One correction pass of the central form: per active edge type a law like the force
/// encoders' and its gate.
#[derive(Debug, Clone)]
struct CorrectionPass {
    /// Types `1..K`.
    encoders: Vec<Mlp>,
    /// `[K - 1]`, zero at initialisation.
    gate: Tensor,
}

/// Per-edge input of the message form: relative position, distance, relative velocity,
/// edge parameter.
const EDGE_IN: usize = 6;
/// Per-edge input of the central form: stretch, radial relative velocity, centripetal term.
const CENTRAL_IN: usize = 3;
/// With [`DynamicsConfig::sided_law`]: plus the signed stretch and the radial velocity signed
/// away from the length parameter.
const CENTRAL_SIDED_IN: usize = 5;

impl DynamicsModule {
    /// Builds the networks of `config.relations` under `vb` (message form: `graph.*`, `decoder.*`;
    /// central form: `node_decoder.*`, `force_encoder.K.*`); `vb` either holds the weights or backs
    /// a `VarMap`.
    pub fn new(config: DynamicsConfig, vb: VarBuilder) -> Result<Self> {
        let h = config.hidden;
        let node_in = 2 + 2 * (config.history - 1) + 2 * config.history;
        let body = match config.relations {
            RelationForm::Message => Body::Message {
                graph: GraphBlock::new(
                    GraphBlockConfig {
                        node_in,
                        edge_in: EDGE_IN,
                        hidden: h,
                        edge_types: config.edge_types,
                        steps: config.steps,
                    },
                    vb.pp("graph"),
                )?,
                decoder: Mlp::new(&[h, h, 5], vb.pp("decoder"))?,
            },
            RelationForm::Central => {
                let input = if config.sided_law {
                    CENTRAL_SIDED_IN
                } else {
                    CENTRAL_IN
                };
                let laws = |vb: &VarBuilder| -> Result<Vec<Mlp>> {
                    (1..config.edge_types)
                        .map(|k| Mlp::new(&[input, h, h, 1], vb.pp(format!("force_encoder.{k}"))))
                        .collect()
                };
                Body::Central {
                    node_decoder: Mlp::new(&[node_in, h, h, 5], vb.pp("node_decoder"))?,
                    force_encoders: laws(&vb)?,
                    corrections: (0..config.passes)
                        .map(|p| {
                            let vb = vb.pp(format!("correction.{p}"));
                            Ok(CorrectionPass {
                                encoders: laws(&vb)?,
                                gate: vb.get_with_hints(
                                    config.edge_types - 1,
                                    "gate",
                                    candle_nn::Init::Const(0.0),
                                )?,
                            })
                        })
                        .collect::<Result<_>>()?,
                }
            }
        };
        Ok(DynamicsModule { config, body })
    }

    /// The next step from `history` `[B, H, N, 2]` and the actions of those frames
    /// `[B, H, N, 2]` (raw forces).
    pub fn step(
        &self,
        topology: &Topology,
        history: &Tensor,
        actions: &Tensor,
        graph: &EdgeGraph,
    ) -> Result<Prediction> {
        let (b, hlen, n, _) = history.dims4()?;
        if hlen != self.config.history {
            candle_core::bail!(
                "the dynamics module needs {} history frames, got {hlen}",
                self.config.history
            );
        }
        let last = history.i((.., hlen - 1))?;
        let vel = ((history.narrow(1, 1, hlen - 1)? - history.narrow(1, 0, hlen - 1)?)?
            * VELOCITY_SCALE)?;
        let last_vel = vel.i((.., hlen - 2))?;
        let vel_flat = vel.permute((0, 2, 1, 3))?.reshape((b, n, 2 * (hlen - 1)))?;
        let act_flat = (actions.permute((0, 2, 1, 3))?.reshape((b, n, 2 * hlen))? / ACTION_SCALE)?;
        let nodes = Tensor::cat(&[&last, &vel_flat, &act_flat], D::Minus1)?;
        let param = if self.config.edge_param {
            topology.from_pairs(&graph.param)?
        } else {
            topology.from_pairs(&graph.param.zeros_like()?)?
        };
        let weights = topology.from_pairs(&graph.weights)?;
        let velocity = (&last_vel / VELOCITY_SCALE)?;
        let out = match &self.body {
            Body::Message {
                graph: block,
                decoder,
            } => {
                let edges = Tensor::cat(
                    &[&edge_features(topology, &last, &last_vel)?, &param],
                    D::Minus1,
                )?;
                let (h, _) = block.forward(
                    topology,
                    &nodes,
                    &edges,
                    &EdgeTypes::Weighted {
                        weights: &weights,
                        silent_first: true,
                    },
                )?;
                decoder.forward(&h)?
            }
            Body::Central {
                node_decoder,
                force_encoders,
                corrections,
            } => {
                let own = node_decoder.forward(&nodes)?;
                // The forces of `laws` at positions `pos` moving by `vel`: per pair a restoring
                // force, the stretch times a non-negative stiffness that may depend on the
                // stretch's size and the motion (so that at the rest length nothing acts),
                // times the pass's gate per type.
                let forces = |laws: &[Mlp], gate: Option<&Tensor>, pos: &Tensor, vel: &Tensor| {
                    let (stretch, law_in, unit) =
                        central_features(topology, pos, vel, &param, self.config.sided_law)?;
                    let mut magnitude: Option<Tensor> = None;
                    for (i, encoder) in laws.iter().enumerate() {
                        let mut stiffness = softplus(&encoder.forward(&law_in)?)?;
                        if let Some(gate) = gate {
                            stiffness = stiffness.broadcast_mul(&gate.narrow(0, i, 1)?)?;
                        }
                        let term = (stiffness * &stretch)?.broadcast_mul(&weights.narrow(
                            D::Minus1,
                            i + 1,
                            1,
                        )?)?;
                        magnitude = Some(match magnitude {
                            Some(m) => (m + term)?,
                            None => term,
                        });
                    }
                    let magnitude = magnitude.expect("at least two edge types");
                    topology.sum_at_receivers(&unit.broadcast_mul(&magnitude)?)
                };
                let mut accel = (own.narrow(D::Minus1, 0, 2)?
                    + forces(force_encoders, None, &last, &velocity)?)?;
                for pass in corrections {
                    let moved = (&velocity + (&accel / ACCELERATION_SCALE)?)?;
                    let at = (&last + &moved)?;
                    accel = (accel + forces(&pass.encoders, Some(&pass.gate), &at, &moved)?)?;
                }
                Tensor::cat(&[&accel, &own.narrow(D::Minus1, 2, 3)?], D::Minus1)?
            }
        };
        let accel = (out.narrow(D::Minus1, 0, 2)? / ACCELERATION_SCALE)?;
        let mean = ((&last + velocity)? + accel)?;
        let (lo, hi) = (LOG_STD_RANGE.0, self.config.log_std_max);
        let half = (hi - lo) / 2.0;
        let log_diag = (((out.narrow(D::Minus1, 2, 2)? / half)?.tanh()? * half)? + (lo + half))?;
        let cholesky = Tensor::cat(&[&log_diag, &out.narrow(D::Minus1, 4, 1)?], D::Minus1)?;
        Ok(Prediction { mean, cholesky })
    }

    /// Autoregressive rollout of `steps` steps after `history` `[B, H, N, 2]`; `actions`
    /// `[B, H + steps - 1, N, 2]` covers the history frames and every predicted frame but the
    /// last (the action of frame `t` is known when frame `t + 1` is predicted). The means
    /// are held in bounds ([`POSITION_LIMIT`], [`MAX_STEP`]).
    pub fn rollout(
        &self,
        topology: &Topology,
        history: &Tensor,
        actions: &Tensor,
        graph: &EdgeGraph,
        steps: usize,
    ) -> Result<Vec<Prediction>> {
        // Inference on the CPU: the fused path (same arithmetic, no gradients).
        if let Some(fused) = self.fused(history)? {
            return fused_rollout(&fused, topology, history, actions, graph, steps);
        }
        self.candle_rollout(topology, history, actions, graph, steps, true)
    }

    /// [`DynamicsModule::rollout`] without the bounds, for training: every prediction gets
    /// its gradient, however far off it is.
    pub fn training_rollout(
        &self,
        topology: &Topology,
        history: &Tensor,
        actions: &Tensor,
        graph: &EdgeGraph,
        steps: usize,
    ) -> Result<Vec<Prediction>> {
        self.candle_rollout(topology, history, actions, graph, steps, false)
    }

    /// The negative log-likelihood of `future` `[B, steps, N, 2]` under the bounded rollout
    /// after `history` (see [`DynamicsModule::rollout`]), summed over the steps and keypoints
    /// of each batch element ([`gaussian_nll`] per step): `[B]`.
    pub fn rollout_nll(
        &self,
        topology: &Topology,
        history: &Tensor,
        actions: &Tensor,
        graph: &EdgeGraph,
        future: &Tensor,
    ) -> Result<Vec<f32>> {
        let (batch, steps, n, _) = future.dims4()?;
        if let Some(fused) = self.fused(history)? {
            let preds = fused_arrays(&fused, topology, history, actions, graph, steps)?;
            let truth: Vec<f32> = future.flatten_all()?.to_vec1()?;
            // Summed in f64: a window's total is thousands of terms.
            let mut total = vec![0f64; batch];
            let acc = ACCELERATION_SCALE as f32;
            for s in 0..steps {
                let mean = &preds.means[s * batch * n * 2..(s + 1) * batch * n * 2];
                let chol = &preds.cholesky[s * batch * n * 3..(s + 1) * batch * n * 3];
                for (b, total) in total.iter_mut().enumerate() {
                    for k in 0..n {
                        let (m, c) = (&mean[(b * n + k) * 2..], &chol[(b * n + k) * 3..]);
                        let t = &truth[((b * steps + s) * n + k) * 2..];
                        let (e1, e2) = ((t[0] - m[0]) * acc, (t[1] - m[1]) * acc);
                        let z1 = e1 * (-c[0]).exp();
                        let z2 = (e2 - c[2] * z1) * (-c[1]).exp();
                        *total += ((z1 * z1 + z2 * z2) * 0.5 + c[0] + c[1]) as f64;
                    }
                }
            }
            return Ok(total.into_iter().map(|t| t as f32).collect());
        }
        let preds = self.rollout(topology, history, actions, graph, steps)?;
        let mut total: Option<Tensor> = None;
        for (s, p) in preds.iter().enumerate() {
            let nll = gaussian_nll(p, &future.narrow(1, s, 1)?.squeeze(1)?)?;
            total = Some(match total {
                Some(t) => (t + nll)?,
                None => nll,
            });
        }
        total.expect("at least one step").sum(1)?.to_vec1()
    }

    /// The rollout as candle ops (bounded or not), whatever the form: what training
    /// differentiates, and what the fused inference path is tested against.
    pub fn candle_rollout(
        &self,
        topology: &Topology,
        history: &Tensor,
        actions: &Tensor,
        graph: &EdgeGraph,
        steps: usize,
        bound: bool,
    ) -> Result<Vec<Prediction>> {
        let hlen = self.config.history;
        let mut window = history.clone();
        let mut out = Vec::with_capacity(steps);
        for s in 0..steps {
            let act = actions.narrow(1, s, hlen)?;
            let mut p = self.step(topology, &window, &act, graph)?;
            if bound {
                let last = window.narrow(1, hlen - 1, 1)?.squeeze(1)?;
                p.mean = bounded(&last, &p.mean)?;
            }
            window = Tensor::cat(&[&window.narrow(1, 1, hlen - 1)?, &p.mean.unsqueeze(1)?], 1)?;
            out.push(p);
        }
        Ok(out)
    }
}

impl DynamicsModule {
    /// The fused inference form of this module's networks for inputs like `like` (None for
    /// the message form, or tensors that are not f32 on the CPU: those take the candle path).
    pub fn fused(&self, like: &Tensor) -> Result<Option<FusedCentral>> {
        let Body::Central {
            node_decoder,
            force_encoders,
            corrections,
        } = &self.body
        else {
            return Ok(None);
        };
        if !like.device().is_cpu() || like.dtype() != candle_core::DType::F32 {
            return Ok(None);
        }
        Ok(Some(FusedCentral {
            history: self.config.history,
            edge_types: self.config.edge_types,
            sided_law: self.config.sided_law,
            edge_param: self.config.edge_param,
            log_std_range: (LOG_STD_RANGE.0 as f32, self.config.log_std_max as f32),
            max_step: MAX_STEP as f32,
            position_limit: POSITION_LIMIT as f32,
            stretch_scale: STRETCH_SCALE as f32,
            node_decoder: node_decoder.fused()?,
            force_encoders: force_encoders
                .iter()
                .map(|e| e.fused())
                .collect::<Result<_>>()?,
            corrections: corrections
                .iter()
                .map(|c| {
                    Ok(FusedPass {
                        encoders: c
                            .encoders
                            .iter()
                            .map(|e| e.fused())
                            .collect::<Result<_>>()?,
                        gate: c.gate.to_vec1()?,
                    })
                })
                .collect::<Result<_>>()?,
            isa: vcdn_kernels::isa(),
        }))
    }

    /// The spread of `samples` futures drawn from the model: each step's positions drawn from
    /// its predicted Gaussians and fed back as the next step's history, so that each draw
    /// carries the model's own uncertainty through its dynamics (momentum, damping and
    /// interactions). Inputs as [`DynamicsModule::rollout`] with a batch of 1; per step and
    /// keypoint the sample covariance `[c11, c12, c22]` of the drawn positions (normalised
    /// units squared). Seeded, so the same inputs give the same spread.
    #[allow(clippy::too_many_arguments)]
    pub fn sampled_spread(
        &self,
        topology: &Topology,
        history: &Tensor,
        actions: &Tensor,
        graph: &EdgeGraph,
        steps: usize,
        samples: usize,
        seed: u64,
    ) -> Result<Vec<Vec<[f32; 3]>>> {
        use rand::{Rng, SeedableRng};
        let batch = |t: &Tensor| -> Result<Tensor> {
            let mut dims = t.dims().to_vec();
            dims[0] = samples;
            t.broadcast_as(dims)?.contiguous()
        };
        let hlen = self.config.history;
        let (_, _, n, _) = history.dims4()?;
        let mut window = batch(history)?;
        let actions = batch(actions)?;
        let graph = EdgeGraph {
            weights: batch(&graph.weights)?,
            param: batch(&graph.param)?,
        };
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut out = Vec::with_capacity(steps);
        for s in 0..steps {
            let p = self.step(topology, &window, &actions.narrow(1, s, hlen)?, &graph)?;
            let mean: Vec<f32> = p.mean.flatten_all()?.to_vec1()?;
            let chol: Vec<f32> = p.cholesky.flatten_all()?.to_vec1()?;
            let scale = ACCELERATION_SCALE as f32;
            let mut drawn = vec![0f32; samples * n * 2];
            for i in 0..samples * n {
                let (z1, z2): (f32, f32) = (
                    rng.sample(rand_distr::StandardNormal),
                    rng.sample(rand_distr::StandardNormal),
                );
                let c = &chol[3 * i..3 * i + 3];
                drawn[2 * i] = mean[2 * i] + c[0].exp() * z1 / scale;
                drawn[2 * i + 1] = mean[2 * i + 1] + (c[2] * z1 + c[1].exp() * z2) / scale;
            }
            // The draws held in the rollout's bounds, like the means.
            let last = window.narrow(1, hlen - 1, 1)?.squeeze(1)?;
            let next = bounded(
                &last,
                &Tensor::from_vec(drawn, (samples, n, 2), history.device())?,
            )?;
            let drawn: Vec<f32> = next.flatten_all()?.to_vec1()?;
            out.push(
                (0..n)
                    .map(|k| {
                        let xy = |j: usize, d: usize| drawn[2 * (j * n + k) + d] as f64;
                        let m = samples as f64;
                        let (mx, my) = (
                            (0..samples).map(|j| xy(j, 0)).sum::<f64>() / m,
                            (0..samples).map(|j| xy(j, 1)).sum::<f64>() / m,
                        );
                        let cov = |a: usize, b: usize, ma: f64, mb: f64| {
                            (0..samples)
                                .map(|j| (xy(j, a) - ma) * (xy(j, b) - mb))
                                .sum::<f64>()
                                / (m - 1.0).max(1.0)
                        };
                        [
                            cov(0, 0, mx, mx) as f32,
                            cov(0, 1, mx, my) as f32,
                            cov(1, 1, my, my) as f32,
                        ]
                    })
                    .collect(),
            );
            window = Tensor::cat(&[&window.narrow(1, 1, hlen - 1)?, &next.unsqueeze(1)?], 1)?;
        }
        Ok(out)
    }
}

/// [`DynamicsModule::rollout`] through `fused`, with the inputs copied out of their tensors
/// and each step's prediction put back into tensors.
pub(crate) fn fused_rollout(
    fused: &FusedCentral,
    topology: &Topology,
    history: &Tensor,
    actions: &Tensor,
    graph: &EdgeGraph,
    steps: usize,
) -> Result<Vec<Prediction>> {
    let (batch, _, n, _) = history.dims4()?;
    let out = fused_arrays(fused, topology, history, actions, graph, steps)?;
    let device = history.device();
    (0..steps)
        .map(|s| {
            let m = &out.means[s * batch * n * 2..(s + 1) * batch * n * 2];
            let c = &out.cholesky[s * batch * n * 3..(s + 1) * batch * n * 3];
            Ok(Prediction {
                mean: Tensor::from_slice(m, (batch, n, 2), device)?,
                cholesky: Tensor::from_slice(c, (batch, n, 3), device)?,
            })
        })
        .collect()
}

/// The fused rollout's inputs checked and copied out of their tensors, and its predictions
/// as arrays.
fn fused_arrays(
    fused: &FusedCentral,
    topology: &Topology,
    history: &Tensor,
    actions: &Tensor,
    graph: &EdgeGraph,
    steps: usize,
) -> Result<FusedRollout> {
    let (batch, _, n, _) = history.dims4()?;
    let (ab, action_frames, an, _) = actions.dims4()?;
    let pairs = topology.num_pairs();
    let k = fused.edge_types;
    if ab != batch || an != n || action_frames + 1 < fused.history + steps {
        candle_core::bail!(
            "a rollout of {steps} steps after {} history frames of {batch}x{n} keypoints needs actions for {} frames, got {:?}",
            fused.history,
            fused.history + steps - 1,
            actions.dims()
        );
    }
    if graph.weights.dims() != [batch, pairs, k] || graph.param.dims() != [batch, pairs, 1] {
        candle_core::bail!(
            "a graph of {batch}x{pairs} pairs and {k} edge types does not fit weights {:?} and parameters {:?}",
            graph.weights.dims(),
            graph.param.dims()
        );
    }
    let values = |t: &Tensor| -> Result<Vec<f32>> { t.flatten_all()?.to_vec1::<f32>() };
    let (history_v, actions_v) = (values(history)?, values(actions)?);
    let (weights_v, param_v) = (values(&graph.weights)?, values(&graph.param)?);
    Ok(fused.rollout(
        Inputs {
            batch,
            nodes: n,
            history: &history_v,
            actions: &actions_v,
            action_frames,
            weights: &weights_v,
            param: &param_v,
        },
        steps,
    ))
}

/// Edge features of the central form from positions and per-frame velocities `[B, N, 2]` and
/// the per-edge parameter `[B, E, 1]`: the scaled stretch `[B, E, 1]`, the force laws' input
/// `[B, E, 3]` (the stretch's size, the radial relative velocity, the centripetal term) and
/// the unit vectors from each edge's receiver to its sender `[B, E, 2]`; `sided` adds the
/// signed stretch and the radial velocity times the stretch's sign to the laws' input
/// (`[B, E, 5]`). Every feature is symmetric in the two ends, so the two directions of a
/// pair get the same magnitude and the forces are equal and opposite.
fn central_features(
    topology: &Topology,
    pos: &Tensor,
    vel: &Tensor,
    length: &Tensor,
    sided: bool,
) -> Result<(Tensor, Tensor, Tensor)> {
    let (pr, ps) = topology.ends(pos)?;
    let (vr, vs) = topology.ends(vel)?;
    let d = (ps - pr)?;
    let dist = lengths(&d)?;
    let unit = d.broadcast_div(&dist)?;
    let rel = (vs - vr)?;
    let radial = (&rel * &unit)?.sum_keepdim(D::Minus1)?;
    let tangential_sq = (rel.sqr()?.sum_keepdim(D::Minus1)? - radial.sqr()?)?.relu()?;
    let centripetal = (tangential_sq / &dist)?;
    let stretch = ((dist - length)? * STRETCH_SCALE)?;
    let radial = (radial * VELOCITY_SCALE)?;
    let mut law_in = vec![
        stretch.abs()?,
        radial.clone(),
        (centripetal * ACCELERATION_SCALE)?,
    ];
    if sided {
        law_in.push(stretch.clone());
        law_in.push((radial * stretch.sign()?)?);
    }
    let law_in = Tensor::cat(&law_in, D::Minus1)?;
    Ok((stretch, law_in, unit))
}

/// `ln(1 + e^x)`, computed stably as `max(x, 0) + ln(1 + e^-|x|)`.
fn softplus(x: &Tensor) -> Result<Tensor> {
    x.relu()? + (x.abs()?.neg()?.exp()? + 1.0)?.log()?
}

/// Negative log-likelihood `[B, N]` of `truth` `[B, N, 2]` under `prediction` (constant
/// `log 2 pi` omitted), errors measured in units of `1 / ACCELERATION_SCALE`.
pub fn gaussian_nll(prediction: &Prediction, truth: &Tensor) -> Result<Tensor> {
    let e = ((truth - &prediction.mean)? * ACCELERATION_SCALE)?;
    let (e1, e2) = (e.i((.., .., 0))?, e.i((.., .., 1))?);
    let c = &prediction.cholesky;
    let (a, bb, l21) = (c.i((.., .., 0))?, c.i((.., .., 1))?, c.i((.., .., 2))?);
    let z1 = (e1 * a.neg()?.exp()?)?;
    let z2 = ((e2 - (&l21 * &z1)?)? * bb.neg()?.exp()?)?;
    (((z1.sqr()? + z2.sqr()?)? * 0.5)? + a)? + bb
}

/// Gumbel-softmax sample `[B, P, K]` of `logits` at temperature `tau` (soft: differentiable).
pub fn gumbel_softmax(logits: &Tensor, tau: f64, rng: &mut impl rand::Rng) -> Result<Tensor> {
    let n = logits.elem_count();
    let g: Vec<f32> = (0..n)
        .map(|_| {
            let u: f64 = rng.random_range(1e-10..1.0);
            -(-u.ln()).ln() as f32
        })
        .collect();
    let g = Tensor::from_vec(g, logits.shape(), logits.device())?;
    candle_nn::ops::softmax(&((logits + g)? / tau)?, D::Minus1)
}

/// One-hot of the most likely type per pair: `[B, P, K]`.
pub fn hard_types(logits: &Tensor) -> Result<Tensor> {
    let k = logits.dim(D::Minus1)?;
    let idx = logits.argmax_keepdim(D::Minus1)?;
    let range = Tensor::arange(0u32, k as u32, logits.device())?;
    idx.broadcast_eq(&range.reshape((1, 1, k))?)?
        .to_dtype(logits.dtype())
}

/// `KL(softmax(logits) || prior)` summed over pairs: `[B]`.
pub fn kl_to_prior(logits: &Tensor, prior: &[f64]) -> Result<Tensor> {
    let log_q = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let q = log_q.exp()?;
    let log_p: Vec<f32> = prior.iter().map(|p| p.max(1e-12).ln() as f32).collect();
    let log_p = Tensor::from_vec(log_p, (1, 1, prior.len()), logits.device())?;
    (q * log_q.broadcast_sub(&log_p)?)?.sum(D::Minus1)?.sum(1)
}

/// KL divergence from `prior` of the batch's average posterior over edge types (a scalar):
/// the posterior averaged over every pair of every episode in the batch should use the types
/// as often as the prior says. Per-pair KL alone lets one type take every pair while the
/// continuous edge parameter encodes the relations; this term makes that collapse costly.
pub fn marginal_kl(logits: &Tensor, prior: &[f64]) -> Result<Tensor> {
    let k = logits.dim(D::Minus1)?;
    let q = candle_nn::ops::softmax(logits, D::Minus1)?
        .reshape(((), k))?
        .mean(0)?;
    let log_q = (q.clone() + 1e-8)?.log()?;
    let log_p: Vec<f32> = prior.iter().map(|p| p.max(1e-12).ln() as f32).collect();
    let log_p = Tensor::from_vec(log_p, k, logits.device())?;
    (q * (log_q - log_p)?)?.sum_all()
}

/// Mean entropy (nats) of the per-pair posteriors over edge types (a scalar).
///
/// Averaged over pairs, `KL(q || p) = KL(q_mean || p) + I`, where `I` is the mutual
/// information between a pair and its type: the per-pair KL to the prior penalises exactly
/// the information the types should carry. Penalising the per-pair entropy instead (with
/// the marginal KL keeping every type in use) rewards confident, diverse types.
pub fn mean_type_entropy(logits: &Tensor) -> Result<Tensor> {
    let log_q = candle_nn::ops::log_softmax(logits, D::Minus1)?;
    let q = log_q.exp()?;
    (q * log_q)?.sum(D::Minus1)?.mean_all()?.neg()
}

#[cfg(test)]
mod marginal_tests {
    use super::*;
    use candle_core::{DType, Device, Var};

    #[test]
    fn type_entropy_is_log_k_when_uniform_and_zero_when_certain() {
        let dev = Device::Cpu;
        let uniform = Tensor::zeros((2, 4, 3), DType::F32, &dev).unwrap();
        let h = mean_type_entropy(&uniform)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!((h - 3f32.ln()).abs() < 1e-5, "{h}");
        let certain = Tensor::new(&[[[40f32, 0., 0.], [0., 0., 40.]]], &dev).unwrap();
        let h = mean_type_entropy(&certain)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(h.abs() < 1e-5, "{h}");
    }

    #[test]
    fn the_marginal_kl_is_zero_at_the_prior_and_penalises_collapse() {
        let dev = Device::Cpu;
        let prior = [0.5, 0.25, 0.25];
        // Two pairs whose posteriors average to the prior: zero.
        let l = |v: [f32; 3]| v.map(|p| p.ln());
        let at = Tensor::new(&[[l([1.0, 1e-6, 1e-6]), l([1e-6, 0.5, 0.5])]], &dev).unwrap();
        let zero = marginal_kl(&at, &prior)
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(zero.abs() < 1e-4, "{zero}");
        // Every pair certain of type 1: log(1 / 0.25).
        let collapsed = Var::from_tensor(
            &Tensor::new(&[[[-20f32, 20.0, -20.0], [-20.0, 20.0, -20.0]]], &dev).unwrap(),
        )
        .unwrap();
        let kl = marginal_kl(collapsed.as_tensor(), &prior).unwrap();
        assert!((kl.to_scalar::<f32>().unwrap() - 4f32.ln()).abs() < 1e-3);
        // Differentiable (candle's softmax_last_dim is not).
        let soft = Var::from_tensor(&Tensor::new(&[[[0f32, 1.0, 0.0]]], &dev).unwrap()).unwrap();
        let g = marginal_kl(soft.as_tensor(), &prior)
            .unwrap()
            .backward()
            .unwrap();
        let grad: Vec<f32> = g
            .get(&soft)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(grad[1] > 0.0, "pushing type 1 further costs more: {grad:?}");
    }
}

#[cfg(test)]
mod central_tests {
    use super::*;
    use candle_core::Device;

    /// Two keypoints 0.5 apart and separating, against a length parameter 0.05 below or above
    /// their distance: at the long end of a band (separating: a rod pulls) or at the short
    /// end (separating: a rod leaves them alone). The unsided laws see the same input for
    /// both; the sided laws see the side.
    #[test]
    fn only_the_sided_law_tells_the_two_ends_of_a_band_apart() {
        let dev = Device::Cpu;
        let topo = Topology::new(2, &dev).unwrap();
        let pos = Tensor::new(&[[[0f32, 0.0], [0.5, 0.0]]], &dev).unwrap();
        let vel = Tensor::new(&[[[-0.01f32, 0.0], [0.01, 0.0]]], &dev).unwrap();
        let edges = topo.num_edges();
        let laws = |length: f32, sided: bool| {
            let l = Tensor::full(length, (1, edges, 1), &dev).unwrap();
            let (stretch, law, _) = central_features(&topo, &pos, &vel, &l, sided).unwrap();
            let s: Vec<f32> = stretch.flatten_all().unwrap().to_vec1().unwrap();
            (s, law.squeeze(0).unwrap().to_vec2::<f32>().unwrap())
        };
        let (long_s, long) = laws(0.45, false);
        let (short_s, short) = laws(0.55, false);
        assert!(long_s.iter().all(|&s| s > 0.4) && short_s.iter().all(|&s| s < -0.4));
        assert_eq!(long[0].len(), CENTRAL_IN);
        for (a, b) in long.iter().zip(&short) {
            for (x, y) in a.iter().zip(b) {
                assert!((x - y).abs() < 1e-5, "{a:?} {b:?}");
            }
        }
        let (_, long) = laws(0.45, true);
        let (_, short) = laws(0.55, true);
        assert_eq!(long[0].len(), CENTRAL_SIDED_IN);
        for (a, b) in long.iter().zip(&short) {
            // Same size of stretch and radial velocity, opposite sides: the radial velocity
            // away from the length is positive at the long end, negative at the short end.
            assert!((a[0] - b[0]).abs() < 1e-5 && (a[1] - b[1]).abs() < 1e-5);
            assert!(a[3] > 0.0 && b[3] < 0.0, "{a:?} {b:?}");
            assert!(a[4] > 0.0 && b[4] < 0.0, "{a:?} {b:?}");
        }
    }
}

#[cfg(test)]
mod rollout_tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    /// A correction pass added to trained weights changes nothing while its gate is zero
    /// (what `--passes` on a resumed run relies on), and acts once the gate is not.
    #[test]
    fn a_correction_pass_acts_only_through_its_gate() {
        let dev = Device::Cpu;
        let mut config = crate::model::discovery::CausalConfig::ball().dynamics;
        config.hidden = 16;
        config.passes = 1;
        let varmap = VarMap::new();
        let with_pass =
            DynamicsModule::new(config, VarBuilder::from_varmap(&varmap, DType::F32, &dev))
                .unwrap();
        crate::model::graph::seeded_linear_init(&varmap, 3).unwrap();
        // The same weights without the pass.
        let tensors: std::collections::HashMap<String, Tensor> = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .filter(|(k, _)| !k.starts_with("correction."))
            .map(|(k, v)| (k.clone(), v.as_tensor().clone()))
            .collect();
        let without = DynamicsModule::new(
            DynamicsConfig {
                passes: 0,
                ..config
            },
            VarBuilder::from_tensors(tensors, DType::F32, &dev),
        )
        .unwrap();
        let n = 4;
        let topo = Topology::new(n, &dev).unwrap();
        let pairs = topo.num_pairs();
        let history = Tensor::from_vec(
            vec![
                0.0f32, 0.0, 0.5, 0.1, -0.3, 0.4, 0.2, -0.5, //
                0.02, 0.01, 0.47, 0.12, -0.28, 0.43, 0.21, -0.52,
            ],
            (1, 2, n, 2),
            &dev,
        )
        .unwrap();
        let actions = Tensor::zeros((1, 2 + 5, n, 2), DType::F32, &dev).unwrap();
        let mut weights = vec![0f32; pairs * 3];
        for p in 0..pairs {
            weights[p * 3 + p % 3] = 1.0;
        }
        let graph = EdgeGraph {
            weights: Tensor::from_vec(weights, (1, pairs, 3), &dev).unwrap(),
            param: Tensor::from_vec(vec![0.3f32; pairs], (1, pairs, 1), &dev).unwrap(),
        };
        let means = |m: &DynamicsModule| -> Vec<f32> {
            let out = m.rollout(&topo, &history, &actions, &graph, 6).unwrap();
            out.iter()
                .flat_map(|p| p.mean.flatten_all().unwrap().to_vec1::<f32>().unwrap())
                .collect()
        };
        assert_eq!(means(&with_pass), means(&without));
        let gate = varmap.data().lock().unwrap()["correction.0.gate"].clone();
        gate.set(&Tensor::from_slice(&[0.8f32, -0.5], 2, &dev).unwrap())
            .unwrap();
        let moved = means(&with_pass)
            .iter()
            .zip(means(&without))
            .map(|(a, b)| (a - b).abs())
            .fold(0f32, f32::max);
        assert!(moved > 1e-4, "the gated pass moved nothing: {moved}");
    }

    /// A history whose last frame puts one keypoint a whole frame away from where it was (a
    /// ball that left the picture, found elsewhere), under a graph of stiff springs with
    /// lengths far from the distances: every predicted and sampled position stays finite,
    /// within the frame's bounds and within a step's reach of the one before.
    #[test]
    fn a_wild_history_gives_a_bounded_rollout() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let config = crate::model::discovery::CausalConfig::ball().dynamics;
        let module = DynamicsModule::new(config, vb).unwrap();
        // Weights far larger than trained ones, so the laws' output is huge.
        for var in varmap.all_vars() {
            let big = (var.as_tensor() * 40.0).unwrap();
            var.set(&big).unwrap();
        }
        let n = 4;
        let topo = Topology::new(n, &dev).unwrap();
        let history = Tensor::new(
            &[[
                [[0.1f32, 0.1], [0.5, 0.2], [-0.3, 0.4], [0.9, -0.4]],
                [[0.1f32, 0.1], [0.5, 0.2], [-0.3, 0.4], [-0.1, 0.6]],
            ]],
            &dev,
        )
        .unwrap();
        let steps = 40;
        let actions = Tensor::zeros((1, 2 + steps - 1, n, 2), DType::F32, &dev).unwrap();
        let pairs = topo.num_pairs();
        let weights = Tensor::from_vec(
            (0..pairs).flat_map(|_| [0f32, 0.0, 1.0]).collect(),
            (1, pairs, 3),
            &dev,
        )
        .unwrap();
        let graph = EdgeGraph {
            weights,
            param: Tensor::full(2.5f32, (1, pairs, 1), &dev).unwrap(),
        };
        let preds = module
            .rollout(&topo, &history, &actions, &graph, steps)
            .unwrap();
        let mut last: Vec<f32> = history
            .narrow(1, 1, 1)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        let mut fastest = 0f32;
        for p in &preds {
            let v: Vec<f32> = p.mean.flatten_all().unwrap().to_vec1().unwrap();
            assert!(v
                .iter()
                .all(|x| x.is_finite() && x.abs() <= POSITION_LIMIT as f32));
            for (a, b) in v.iter().zip(&last) {
                fastest = fastest.max((a - b).abs());
            }
            last = v;
        }
        assert!(fastest <= MAX_STEP as f32 + 1e-5, "{fastest}");
        // The weights did make it run off: the step bound binds.
        assert!(fastest >= MAX_STEP as f32 - 1e-4, "{fastest}");
        // Unbounded, the same rollout leaves the bounds (what training sees).
        let raw = module
            .training_rollout(&topo, &history, &actions, &graph, steps)
            .unwrap();
        let v: Vec<f32> = raw[steps - 1]
            .mean
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(
            v.iter()
                .any(|x| !x.is_finite() || x.abs() > POSITION_LIMIT as f32),
            "{v:?}"
        );
        let spread = module
            .sampled_spread(&topo, &history, &actions, &graph, steps, 8, 3)
            .unwrap();
        assert!(spread.iter().flatten().flatten().all(|c| c.is_finite()));
    }

    /// The fused rollout gives the candle graph's means and Cholesky factors to float
    /// rounding, on every instruction set this CPU runs, for hard and soft graphs, with and
    /// without the sided law and the edge parameter, with actions, over enough steps for the
    /// bounds to matter, and with correction passes.
    #[test]
    fn the_fused_rollout_is_the_candle_rollout() {
        use rand::Rng;
        let dev = Device::Cpu;
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(5);
        for (case, (sided, edge_param, hidden, history, passes)) in [
            (true, true, 64, 2, 0),
            (false, true, 16, 3, 0),
            (true, false, 8, 2, 0),
            (true, true, 32, 2, 2),
        ]
        .into_iter()
        .enumerate()
        {
            let mut config = crate::model::discovery::CausalConfig::ball().dynamics;
            config.sided_law = sided;
            config.edge_param = edge_param;
            config.hidden = hidden;
            config.history = history;
            config.passes = passes;
            let varmap = VarMap::new();
            let module =
                DynamicsModule::new(config, VarBuilder::from_varmap(&varmap, DType::F32, &dev))
                    .unwrap();
            crate::model::graph::seeded_linear_init(&varmap, case as u64).unwrap();
            // Gates of both signs, one of them zero (the fused path skips that law).
            let mut gates = 0;
            for (name, var) in varmap.data().lock().unwrap().iter() {
                if name.ends_with(".gate") {
                    let g = [rng.random_range(-1.5f32..1.5), 0.0];
                    var.set(&Tensor::from_slice(&g, 2, &dev).unwrap()).unwrap();
                    gates += 1;
                }
            }
            assert_eq!(gates, passes);
            // Larger weights in one case, so that some rollouts hit the bounds.
            if case == 2 {
                for var in varmap.all_vars() {
                    var.set(&(var.as_tensor() * 8.0).unwrap()).unwrap();
                }
            }
            for (batch, n, soft) in [(1usize, 5usize, false), (19, 4, true), (3, 6, false)] {
                let topo = Topology::new(n, &dev).unwrap();
                let pairs = topo.num_pairs();
                let steps = 12;
                let hist: Vec<f32> = (0..batch * history * n * 2)
                    .map(|_| rng.random_range(-0.8f32..0.8))
                    .collect();
                let acts: Vec<f32> = (0..batch * (history + steps - 1) * n * 2)
                    .map(|_| {
                        if rng.random_bool(0.3) {
                            rng.random_range(-900f32..900.0)
                        } else {
                            0.0
                        }
                    })
                    .collect();
                let weights: Vec<f32> = (0..batch * pairs)
                    .flat_map(|_| {
                        if soft {
                            let w = [
                                rng.random::<f32>(),
                                rng.random::<f32>(),
                                rng.random::<f32>(),
                            ];
                            let z: f32 = w.iter().sum();
                            w.map(|v| v / z)
                        } else {
                            let mut w = [0f32; 3];
                            w[rng.random_range(0..3)] = 1.0;
                            w
                        }
                    })
                    .collect();
                let param: Vec<f32> = (0..batch * pairs)
                    .map(|_| rng.random_range(0.1f32..1.2))
                    .collect();
                let history_t = Tensor::from_vec(hist, (batch, history, n, 2), &dev).unwrap();
                let actions_t =
                    Tensor::from_vec(acts, (batch, history + steps - 1, n, 2), &dev).unwrap();
                let graph = EdgeGraph {
                    weights: Tensor::from_vec(weights, (batch, pairs, 3), &dev).unwrap(),
                    param: Tensor::from_vec(param, (batch, pairs, 1), &dev).unwrap(),
                };
                let want: Vec<_> = module
                    .candle_rollout(&topo, &history_t, &actions_t, &graph, steps, true)
                    .unwrap();
                if case == 2 {
                    // The case is there for the bounds: some first step is clamped.
                    let last: Vec<f32> = history_t
                        .narrow(1, history - 1, 1)
                        .unwrap()
                        .flatten_all()
                        .unwrap()
                        .to_vec1()
                        .unwrap();
                    let first: Vec<f32> = want[0].mean.flatten_all().unwrap().to_vec1().unwrap();
                    let widest = first
                        .iter()
                        .zip(&last)
                        .map(|(a, b)| (a - b).abs())
                        .fold(0f32, f32::max);
                    assert!((widest - MAX_STEP as f32).abs() < 1e-5, "{widest}");
                }
                let mut fused = module.fused(&history_t).unwrap().expect("central form");
                for isa in [
                    vcdn_kernels::Isa::Scalar,
                    vcdn_kernels::Isa::Avx2,
                    vcdn_kernels::Isa::Avx512,
                ] {
                    if !isa.supported() {
                        continue;
                    }
                    fused.isa = isa;
                    let got = fused_rollout(&fused, &topo, &history_t, &actions_t, &graph, steps)
                        .unwrap();
                    // With the large weights the rollouts are chaotic and rounding grows
                    // without bound after a few steps (they are held by the bounds there).
                    let checked = if case == 2 { 4 } else { steps };
                    for (s, (g, w)) in got.iter().zip(&want).enumerate().take(checked) {
                        for (what, a, b) in [
                            ("mean", &g.mean, &w.mean),
                            ("cholesky", &g.cholesky, &w.cholesky),
                        ] {
                            let a: Vec<f32> = a.flatten_all().unwrap().to_vec1().unwrap();
                            let b: Vec<f32> = b.flatten_all().unwrap().to_vec1().unwrap();
                            for (x, y) in a.iter().zip(&b) {
                                // Errors compound over the steps of a chaotic rollout.
                                let tol = 1e-4 * (1.0 + y.abs()) * (1 + s) as f32;
                                assert!(
                                    (x - y).abs() <= tol,
                                    "case {case}, batch {batch}, {n} nodes, {isa:?}, step {s} {what}: {x} vs {y}"
                                );
                            }
                        }
                    }
                }
            }
        }
    }
}
