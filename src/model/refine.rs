//! Graph refinement: the inference module proposes a graph, and the dynamics module's
//! likelihood of the observed frames settles it, one pair at a time.
//!
//! The inference module is amortised: one pass over the frames gives every pair's edge type,
//! but its errors are the ones a single network makes on every episode alike. The dynamics
//! module, given a graph, says how well it explains what was seen. Refinement is coordinate
//! ascent on the posterior of the types: for each pair in turn, every edge type is tried with
//! the other pairs held, scored by the Gaussian negative log-likelihood of short rollouts from
//! every window inside the observed frames (but those that see a keypoint that lost its
//! object, whose position there is filled in) plus the prior's `-ln p(type)`, and the best kept
//! (after the calibrated posterior's offset per type, [`RefineConfig::bias`]); sweeps repeat
//! until nothing changes. The edge parameters are the inference module's, or with
//! [`RefineConfig::param_search`] the likelihood's best for the searched relations, each
//! held within its relation's [`RefineConfig::param_ranges`]. The reported probabilities of
//! a pair are its conditional posterior given the final graph of the others,
//! `softmax(-score)`.
//!
//! Why rollouts of several steps: on detected keypoints one-step targets carry the detector's
//! jitter, as large as the accelerations the relations cause; over a few steps a wrong
//! relation's error grows while the jitter does not (measured on the validation tracks of the
//! Ball data, from pixels: 74.5% edge accuracy after refinement with one-step scores, 87%
//! with five). The observed keypoints may be averaged over a few frames first
//! ([`RefineConfig::smoothing`]).

use candle_core::{Device, Tensor};
use serde::{Deserialize, Serialize};

use super::dynamics::{DynamicsModule, EdgeGraph};
use super::features::moving_average;
use super::graph::{one_hot, Topology};
use super::tracks::{frames_tensor, Track};
use crate::error::Result;

/// How graphs are refined.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RefineConfig {
    /// Rollout steps of each scored window (fewer when the observed frames are short).
    pub rollout: usize,
    /// At most this many sweeps over the pairs.
    pub sweeps: usize,
    /// Frames between the starts of successive scored windows.
    pub stride: usize,
    /// Half-width (frames) of a moving average over the observed keypoints before scoring
    /// (0: none). Detected keypoints jitter by a fraction of a pixel from frame to frame,
    /// which the dynamics, trained on true positions, reads as forces; averaging 5 frames
    /// (2) took the shipped Ball model from 84.5% to 88% on its validation tracks, from
    /// pixels.
    #[serde(default)]
    pub smoothing: usize,
    /// The posterior's temperature: a pair's probabilities are `softmax(-score / t)` with
    /// `t = temperature * windows^temperature_exponent` over its candidates' scores (summed
    /// negative log-likelihoods of `windows` overlapping windows). The scores count every
    /// frame in several windows and trust a model that is not the world, so at `t = 1` every
    /// choice looks certain; `vcdn calibrate` fits both numbers on validation episodes.
    #[serde(default = "unit_temperature")]
    pub temperature: f64,
    /// See `temperature`: how the temperature grows with the evidence (0: not at all).
    #[serde(default)]
    pub temperature_exponent: f64,
    /// The share of probability spread evenly over the types after the tempered softmax:
    /// some pairs are wrong however clear their scores look (a detector's steady offset
    /// reads as a force), and no temperature alone says so.
    #[serde(default)]
    pub floor: f64,
    /// Per learned edge type, an offset added to its tempered log-probability before the
    /// softmax and before the refinement chooses: a pair's logits are `-score / t + bias[k]`
    /// (empty: no offsets). The likelihood's errors lean one way (pairs without a relation
    /// read as weak springs when the detector jitters), which an offset per type corrects;
    /// `vcdn calibrate` fits it with the temperature.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub bias: Vec<f64>,
    /// Search the edge parameter of every pair with a relation by the same likelihood, after
    /// the types are settled: `param_search` steps of 0.1 keypoint units either side of the
    /// inference module's value, then steps of 0.025 around the best (0: keep the inference
    /// module's). The inference module's length is the pair's mean distance plus a bounded
    /// offset, so a spring whose balls spend the episode far from its rest length is out of
    /// its reach; the dynamics' force law, given a length, says where the spring pulls to.
    #[serde(default, skip_serializing_if = "is_zero")]
    pub param_search: usize,
    /// The learned edge types whose parameters are searched (empty: every type but the
    /// first). A rod holds its pair near its length, so the pair's mean distance already is
    /// one (measured on the Ball validation episodes: searching rods too took their abs(r)
    /// from 0.994 to 0.981, searching springs took theirs from 0.785 to 0.885).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub searched_types: Vec<usize>,
    /// Per learned edge type, the range its parameter may take when the likelihood scores
    /// it (none: unbounded). A relation's parameter outside what the dynamics was trained
    /// on is an extrapolation of its learned force law: a "spring" longer than any spring of
    /// the training worlds, at about the pair's own distance, pulls almost nothing and
    /// soaks up the model's small errors, so pairs without a relation were taken for such
    /// springs (see `vcdn calibrate --param-range`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub param_ranges: Vec<ParamRange>,
    /// Score a searched relation by its likelihood averaged over its parameter's range
    /// (this many evenly spaced values across [`RefineConfig::param_ranges`], tempered as
    /// the posterior is) instead of at the parameter the likelihood likes best (0: the
    /// best). Why: a relation with a free parameter fitted to the frames always explains
    /// them at least as well as none, and best where it matters least: a spring between two
    /// balls that rods already hold pulls little at any length, so its best length picks up
    /// the model's small errors and wins. Averaged over the lengths a spring may have, a
    /// relation that the frames pin to one length keeps most of its evidence, and one that
    /// fits equally at every length gains nothing (the Occam factor of Bayesian model
    /// comparison).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub marginal: usize,
}

/// The range of one learned edge type's parameter (model units), see
/// [`RefineConfig::param_ranges`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ParamRange {
    /// The learned edge type.
    pub edge_type: usize,
    /// The smallest parameter it may take.
    pub min: f64,
    /// The largest.
    pub max: f64,
}

fn is_zero(n: &usize) -> bool {
    *n == 0
}

fn unit_temperature() -> f64 {
    1.0
}

impl Default for RefineConfig {
    fn default() -> Self {
        RefineConfig {
            rollout: 5,
            sweeps: 3,
            stride: 2,
            smoothing: 2,
            temperature: 1.0,
            temperature_exponent: 0.0,
            floor: 0.0,
            bias: Vec::new(),
            param_search: 0,
            searched_types: Vec::new(),
            param_ranges: Vec::new(),
            marginal: 0,
        }
    }
}

impl RefineConfig {
    /// Checks that the rollout, the sweep count and the stride are positive and the
    /// posterior's temperature, exponent and floor are in range.
    pub fn validate(&self) -> std::result::Result<(), String> {
        let fits = (1..=100).contains(&self.rollout)
            && (1..=100).contains(&self.sweeps)
            && (1..=100).contains(&self.stride)
            && self.smoothing <= 50
            && self.param_search <= 20
            && self.marginal <= 64
            && self.temperature.is_finite()
            && self.temperature > 0.0
            && self.temperature <= 1e6
            && (0.0..=2.0).contains(&self.temperature_exponent)
            && (0.0..0.5).contains(&self.floor)
            && self.bias.iter().all(|b| b.is_finite() && b.abs() <= 20.0)
            && self.param_ranges.iter().all(|r| {
                r.edge_type > 0 && r.min.is_finite() && r.max.is_finite() && r.min <= r.max
            })
            && (self.marginal == 0 || self.param_search > 0);
        if !fits {
            return Err(format!(
                "graph refinement needs a rollout, sweep count and stride of 1 to 100, a smoothing of at most 50 frames, a parameter search of at most 20 steps, a marginal over at most 64 parameters (with a parameter search), a temperature above 0 (at most 1e6), a temperature exponent of 0 to 2, a floor in [0, 0.5), type offsets of at most 20 in size and parameter ranges of a relation (not type 0) with a finite minimum at most their maximum, got {self:?}"
            ));
        }
        Ok(())
    }

    /// The posterior's temperature for scores summed over `windows` windows.
    pub fn temperature_at(&self, windows: usize) -> f64 {
        self.temperature * (windows as f64).powf(self.temperature_exponent)
    }

    /// A pair's logits `-score / t + bias[k]` from its types' scores over `windows` windows
    /// (up to a constant: the best score is subtracted first).
    pub fn logits(&self, scores: &[f64], windows: usize) -> Vec<f64> {
        let t = self.temperature_at(windows);
        let best = scores.iter().copied().fold(f64::INFINITY, f64::min);
        scores
            .iter()
            .enumerate()
            .map(|(k, s)| (best - s) / t + self.bias.get(k).copied().unwrap_or(0.0))
            .collect()
    }

    /// `param` held inside the range of edge type `edge_type` (see
    /// [`RefineConfig::param_ranges`]).
    pub fn bounded_param(&self, edge_type: usize, param: f32) -> f32 {
        self.param_ranges
            .iter()
            .filter(|r| r.edge_type == edge_type)
            .fold(param, |p, r| (p as f64).clamp(r.min, r.max) as f32)
    }

    /// Whether the parameter of learned edge type `edge_type` is searched (see
    /// [`RefineConfig::searched_types`]; type 0 is no relation, whose parameter acts on
    /// nothing).
    pub fn searches(&self, edge_type: usize) -> bool {
        self.param_search > 0
            && edge_type != 0
            && (self.searched_types.is_empty() || self.searched_types.contains(&edge_type))
    }

    /// The parameters a searched type's likelihood is averaged over (see
    /// [`RefineConfig::marginal`]): the midpoints of `marginal` equal parts of its range.
    /// None when the type is scored at one parameter (no marginal, not searched, or no range).
    pub fn marginal_grid(&self, edge_type: usize) -> Option<Vec<f32>> {
        if self.marginal == 0 || !self.searches(edge_type) {
            return None;
        }
        let range = self
            .param_ranges
            .iter()
            .find(|r| r.edge_type == edge_type)?;
        let width = (range.max - range.min) / self.marginal as f64;
        Some(
            (0..self.marginal)
                .map(|g| (range.min + (g as f64 + 0.5) * width) as f32)
                .collect(),
        )
    }

    /// The score of a relation averaged over its parameter's grid (see
    /// [`RefineConfig::marginal`]): `-t ln mean_g exp(-scores[g] / t)`, at the posterior's
    /// temperature for `windows` windows, so that its logit is the log of the mean tempered
    /// likelihood.
    pub fn marginal_score(&self, scores: &[f64], windows: usize) -> f64 {
        let t = self.temperature_at(windows);
        let best = scores.iter().copied().fold(f64::INFINITY, f64::min);
        let mean =
            scores.iter().map(|s| (-(s - best) / t).exp()).sum::<f64>() / scores.len() as f64;
        best - t * mean.ln()
    }

    /// The type a pair's scores choose: the largest logit (see [`RefineConfig::logits`]).
    pub fn choose(&self, scores: &[f64], windows: usize) -> usize {
        argmax(&self.logits(scores, windows))
    }
}

/// The scored windows of one track: histories, actions and the frames that follow.
struct Windows {
    history: Tensor,
    actions: Tensor,
    future: Tensor,
    count: usize,
}

impl Windows {
    /// Every `stride`-th window of `history + steps` frames inside `start..start + len`, with
    /// `steps` at most `rollout` (None when not even one step fits), less those that see a
    /// frame where a keypoint lost its object ([`Track::lost`]).
    fn new(
        track: &Track,
        start: usize,
        len: usize,
        history: usize,
        config: &RefineConfig,
        device: &Device,
    ) -> Result<Option<Self>> {
        if len <= history {
            return Ok(None);
        }
        let steps = config.rollout.min(len - history);
        let observed = frames_tensor(&track.keypoints[start..start + len], device)?;
        let observed: Vec<Vec<[f32; 2]>> = moving_average(&observed, config.smoothing)?
            .squeeze(0)?
            .to_vec3::<f32>()?
            .into_iter()
            .map(|f| f.into_iter().map(|p| [p[0], p[1]]).collect())
            .collect();
        let actions = &track.actions[start..start + len];
        // A window that holds a frame where some keypoint lost its object scores a filled-in
        // position, not the world: such windows are left out, unless that leaves none.
        let every: Vec<usize> = (0..=len - history - steps).step_by(config.stride).collect();
        let clean: Vec<usize> = every
            .iter()
            .copied()
            .filter(|&s| {
                // The moving average reaches `smoothing` frames either side.
                let from = (start + s).saturating_sub(config.smoothing).max(start);
                let to = (start + s + history + steps + config.smoothing).min(start + len);
                !track.any_lost(from..to)
            })
            .collect();
        let starts = if clean.is_empty() { every } else { clean };
        let gather = |offset: usize, frames: usize, source: &[Vec<[f32; 2]>]| -> Result<Tensor> {
            let parts: Vec<Tensor> = starts
                .iter()
                .map(|&s| frames_tensor(&source[s + offset..s + offset + frames], device))
                .collect::<Result<_>>()?;
            Ok(Tensor::cat(&parts, 0)?)
        };
        Ok(Some(Windows {
            history: gather(0, history, &observed)?,
            actions: gather(0, history + steps - 1, actions)?,
            future: gather(history, steps, &observed)?,
            count: starts.len(),
        }))
    }
}

/// A refined graph: per unordered pair, the edge type kept and its conditional posterior
/// given the other pairs' final types.
#[derive(Debug, Clone, PartialEq)]
pub struct RefinedTypes {
    /// `types[p]`: the edge type kept for pair `p` (reference pair order).
    pub types: Vec<usize>,
    /// `probs[p][k]`: the conditional posterior of type `k` for pair `p` (see
    /// [`RefineConfig::temperature`]).
    pub probs: Vec<Vec<f32>>,
    /// `scores[p][k]`: the score of type `k` for pair `p` given the other pairs' final types
    /// (nats, lower is better), and the number of windows they sum over.
    pub evidence: Evidence,
    /// Sweeps over the pairs that were made (the last moved no pair, or the limit was hit).
    pub passes: usize,
    /// `params[p]`: the edge parameter of pair `p`: the proposal's, or the likelihood's best
    /// with [`RefineConfig::param_search`].
    pub params: Vec<f32>,
}

/// What a refined graph's probabilities come from: per pair, the score of each type given the
/// other pairs (summed negative log-likelihood, nats), over `windows` scored windows.
#[derive(Debug, Clone, PartialEq)]
pub struct Evidence {
    /// `scores[p][k]`.
    pub scores: Vec<Vec<f64>>,
    /// Windows each score sums over.
    pub windows: usize,
}

impl Evidence {
    /// The conditional posterior of every pair at the temperature and floor of `config`.
    pub fn probabilities(&self, config: &RefineConfig) -> Vec<Vec<f32>> {
        self.scores
            .iter()
            .map(|scores| {
                let logits = config.logits(scores, self.windows);
                let top = logits.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let e: Vec<f64> = logits.iter().map(|l| (l - top).exp()).collect();
                let z: f64 = e.iter().sum();
                let even = config.floor / scores.len().max(1) as f64;
                e.iter()
                    .map(|v| ((1.0 - config.floor) * v / z + even) as f32)
                    .collect()
            })
            .collect()
    }
}

/// What the inference module proposed for each unordered pair: its most likely edge type and
/// the edge parameter.
#[derive(Debug, Clone, Copy)]
pub struct Proposal<'a> {
    /// `types[p]`: the proposed edge type of pair `p` (reference pair order).
    pub types: &'a [usize],
    /// `params[p]`: its edge parameter (model units), which refinement keeps.
    pub params: &'a [f32],
}

/// Refines the `proposal`, inferred from `frames` of `track`, against the same frames under
/// `dynamics` and the type prior `prior` (see the module doc). `None` when the frames are too
/// few for one step after the history.
pub fn refine_types(
    dynamics: &DynamicsModule,
    prior: &[f64],
    config: &RefineConfig,
    track: &Track,
    frames: std::ops::Range<usize>,
    proposal: Proposal,
    device: &Device,
) -> Result<Option<RefinedTypes>> {
    let h = dynamics.config.history;
    let Some(windows) = Windows::new(track, frames.start, frames.len(), h, config, device)? else {
        return Ok(None);
    };
    let n = track.num_nodes();
    let topology = Topology::new(n, device)?;
    let k = prior.len();
    let log_prior: Vec<f64> = prior.iter().map(|p| p.ln()).collect();
    let pairs = proposal.types.len();
    let w = windows.count;
    // Scores of candidate graphs (types and parameters), all windows of all candidates in
    // one batch.
    let score = |candidates: &[(Vec<usize>, Vec<f32>)]| -> Result<Vec<f64>> {
        let c = candidates.len();
        let types: Vec<Vec<usize>> = candidates.iter().map(|(t, _)| t.clone()).collect();
        let weights = one_hot(&types, k, device)?
            .unsqueeze(1)?
            .repeat((1, w, 1, 1))?
            .reshape((c * w, pairs, k))?;
        // Each pair's parameter as its candidate type may take it.
        let flat: Vec<f32> = candidates
            .iter()
            .flat_map(|(t, p)| t.iter().zip(p).map(|(&t, &p)| config.bounded_param(t, p)))
            .collect();
        let param = Tensor::from_vec(flat, (c, 1, pairs, 1), device)?
            .repeat((1, w, 1, 1))?
            .reshape((c * w, pairs, 1))?;
        let edges = EdgeGraph { weights, param };
        let per_window = dynamics.rollout_nll(
            &topology,
            &windows.history.repeat((c, 1, 1, 1))?,
            &windows.actions.repeat((c, 1, 1, 1))?,
            &edges,
            &windows.future.repeat((c, 1, 1, 1))?,
        )?;
        let nll: Vec<f32> = per_window.chunks(w).map(|v| v.iter().sum()).collect();
        Ok(nll
            .iter()
            .zip(&types)
            .map(|(&l, types)| l as f64 - types.iter().map(|&t| log_prior[t]).sum::<f64>())
            .collect())
    };
    let mut types = proposal.types.to_vec();
    let mut params = proposal.params.to_vec();
    let mut conditional = vec![vec![0f64; k]; pairs];
    let mut passes = 0;
    let grids: Vec<Option<Vec<f32>>> = (0..k).map(|t| config.marginal_grid(t)).collect();
    // Per pair, the grid parameter the likelihood liked best when its type was last scored
    // over a grid: where a search of that pair's parameter starts.
    let mut grid_best: Vec<Option<f32>> = vec![None; pairs];
    // Up to `sweeps` sweeps that may move pairs, and one more when the last of them moved
    // some pair, so that every pair is scored against the graph of the others as it ends.
    let mut sweep = |types: &mut Vec<usize>,
                     params: &[f32],
                     conditional: &mut Vec<Vec<f64>>,
                     grid_best: &mut Vec<Option<f32>>|
     -> Result<()> {
        for _ in 0..=config.sweeps {
            passes += 1;
            let mut changed = false;
            for p in 0..pairs {
                crate::interrupt::check()?;
                // Every type at the pair's parameter, or over its grid (see
                // `RefineConfig::marginal`), scored in one batch.
                let mut candidates: Vec<(Vec<usize>, Vec<f32>)> = Vec::new();
                let mut spans = Vec::with_capacity(k);
                for (t, grid) in grids.iter().enumerate() {
                    let mut c = types.clone();
                    c[p] = t;
                    let values = grid.as_deref().unwrap_or(std::slice::from_ref(&params[p]));
                    spans.push(candidates.len()..candidates.len() + values.len());
                    for &v in values {
                        let mut q = params.to_vec();
                        q[p] = v;
                        candidates.push((c.clone(), q));
                    }
                }
                let all = score(&candidates)?;
                let scores: Vec<f64> = spans
                    .iter()
                    .zip(&grids)
                    .map(|(span, grid)| match grid {
                        Some(_) => config.marginal_score(&all[span.clone()], w),
                        None => all[span.start],
                    })
                    .collect();
                let best = config.choose(&scores, w);
                if let Some(grid) = &grids[best] {
                    grid_best[p] = Some(grid[argmin(&all[spans[best].clone()])]);
                }
                if best != types[p] {
                    types[p] = best;
                    changed = true;
                }
                conditional[p] = scores;
            }
            if !changed {
                break;
            }
        }
        Ok(())
    };
    sweep(&mut types, &params, &mut conditional, &mut grid_best)?;
    if config.param_search > 0 {
        let searched = |t: usize| config.searches(t);
        let search = |p: usize, types: &[usize], params: &mut Vec<f32>| -> Result<()> {
            for (step, reach) in [(0.1f32, config.param_search as i32), (0.025, 3)] {
                let centre = config.bounded_param(types[p], params[p]);
                let candidates: Vec<(Vec<usize>, Vec<f32>)> = (-reach..=reach)
                    .map(|i| centre + i as f32 * step)
                    .filter(|&l| l > 0.0 && config.bounded_param(types[p], l) == l)
                    .map(|l| {
                        let mut c = params.clone();
                        c[p] = l;
                        (types.to_vec(), c)
                    })
                    .collect();
                if candidates.is_empty() {
                    break;
                }
                let scores = score(&candidates)?;
                params[p] = candidates[argmin(&scores)].1[p];
            }
            Ok(())
        };
        let mut found = vec![false; pairs];
        for p in (0..pairs).filter(|&p| searched(types[p])) {
            // A grid's best value is a better start than the proposal's when the pair's
            // relation was scored over its whole range.
            if let Some(l) = grid_best[p] {
                params[p] = l;
            }
            search(p, &types, &mut params)?;
            found[p] = true;
        }
        // The types again, scored under the parameters found; a pair that ends as a type
        // that is not searched keeps the proposal's parameter, and one that ends as a
        // searched type only now gets its parameter searched (scored over the grid, its
        // type did not depend on it).
        sweep(&mut types, &params, &mut conditional, &mut grid_best)?;
        for p in (0..pairs).filter(|&p| !searched(types[p])) {
            params[p] = proposal.params[p];
        }
        if config.marginal > 0 {
            for p in (0..pairs).filter(|&p| searched(types[p]) && !found[p]) {
                if let Some(l) = grid_best[p] {
                    params[p] = l;
                }
                search(p, &types, &mut params)?;
            }
        }
    }
    // The parameters reported are the ones the kept types were scored with (with a marginal,
    // the best found for a type scored over its range), held within their ranges.
    for (p, &t) in params.iter_mut().zip(&types) {
        *p = config.bounded_param(t, *p);
    }
    let evidence = Evidence {
        scores: conditional,
        windows: w,
    };
    Ok(Some(RefinedTypes {
        types,
        probs: evidence.probabilities(config),
        evidence,
        passes,
        params,
    }))
}

fn argmin(v: &[f64]) -> usize {
    v.iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map_or(0, |(i, _)| i)
}

fn argmax(v: &[f64]) -> usize {
    let mut best = 0;
    for (i, x) in v.iter().enumerate() {
        if x.total_cmp(&v[best]).is_gt() {
            best = i;
        }
    }
    best
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_that_cannot_work_are_refused() {
        for bad in [(0, 1, 1), (1, 0, 1), (1, 1, 0)] {
            let c = RefineConfig {
                rollout: bad.0,
                sweeps: bad.1,
                stride: bad.2,
                ..RefineConfig::default()
            };
            assert!(c.validate().is_err());
        }
        assert!(RefineConfig::default().validate().is_ok());
        for (t, x, f) in [
            (0.0, 0.0, 0.0),
            (f64::NAN, 0.0, 0.0),
            (-1.0, 0.0, 0.0),
            (1.0, 3.0, 0.0),
            (1.0, -0.5, 0.0),
            (1.0, 0.0, 0.5),
            (1.0, 0.0, -0.1),
        ] {
            let c = RefineConfig {
                temperature: t,
                temperature_exponent: x,
                floor: f,
                ..RefineConfig::default()
            };
            assert!(c.validate().is_err(), "{t} {x} {f}");
        }
    }

    #[test]
    fn the_temperature_softens_the_posterior_and_keeps_its_choice() {
        let evidence = Evidence {
            scores: vec![vec![10.0, 12.0, 30.0]],
            windows: 4,
        };
        let at = |temperature, temperature_exponent| {
            evidence.probabilities(&RefineConfig {
                temperature,
                temperature_exponent,
                ..RefineConfig::default()
            })[0]
                .clone()
        };
        let sharp = at(1.0, 0.0);
        assert!((sharp[0] - 1.0 / (1.0 + (-2f32).exp() + (-20f32).exp())).abs() < 1e-6);
        // t = 2 * 4^0.5 = 4: exp(-0.5) and exp(-5) against 1.
        let soft = at(2.0, 0.5);
        let z = 1.0 + (-0.5f32).exp() + (-5f32).exp();
        assert!((soft[0] - 1.0 / z).abs() < 1e-6 && (soft[1] - (-0.5f32).exp() / z).abs() < 1e-6);
        assert!(soft[0] > soft[1] && soft[1] > soft[2]);
        // A floor of 0.3 spreads 0.1 to each of the three types.
        let floored = evidence.probabilities(&RefineConfig {
            floor: 0.3,
            ..RefineConfig::default()
        })[0]
            .clone();
        let z = 1.0 + (-2f32).exp() + (-20f32).exp();
        assert!((floored[2] - (0.1 + 0.7 * (-20f32).exp() / z)).abs() < 1e-5);
        assert!((floored.iter().sum::<f32>() - 1.0).abs() < 1e-6);
    }

    #[test]
    fn type_offsets_shift_the_posterior_and_the_choice() {
        let config = RefineConfig {
            temperature: 1.0,
            bias: vec![0.0, 2.5, 0.0],
            ..RefineConfig::default()
        };
        // Type 0 scores 2 nats better; an offset of 2.5 for type 1 outweighs it.
        let scores = [10.0, 12.0, 30.0];
        assert_eq!(RefineConfig::default().choose(&scores, 4), 0);
        assert_eq!(config.choose(&scores, 4), 1);
        let probs = Evidence {
            scores: vec![scores.to_vec()],
            windows: 4,
        }
        .probabilities(&config)
        .remove(0);
        let z = 1.0 + (0.5f32).exp() + (-20f32).exp();
        assert!((probs[1] - (0.5f32).exp() / z).abs() < 1e-6, "{probs:?}");
        // Ties keep the first type.
        assert_eq!(RefineConfig::default().choose(&[3.0, 3.0, 3.0], 1), 0);
        for bad in [vec![f64::NAN], vec![0.0, 21.0]] {
            let c = RefineConfig {
                bias: bad,
                ..RefineConfig::default()
            };
            assert!(c.validate().is_err());
        }
    }

    /// Averaged over its parameter's range, a relation that fits equally at every length
    /// gains nothing over its score there, and one pinned to one length keeps its score
    /// there less `t ln G` (the share of the range where it fits).
    #[test]
    fn the_marginal_charges_a_relation_for_the_lengths_it_does_not_fit() {
        let config = RefineConfig {
            temperature: 2.0,
            temperature_exponent: 0.5,
            param_search: 2,
            searched_types: vec![2],
            param_ranges: vec![ParamRange {
                edge_type: 2,
                min: 0.2,
                max: 1.0,
            }],
            marginal: 4,
            ..RefineConfig::default()
        };
        config.validate().unwrap();
        let grid = config.marginal_grid(2).unwrap();
        assert_eq!(grid, vec![0.3, 0.5, 0.7, 0.9]);
        // Only searched types with a range get a grid.
        assert_eq!(config.marginal_grid(1), None);
        assert_eq!(config.marginal_grid(0), None);
        let unranged = RefineConfig {
            param_ranges: Vec::new(),
            ..config.clone()
        };
        assert_eq!(unranged.marginal_grid(2), None);
        // t = 2 * 4^0.5 = 4.
        let flat = config.marginal_score(&[7.0; 4], 4);
        assert!((flat - 7.0).abs() < 1e-12, "{flat}");
        let pinned = config.marginal_score(&[7.0, 1e6, 1e6, 1e6], 4);
        assert!((pinned - (7.0 + 4.0 * 4f64.ln())).abs() < 1e-9, "{pinned}");
        // Never better than the grid's best, never worse than its mean.
        let mixed = [5.0, 9.0, 6.0, 20.0];
        let m = config.marginal_score(&mixed, 4);
        assert!(m > 5.0 && m < mixed.iter().sum::<f64>() / 4.0, "{m}");
    }

    #[test]
    fn windows_that_see_a_lost_keypoint_are_left_out() {
        let dev = Device::Cpu;
        // Two keypoints moving steadily over 30 frames; keypoint 1 lost in frame 15.
        let keypoints: Vec<Vec<[f32; 2]>> = (0..30)
            .map(|t| vec![[0.01 * t as f32, 0.0], [0.5, -0.02 * t as f32]])
            .collect();
        let mut lost = vec![vec![false; 2]; 30];
        lost[15][1] = true;
        let track = Track::from_keypoints("t".into(), keypoints.clone()).marking_lost(lost);
        let count = |track: &Track, smoothing| {
            let config = RefineConfig {
                rollout: 5,
                stride: 2,
                smoothing,
                ..RefineConfig::default()
            };
            Windows::new(track, 0, 30, 2, &config, &dev)
                .unwrap()
                .unwrap()
                .count
        };
        // Starts 0, 2, ..., 22; a window spans 7 frames. Without smoothing the starts 10, 12
        // and 14 see frame 15; a 5-frame average also reaches two frames out (8 and 16).
        assert_eq!(count(&track, 0), 12 - 3);
        assert_eq!(count(&track, 2), 12 - 5);
        let clean = Track::from_keypoints("c".into(), keypoints.clone());
        assert_eq!(count(&clean, 2), 12);
        // Lost everywhere: every window is scored rather than none.
        let everywhere =
            Track::from_keypoints("e".into(), keypoints).marking_lost(vec![vec![true; 2]; 30]);
        assert_eq!(count(&everywhere, 2), 12);
    }
}
