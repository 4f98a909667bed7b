//! The central-force dynamics step for inference (rollouts, refinement, sampled futures), on
//! plain f32 arrays instead of candle ops: the same arithmetic as
//! [`DynamicsModule::step`](super::dynamics::DynamicsModule::step) with the same weights.
//!
//! Why: a step of the candle graph is about sixty tensor ops on a few thousand values each,
//! whose allocations and thread hand-offs cost more than their arithmetic (measured on the
//! shipped sizes: a rollout step of 64 windows 1.85 ms, most of it outside the GEMMs). Here a
//! step is two loops over the keypoints and the pairs and one [`FusedMlp`] call per network;
//! training keeps the candle graph, which it needs for gradients.
//!
//! Two savings follow from the form itself: the force laws' inputs are symmetric in a pair's
//! two ends, so each law runs once per unordered pair (not per directed edge), and a law runs
//! only on the pairs whose weight for its type is not zero (a hard graph gives each pair one
//! type). The results agree with the candle path to float rounding (tested).

use rayon::prelude::*;
use vcdn_kernels::{FusedMlp, Isa};

use super::features::{ACCELERATION_SCALE, ACTION_SCALE, VELOCITY_SCALE};

/// The networks of a central-form dynamics module, copied out of its tensors, and the
/// settings of its step (`DynamicsModule::fused` fills them in from its configuration and
/// bounds).
#[derive(Debug, Clone)]
pub struct FusedCentral {
    /// History frames per prediction `H`.
    pub(crate) history: usize,
    /// Edge types `K` (type 0 acts on nothing).
    pub(crate) edge_types: usize,
    /// Whether the laws see the signed stretch (see `DynamicsConfig::sided_law`).
    pub(crate) sided_law: bool,
    /// Whether the edge parameter is the length the stretch is measured from (else 0).
    pub(crate) edge_param: bool,
    /// The range the log standard deviations are squashed into.
    pub(crate) log_std_range: (f32, f32),
    /// The most a keypoint moves per step and axis in a bounded rollout.
    pub(crate) max_step: f32,
    /// Bounded rollouts hold positions within plus or minus this.
    pub(crate) position_limit: f32,
    /// The stretch `d - L` enters the laws multiplied by this.
    pub(crate) stretch_scale: f32,
    pub(crate) node_decoder: FusedMlp,
    /// Types `1..K`.
    pub(crate) force_encoders: Vec<FusedMlp>,
    /// The correction passes (see `DynamicsConfig::passes`), in order.
    pub(crate) corrections: Vec<FusedPass>,
    pub(crate) isa: Isa,
}

/// One correction pass: per type `1..K` its law and its gate.
#[derive(Debug, Clone)]
pub struct FusedPass {
    pub(crate) encoders: Vec<FusedMlp>,
    pub(crate) gate: Vec<f32>,
}

/// A batch of graphs and histories, row-major.
#[derive(Debug, Clone, Copy)]
pub struct Inputs<'a> {
    /// Batch size `B`.
    pub batch: usize,
    /// Keypoints `N`.
    pub nodes: usize,
    /// `[B, H, N, 2]`.
    pub history: &'a [f32],
    /// `[B, A, N, 2]` with `A >= H + steps - 1` frames (see `DynamicsModule::rollout`).
    pub actions: &'a [f32],
    /// Frames `A` of `actions` per batch element.
    pub action_frames: usize,
    /// `[B, P, K]` type weights per unordered pair (reference order).
    pub weights: &'a [f32],
    /// `[B, P]` edge parameters.
    pub param: &'a [f32],
}

/// Predicted steps: `means [S, B, N, 2]`, `cholesky [S, B, N, 3]`.
#[derive(Debug, Clone, PartialEq)]
pub struct FusedRollout {
    /// `[S, B, N, 2]` predicted positions.
    pub means: Vec<f32>,
    /// `[S, B, N, 3]` Cholesky factors (see `Prediction::cholesky`).
    pub cholesky: Vec<f32>,
}

/// Scratch buffers of one step, reused across steps.
#[derive(Default)]
struct Scratch {
    nodes: Vec<f32>,
    own: Vec<f32>,
    law_in: Vec<f32>,
    stretch: Vec<f32>,
    unit: Vec<[f32; 2]>,
    magnitude: Vec<f32>,
    rows: Vec<usize>,
    gathered: Vec<f32>,
    encoded: Vec<f32>,
    /// `[b, N]` forces of one set of laws.
    force: Vec<[f32; 2]>,
    /// `[b, N]` accelerations (units of `1 / ACCELERATION_SCALE`) so far.
    accel: Vec<[f32; 2]>,
    /// `[b, N]` positions and velocities a correction pass measures its laws at.
    at: Vec<[f32; 2]>,
    moved: Vec<[f32; 2]>,
}

impl FusedCentral {
    fn law_width(&self) -> usize {
        if self.sided_law {
            5
        } else {
            3
        }
    }

    /// One step of `b` batch elements from `window [b, H, N, 2]` with the actions of its
    /// frames `act(b, h, k)`: the means, held in the rollout's bounds, into `mean [b, N, 2]` and the Cholesky
    /// factors into `chol [b, N, 3]`.
    #[allow(clippy::too_many_arguments)]
    fn step(
        &self,
        b: usize,
        n: usize,
        window: &[f32],
        act: &dyn Fn(usize, usize, usize) -> [f32; 2],
        weights: &[f32],
        param: &[f32],
        mean: &mut [f32],
        chol: &mut [f32],
        s: &mut Scratch,
    ) {
        let h = self.history;
        let at = |bi: usize, t: usize, k: usize| {
            let o = ((bi * h + t) * n + k) * 2;
            [window[o], window[o + 1]]
        };
        let vs = VELOCITY_SCALE as f32;
        // Node inputs: last position, the velocities of the window (scaled), the actions.
        let node_in = self.node_decoder.inputs();
        s.nodes.clear();
        for bi in 0..b {
            for k in 0..n {
                s.nodes.extend_from_slice(&at(bi, h - 1, k));
                for t in 0..h - 1 {
                    let (p, q) = (at(bi, t, k), at(bi, t + 1, k));
                    s.nodes.push((q[0] - p[0]) * vs);
                    s.nodes.push((q[1] - p[1]) * vs);
                }
                for t in 0..h {
                    let a = act(bi, t, k);
                    s.nodes.push(a[0] / ACTION_SCALE as f32);
                    s.nodes.push(a[1] / ACTION_SCALE as f32);
                }
            }
        }
        debug_assert_eq!(s.nodes.len(), b * n * node_in);
        s.own.resize(b * n * 5, 0.0);
        self.node_decoder
            .forward(self.isa, &s.nodes, b * n, &mut s.own);
        // The velocity of the last frame, unscaled as the candle step computes it.
        let velocity = |bi: usize, k: usize| {
            let (p, q) = (at(bi, h - 2, k), at(bi, h - 1, k));
            [((q[0] - p[0]) * vs) / vs, ((q[1] - p[1]) * vs) / vs]
        };
        // The forces, then each correction pass at the positions the accelerations so far
        // reach (the same sums as the candle step, in its order).
        s.accel.clear();
        s.at.clear();
        s.moved.clear();
        for bi in 0..b {
            for k in 0..n {
                let own = &s.own[(bi * n + k) * 5..];
                s.accel.push([own[0], own[1]]);
                s.at.push(at(bi, h - 1, k));
                s.moved.push(velocity(bi, k));
            }
        }
        self.forces(b, n, &self.force_encoders, None, weights, param, s);
        for (a, f) in s.accel.iter_mut().zip(&s.force) {
            *a = [a[0] + f[0], a[1] + f[1]];
        }
        let acc = ACCELERATION_SCALE as f32;
        for pass in &self.corrections {
            for bi in 0..b {
                for k in 0..n {
                    let r = bi * n + k;
                    let (last, v, a) = (at(bi, h - 1, k), velocity(bi, k), s.accel[r]);
                    let moved = [v[0] + a[0] / acc, v[1] + a[1] / acc];
                    s.moved[r] = moved;
                    s.at[r] = [last[0] + moved[0], last[1] + moved[1]];
                }
            }
            self.forces(b, n, &pass.encoders, Some(&pass.gate), weights, param, s);
            for (a, f) in s.accel.iter_mut().zip(&s.force) {
                *a = [a[0] + f[0], a[1] + f[1]];
            }
        }
        let (lo, hi) = self.log_std_range;
        let half = (hi - lo) / 2.0;
        for bi in 0..b {
            for k in 0..n {
                let own = &s.own[(bi * n + k) * 5..(bi * n + k + 1) * 5];
                let last = at(bi, h - 1, k);
                let v = velocity(bi, k);
                let a = s.accel[bi * n + k];
                let o = (bi * n + k) * 2;
                for d in 0..2 {
                    let m = (last[d] + v[d]) + a[d] / acc;
                    let step = (m - last[d]).clamp(-self.max_step, self.max_step);
                    mean[o + d] = (last[d] + step).clamp(-self.position_limit, self.position_limit);
                }
                let c = (bi * n + k) * 3;
                chol[c] = (own[2] / half).tanh() * half + (lo + half);
                chol[c + 1] = (own[3] / half).tanh() * half + (lo + half);
                chol[c + 2] = own[4];
            }
        }
    }

    /// Into `s.force`: the forces of `laws_of_types` (types `1..K`, each times its `gate` if
    /// given) measured at the positions `s.at` moving by `s.moved`.
    #[allow(clippy::too_many_arguments)]
    fn forces(
        &self,
        b: usize,
        n: usize,
        laws_of_types: &[FusedMlp],
        gate: Option<&[f32]>,
        weights: &[f32],
        param: &[f32],
        s: &mut Scratch,
    ) {
        let k_types = self.edge_types;
        let pairs = n * (n - 1) / 2;
        let vs = VELOCITY_SCALE as f32;
        // Per pair (i, j), i > j: the edge i <- j (receiver i, sender j).
        let laws = self.law_width();
        s.law_in.clear();
        s.stretch.clear();
        s.unit.clear();
        for bi in 0..b {
            for i in 1..n {
                for j in 0..i {
                    let p = i * (i - 1) / 2 + j;
                    let (pr, ps) = (s.at[bi * n + i], s.at[bi * n + j]);
                    let (vr, vsn) = (s.moved[bi * n + i], s.moved[bi * n + j]);
                    let d = [ps[0] - pr[0], ps[1] - pr[1]];
                    let dist = (d[0] * d[0] + d[1] * d[1] + 1e-8).sqrt();
                    let unit = [d[0] / dist, d[1] / dist];
                    let rel = [vsn[0] - vr[0], vsn[1] - vr[1]];
                    let radial = rel[0] * unit[0] + rel[1] * unit[1];
                    let tangential_sq =
                        (rel[0] * rel[0] + rel[1] * rel[1] - radial * radial).max(0.0);
                    let centripetal = tangential_sq / dist;
                    let length = if self.edge_param {
                        param[bi * pairs + p]
                    } else {
                        0.0
                    };
                    let stretch = (dist - length) * self.stretch_scale;
                    let radial = radial * vs;
                    s.law_in.push(stretch.abs());
                    s.law_in.push(radial);
                    s.law_in.push(centripetal * ACCELERATION_SCALE as f32);
                    if self.sided_law {
                        let sign = if stretch > 0.0 {
                            1.0
                        } else if stretch < 0.0 {
                            -1.0
                        } else {
                            0.0
                        };
                        s.law_in.push(stretch);
                        s.law_in.push(radial * sign);
                    }
                    s.stretch.push(stretch);
                    s.unit.push(unit);
                }
            }
        }
        // Magnitudes: per learned type, its law on the pairs that carry it.
        s.magnitude.clear();
        s.magnitude.resize(b * pairs, 0.0);
        for (t, encoder) in laws_of_types.iter().enumerate() {
            let k = t + 1;
            let g = gate.map_or(1.0, |g| g[t]);
            s.rows.clear();
            s.rows
                .extend((0..b * pairs).filter(|&r| weights[r * k_types + k] != 0.0));
            if s.rows.is_empty() || g == 0.0 {
                continue;
            }
            s.gathered.clear();
            for &r in &s.rows {
                s.gathered
                    .extend_from_slice(&s.law_in[r * laws..(r + 1) * laws]);
            }
            s.encoded.resize(s.rows.len(), 0.0);
            encoder.forward(self.isa, &s.gathered, s.rows.len(), &mut s.encoded);
            for (&r, &e) in s.rows.iter().zip(&s.encoded) {
                // Times 1 without a gate: exact, the same bits as no multiplication.
                let stiffness = (e.max(0.0) + (-e.abs()).exp().ln_1p()) * g;
                s.magnitude[r] += stiffness * s.stretch[r] * weights[r * k_types + k];
            }
        }
        s.force.clear();
        s.force.resize(b * n, [0.0; 2]);
        for bi in 0..b {
            for i in 1..n {
                for j in 0..i {
                    let r = bi * pairs + i * (i - 1) / 2 + j;
                    let (u, m) = (s.unit[r], s.magnitude[r]);
                    let (ri, rj) = (bi * n + i, bi * n + j);
                    s.force[ri][0] += u[0] * m;
                    s.force[ri][1] += u[1] * m;
                    s.force[rj][0] -= u[0] * m;
                    s.force[rj][1] -= u[1] * m;
                }
            }
        }
    }

    /// A rollout of `steps` steps (see `DynamicsModule::rollout`), the batch split over the
    /// rayon threads.
    pub fn rollout(&self, inputs: Inputs, steps: usize) -> FusedRollout {
        let Inputs {
            batch, nodes: n, ..
        } = inputs;
        let threads = rayon::current_num_threads().max(1);
        // Chunks of whole batch elements; small batches stay on one thread.
        let chunk = batch.div_ceil(threads).max(8).min(batch.max(1));
        let parts: Vec<(usize, FusedRollout)> = (0..batch)
            .step_by(chunk)
            .collect::<Vec<_>>()
            .into_par_iter()
            .map(|start| {
                let b = chunk.min(batch - start);
                (start, self.rollout_part(inputs, start, b, steps))
            })
            .collect();
        let mut out = FusedRollout {
            means: vec![0f32; steps * batch * n * 2],
            cholesky: vec![0f32; steps * batch * n * 3],
        };
        for (start, part) in parts {
            let b = part.means.len() / (steps * n * 2).max(1);
            for s in 0..steps {
                let (dst, src) = ((s * batch + start) * n, s * b * n);
                out.means[dst * 2..(dst + b * n) * 2]
                    .copy_from_slice(&part.means[src * 2..(src + b * n) * 2]);
                out.cholesky[dst * 3..(dst + b * n) * 3]
                    .copy_from_slice(&part.cholesky[src * 3..(src + b * n) * 3]);
            }
        }
        out
    }

    /// [`FusedCentral::rollout`] of batch elements `start..start + b`, in this thread.
    fn rollout_part(&self, inputs: Inputs, start: usize, b: usize, steps: usize) -> FusedRollout {
        let (n, h, k) = (inputs.nodes, self.history, self.edge_types);
        let pairs = n * (n - 1) / 2;
        let frame = n * 2;
        let mut window = inputs.history[start * h * frame..(start + b) * h * frame].to_vec();
        let weights = &inputs.weights[start * pairs * k..(start + b) * pairs * k];
        let param = &inputs.param[start * pairs..(start + b) * pairs];
        let mut out = FusedRollout {
            means: vec![0f32; steps * b * frame],
            cholesky: vec![0f32; steps * b * n * 3],
        };
        let mut scratch = Scratch::default();
        for s in 0..steps {
            let act = |bi: usize, t: usize, node: usize| {
                let o = (((start + bi) * inputs.action_frames + s + t) * n + node) * 2;
                [inputs.actions[o], inputs.actions[o + 1]]
            };
            let (means, chol) = (
                &mut out.means[s * b * frame..(s + 1) * b * frame],
                &mut out.cholesky[s * b * n * 3..(s + 1) * b * n * 3],
            );
            self.step(
                b,
                n,
                &window,
                &act,
                weights,
                param,
                means,
                chol,
                &mut scratch,
            );
            // Shift the window by one frame and append the prediction.
            for bi in 0..b {
                let w = &mut window[bi * h * frame..(bi + 1) * h * frame];
                w.copy_within(frame.., 0);
                w[(h - 1) * frame..].copy_from_slice(&means[bi * frame..(bi + 1) * frame]);
            }
        }
        out
    }
}
