//! The inference module's forward pass for inference, on plain f32 arrays instead of candle
//! ops: the same arithmetic as [`InferenceModule::forward`](super::inference::InferenceModule)
//! with the same weights, one [`FusedMlp`] call per network and block of frames.
//!
//! Why: on the shipped sizes (100 frames, 5 keypoints) the candle graph is some two hundred
//! tensor ops between the fused MLPs, and their copies, allocations and thread hand-offs
//! (candle's pool and rayon's on the same cores) cost more than the layers' arithmetic
//! (measured: the MLP kernel took 40% of the time; `memmove`, `memset` and the pools' waits
//! most of the rest). Here the work splits over threads twice: the frame graphs by blocks of
//! frames, the temporal convolutions by blocks of edges. Training keeps the candle graph,
//! which it needs for gradients; the two agree to float rounding (tested).

use candle_core::Result;
use rayon::prelude::*;
use vcdn_kernels::mlp::PARALLEL_ROWS;
use vcdn_kernels::{FusedMlp, Isa};

use super::features::{ACCELERATION_SCALE, ACTION_SCALE, VELOCITY_SCALE};
use super::graph::{GraphBlock, Mlp, Topology};

/// One interaction network with a single relation encoder (`EdgeTypes::Single`), as fused
/// kernels: the relation encoder's first layer split into its edge part (`W_e e + b`, the
/// same at every propagation step, so computed once) and its node parts (once per node).
#[derive(Debug, Clone)]
struct FusedBlock {
    object: FusedMlp,
    edge: FusedMlp,
    /// `h -> [W_r h, W_s h]`.
    ends: FusedMlp,
    /// The relation encoder's layers after the first (None: it has one layer).
    tail: Option<FusedMlp>,
    update: FusedMlp,
    steps: usize,
}

impl FusedBlock {
    /// The fused form of `block` (None when a weight is a variable).
    fn new(block: &GraphBlock) -> Result<Option<Self>> {
        let (object, relations, update) = block.networks();
        let relation = &relations[0];
        if ![object, relation, update]
            .iter()
            .all(|m| m.has_constant_weights())
        {
            return Ok(None);
        }
        let split = relation.split_first_layer(block.config.edge_in, block.config.hidden)?;
        Ok(Some(FusedBlock {
            object: object.fused()?,
            edge: split.edge,
            ends: split.ends,
            tail: split.tail,
            update: update.fused()?,
            steps: block.config.steps.max(1),
        }))
    }

    fn hidden(&self) -> usize {
        self.object.outputs()
    }

    fn message_width(&self) -> usize {
        self.tail
            .as_ref()
            .map_or(self.edge.outputs(), |t| t.outputs())
    }

    /// Graphs of the `n` nodes and `edges_of` (receiver, sender) edges: node rows
    /// `[G, n, node_in]` and edge rows `[G, E, edge_in]` to node embeddings `h [G, n, H]` and
    /// the last step's messages `m [G, E, H]`, in the calling thread.
    #[allow(clippy::too_many_arguments)]
    fn forward(
        &self,
        isa: Isa,
        edges_of: &[(usize, usize)],
        n: usize,
        nodes: &[f32],
        edges: &[f32],
        h: &mut [f32],
        m: &mut [f32],
    ) {
        let (e, hd, h1) = (edges_of.len(), self.hidden(), self.edge.outputs());
        let g = nodes.len() / (n * self.object.inputs());
        self.object.forward(isa, nodes, g * n, h);
        let mut pre = vec![0f32; g * e * h1];
        self.edge.forward(isa, edges, g * e, &mut pre);
        // Buffers of the steps, reused from one step to the next.
        let mut ends = vec![0f32; g * n * 2 * h1];
        let mut relation = vec![0f32; g * e * h1];
        let mut joined = vec![0f32; g * n * 2 * hd];
        let mut update = vec![0f32; g * n * hd];
        let relu = self.tail.is_some();
        let mw = self.message_width();
        for _ in 0..self.steps {
            self.ends.forward(isa, h, g * n, &mut ends);
            for gi in 0..g {
                let ends = &ends[gi * n * 2 * h1..(gi + 1) * n * 2 * h1];
                for (k, &(r, snd)) in edges_of.iter().enumerate() {
                    let at = (gi * e + k) * h1;
                    let hr = &ends[r * 2 * h1..r * 2 * h1 + h1];
                    let hs = &ends[snd * 2 * h1 + h1..(snd + 1) * 2 * h1];
                    let row = &mut relation[at..at + h1];
                    for (((v, p), a), c) in row.iter_mut().zip(&pre[at..at + h1]).zip(hr).zip(hs) {
                        let sum = *p + a + c;
                        *v = if relu { sum.max(0.0) } else { sum };
                    }
                }
            }
            match &self.tail {
                Some(tail) => tail.forward(isa, &relation, g * e, m),
                None => m.copy_from_slice(&relation),
            }
            // Each node's row joined with the sum of the messages it receives.
            joined.fill(0.0);
            for gi in 0..g {
                for node in 0..n {
                    let at = (gi * n + node) * 2 * hd;
                    joined[at..at + hd].copy_from_slice(&h[(gi * n + node) * hd..][..hd]);
                }
                for (k, &(r, _)) in edges_of.iter().enumerate() {
                    let at = (gi * n + r) * 2 * hd + hd;
                    let message = &m[(gi * e + k) * mw..(gi * e + k + 1) * mw];
                    for (o, v) in joined[at..at + hd].iter_mut().zip(message) {
                        *o += v;
                    }
                }
            }
            self.update.forward(isa, &joined, g * n, &mut update);
            for (o, u) in h.iter_mut().zip(&update) {
                *o += u;
            }
        }
    }

    /// [`FusedBlock::forward`] with the graphs split into blocks over the rayon threads when
    /// there are enough edge rows to pay for the hand-off.
    #[allow(clippy::too_many_arguments)]
    fn forward_parallel(
        &self,
        isa: Isa,
        edges_of: &[(usize, usize)],
        n: usize,
        nodes: &[f32],
        edges: &[f32],
        h: &mut [f32],
        m: &mut [f32],
    ) {
        let e = edges_of.len();
        let (ni, ei) = (self.object.inputs(), self.edge.inputs());
        let g = nodes.len() / (n * ni);
        let threads = rayon::current_num_threads();
        if threads < 2 || g * e < 2 * PARALLEL_ROWS {
            return self.forward(isa, edges_of, n, nodes, edges, h, m);
        }
        // Two blocks per thread, so that a thread slowed by other work hands blocks over.
        let per = g
            .div_ceil(2 * threads)
            .max(PARALLEL_ROWS.div_ceil(e.max(1)));
        let (hd, mw) = (self.hidden(), self.message_width());
        nodes
            .par_chunks(per * n * ni)
            .zip(edges.par_chunks(per * e * ei))
            .zip(h.par_chunks_mut(per * n * hd))
            .zip(m.par_chunks_mut(per * e * mw))
            .for_each(|(((nodes, edges), h), m)| {
                self.forward(isa, edges_of, n, nodes, edges, h, m)
            });
    }
}

/// What the forward pass needs of `InferenceConfig` besides the networks' sizes.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Settings {
    /// Whether frames carry accelerations (and the first two frames are consumed).
    pub(crate) accelerations: bool,
    /// Half-width of the moving average over the keypoints (0: none).
    pub(crate) smoothing: usize,
    /// Window of each temporal convolution layer (frames).
    pub(crate) kernel: usize,
    /// The bound of the edge parameter's offset from the pair's mean distance (None: the
    /// parameter is the head's output).
    pub(crate) param_offset: Option<f64>,
}

/// The inference module's networks as fused kernels, with its settings.
#[derive(Debug, Clone)]
pub(crate) struct FusedInference {
    config: Settings,
    frame: FusedBlock,
    temporal: Vec<FusedMlp>,
    type_graph: FusedBlock,
    type_head: FusedMlp,
    param_graph: FusedBlock,
    param_head: FusedMlp,
    /// The instruction set the kernels run on (normally [`vcdn_kernels::isa`]).
    pub(crate) isa: Isa,
}

/// The networks of an inference module, borrowed (see [`FusedInference::new`]).
pub(crate) struct Networks<'a> {
    pub(crate) frame_graph: &'a GraphBlock,
    pub(crate) temporal: &'a [Mlp],
    pub(crate) type_graph: &'a GraphBlock,
    pub(crate) type_head: &'a Mlp,
    pub(crate) param_graph: &'a GraphBlock,
    pub(crate) param_head: &'a Mlp,
}

/// Keypoint tracks of a batch, row-major.
#[derive(Debug, Clone, Copy)]
pub(crate) struct Tracks<'a> {
    /// Batch size `B`.
    pub(crate) batch: usize,
    /// Frames `T`.
    pub(crate) frames: usize,
    /// Keypoints `N`.
    pub(crate) nodes: usize,
    /// `[B, T, N, 2]`.
    pub(crate) keypoints: &'a [f32],
    /// `[B, T, N, 2]` raw forces.
    pub(crate) actions: &'a [f32],
}

/// The posterior per unordered pair (reference order): `logits [B, P, K]`, `param [B, P]`.
#[derive(Debug, Clone, PartialEq)]
pub(crate) struct FusedPosterior {
    pub(crate) logits: Vec<f32>,
    pub(crate) param: Vec<f32>,
}

impl FusedInference {
    /// The fused form of `networks` (None when a weight is a variable: training keeps the
    /// candle graph).
    pub(crate) fn new(config: Settings, networks: Networks) -> Result<Option<Self>> {
        let heads = [networks.type_head, networks.param_head];
        if !networks
            .temporal
            .iter()
            .chain(heads)
            .all(Mlp::has_constant_weights)
        {
            return Ok(None);
        }
        let blocks = [
            FusedBlock::new(networks.frame_graph)?,
            FusedBlock::new(networks.type_graph)?,
            FusedBlock::new(networks.param_graph)?,
        ];
        let [Some(frame), Some(type_graph), Some(param_graph)] = blocks else {
            return Ok(None);
        };
        Ok(Some(FusedInference {
            config,
            frame,
            temporal: networks
                .temporal
                .iter()
                .map(Mlp::fused)
                .collect::<Result<_>>()?,
            type_graph,
            type_head: networks.type_head.fused()?,
            param_graph,
            param_head: networks.param_head.fused()?,
            isa: vcdn_kernels::isa(),
        }))
    }

    /// The posterior over the graph of `topology` from `tracks` of at least the module's
    /// minimum number of frames (the caller checks the sizes).
    pub(crate) fn forward(&self, topology: &Topology, tracks: Tracks) -> FusedPosterior {
        let Tracks {
            batch: b,
            frames: t,
            nodes: n,
            ..
        } = tracks;
        let c = &self.config;
        let edges_of = &topology.edges;
        let (e, hd, isa) = (edges_of.len(), self.frame.hidden(), self.isa);
        let kp = moving_average(tracks.keypoints, b, t, n, c.smoothing);
        let skip = if c.accelerations { 2 } else { 1 };
        let tf = t - skip;
        let widths = (self.frame.object.inputs(), self.frame.edge.inputs());
        let (nodes, edges) = frame_features(c.accelerations, widths, edges_of, &kp, &tracks, skip);
        let g = b * tf;
        let mut node_h = vec![0f32; g * n * hd];
        let mut messages = vec![0f32; g * e * self.frame.message_width()];
        self.frame
            .forward_parallel(isa, edges_of, n, &nodes, &edges, &mut node_h, &mut messages);
        let edge_summary = self.temporal_summary(&messages, b, tf, e);
        // Each node's embedding averaged over the frames.
        let mut node_summary = vec![0f32; b * n * hd];
        for bi in 0..b {
            let out = &mut node_summary[bi * n * hd..(bi + 1) * n * hd];
            for fi in 0..tf {
                let frame = &node_h[(bi * tf + fi) * n * hd..][..n * hd];
                out.iter_mut().zip(frame).for_each(|(o, v)| *o += v);
            }
            out.iter_mut().for_each(|o| *o /= tf as f32);
        }
        // For each unordered pair (i, j), i > j, in the reference order: edges i <- j, j <- i.
        let pairs: Vec<(usize, usize)> = (1..n)
            .flat_map(|i| (0..i).map(move |j| (i, j)))
            .map(|(i, j)| (topology.edge_index(i, j), topology.edge_index(j, i)))
            .collect();
        let head = |block: &FusedBlock, head: &FusedMlp| -> Vec<f32> {
            let mut h = vec![0f32; b * n * block.hidden()];
            let mw = block.message_width();
            let mut m = vec![0f32; b * e * mw];
            block.forward(
                isa,
                edges_of,
                n,
                &node_summary,
                &edge_summary,
                &mut h,
                &mut m,
            );
            // Symmetrised (the mean of the two directions) at the unordered pairs.
            let mut rows = Vec::with_capacity(b * pairs.len() * mw);
            for bi in 0..b {
                for &(ij, ji) in &pairs {
                    let (x, y) = (
                        &m[(bi * e + ij) * mw..][..mw],
                        &m[(bi * e + ji) * mw..][..mw],
                    );
                    rows.extend(x.iter().zip(y).map(|(x, y)| (x + y) * 0.5));
                }
            }
            let mut out = vec![0f32; b * pairs.len() * head.outputs()];
            head.forward(isa, &rows, b * pairs.len(), &mut out);
            out
        };
        let logits = head(&self.type_graph, &self.type_head);
        let mut param = head(&self.param_graph, &self.param_head);
        if let Some(offset) = c.param_offset {
            // The pair's distance averaged over the observed frames, plus a bounded offset.
            let p = pairs.len();
            for bi in 0..b {
                for (pi, &(ij, _)) in pairs.iter().enumerate() {
                    let (r, s) = edges_of[ij];
                    let mut sum = 0f32;
                    for ti in 0..t {
                        let at = |k: usize| &kp[((bi * t + ti) * n + k) * 2..][..2];
                        let (pr, ps) = (at(r), at(s));
                        let d = [ps[0] - pr[0], ps[1] - pr[1]];
                        sum += (d[0] * d[0] + d[1] * d[1] + 1e-8).sqrt();
                    }
                    let v = &mut param[bi * p + pi];
                    *v = sum / t as f32 + v.tanh() * offset as f32;
                }
            }
        }
        FusedPosterior { logits, param }
    }

    /// The temporal convolutions over each edge's messages `[B, T', E, H]` (windows of
    /// `kernel` frames, ReLU after each layer), then the maximum over time: `[B, E, H]`.
    /// Split over the rayon threads by blocks of edges.
    fn temporal_summary(&self, messages: &[f32], b: usize, tf: usize, e: usize) -> Vec<f32> {
        let mw = self.frame.message_width();
        let k = self.config.kernel;
        // Per edge sequence q = (batch, edge): its frames in a row, [B * E, T', H].
        let mut seqs = vec![0f32; b * e * tf * mw];
        for bi in 0..b {
            for fi in 0..tf {
                for ei in 0..e {
                    let from = ((bi * tf + fi) * e + ei) * mw;
                    let to = ((bi * e + ei) * tf + fi) * mw;
                    seqs[to..to + mw].copy_from_slice(&messages[from..from + mw]);
                }
            }
        }
        let width = self.temporal.last().map_or(mw, FusedMlp::outputs);
        let mut summary = vec![0f32; b * e * width];
        let run = |seqs: &[f32], summary: &mut [f32]| {
            let count = seqs.len() / (tf * mw);
            let (mut x, mut len, mut f) = (std::borrow::Cow::Borrowed(seqs), tf, mw);
            for layer in &self.temporal {
                let out_len = len + 1 - k;
                let offsets: Vec<usize> = (0..count)
                    .flat_map(|q| (0..out_len).map(move |w| (q * len + w) * f))
                    .collect();
                let mut y = vec![0f32; count * out_len * layer.outputs()];
                layer.forward_offsets(self.isa, &x, &offsets, &mut y);
                y.iter_mut().for_each(|v| *v = v.max(0.0));
                (x, len, f) = (std::borrow::Cow::Owned(y), out_len, layer.outputs());
            }
            for (q, out) in summary.chunks_exact_mut(f).enumerate() {
                out.copy_from_slice(&x[q * len * f..][..f]);
                for w in 1..len {
                    let row = &x[(q * len + w) * f..][..f];
                    out.iter_mut().zip(row).for_each(|(o, v)| *o = o.max(*v));
                }
            }
        };
        let threads = rayon::current_num_threads();
        let sequences = b * e;
        if threads < 2 || sequences * tf < 2 * PARALLEL_ROWS {
            run(&seqs, &mut summary);
        } else {
            let per = sequences.div_ceil(2 * threads);
            seqs.par_chunks(per * tf * mw)
                .zip(summary.par_chunks_mut(per * width))
                .for_each(|(seqs, summary)| run(seqs, summary));
        }
        summary
    }
}

/// The moving average over `2 w + 1` frames of keypoints `[B, T, N, 2]`, the first and last
/// frame repeated beyond the ends (as `features::moving_average`).
fn moving_average(kp: &[f32], b: usize, t: usize, n: usize, w: usize) -> Vec<f32> {
    if w == 0 {
        return kp.to_vec();
    }
    let frame = n * 2;
    let mut out = vec![0f32; kp.len()];
    for bi in 0..b {
        let at = |ti: isize| {
            let ti = ti.clamp(0, t as isize - 1) as usize;
            &kp[(bi * t + ti) * frame..][..frame]
        };
        for ti in 0..t {
            let o = &mut out[(bi * t + ti) * frame..][..frame];
            o.copy_from_slice(at(ti as isize - w as isize));
            for k in 1..=2 * w {
                let row = at(ti as isize - w as isize + k as isize);
                o.iter_mut().zip(row).for_each(|(o, v)| *o += v);
            }
            o.iter_mut().for_each(|o| *o /= (2 * w + 1) as f32);
        }
    }
    out
}

/// Node rows `[B * T', N, node_in]` (position, velocity, acceleration when `accelerations`,
/// action) and edge rows `[B * T', E, edge_in]` (relative position, distance, relative
/// velocity; relative acceleration and its radial component when `accelerations`) of every
/// frame after the first `skip`, as the candle path builds them.
fn frame_features(
    accelerations: bool,
    (node_in, edge_in): (usize, usize),
    edges_of: &[(usize, usize)],
    kp: &[f32],
    tracks: &Tracks,
    skip: usize,
) -> (Vec<f32>, Vec<f32>) {
    let (b, t, n) = (tracks.batch, tracks.frames, tracks.nodes);
    let tf = t - skip;
    let (vs, acs, ascale) = (
        VELOCITY_SCALE as f32,
        ACCELERATION_SCALE as f32,
        ACTION_SCALE as f32,
    );
    let mut nodes = Vec::with_capacity(b * tf * n * node_in);
    let mut edges = Vec::with_capacity(b * tf * edges_of.len() * edge_in);
    let mut pos = vec![[0f32; 2]; n];
    let mut vel = vec![[0f32; 2]; n];
    let mut acc = vec![[0f32; 2]; n];
    for bi in 0..b {
        for ti in skip..t {
            let at = |ti: usize, k: usize| {
                let o = ((bi * t + ti) * n + k) * 2;
                [kp[o], kp[o + 1]]
            };
            for k in 0..n {
                let (p, q) = (at(ti, k), at(ti - 1, k));
                let step = [p[0] - q[0], p[1] - q[1]];
                pos[k] = p;
                vel[k] = [step[0] * vs, step[1] * vs];
                let o = ((bi * t + ti) * n + k) * 2;
                let a = [tracks.actions[o] / ascale, tracks.actions[o + 1] / ascale];
                nodes.extend_from_slice(&p);
                nodes.extend_from_slice(&vel[k]);
                if accelerations {
                    let before = at(ti - 2, k);
                    let back = [q[0] - before[0], q[1] - before[1]];
                    acc[k] = [(step[0] - back[0]) * acs, (step[1] - back[1]) * acs];
                    nodes.extend_from_slice(&acc[k]);
                }
                nodes.extend_from_slice(&a);
            }
            for &(r, s) in edges_of {
                let d = [pos[s][0] - pos[r][0], pos[s][1] - pos[r][1]];
                let dist = (d[0] * d[0] + d[1] * d[1] + 1e-8).sqrt();
                edges.extend_from_slice(&[
                    d[0],
                    d[1],
                    dist,
                    vel[s][0] - vel[r][0],
                    vel[s][1] - vel[r][1],
                ]);
                if accelerations {
                    let rel = [acc[s][0] - acc[r][0], acc[s][1] - acc[r][1]];
                    let radial = rel[0] * (d[0] / dist) + rel[1] * (d[1] / dist);
                    edges.extend_from_slice(&[rel[0], rel[1], radial]);
                }
            }
        }
    }
    (nodes, edges)
}
