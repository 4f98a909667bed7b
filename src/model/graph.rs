//! The graph network both the inference and the dynamics module are built from: an
//! interaction network (Battaglia et al. 2016) over all ordered pairs of a fully connected
//! graph of `N` nodes, with one relation encoder per edge type.
//!
//! Edges are ordered receiver-major (`for r in 0..N, for s in 0..N, s != r`), so summing the
//! messages a node receives is a reshape to `[B, N, N - 1, H]` and a sum: no scatter, and the
//! number of nodes is never part of the weights.

use candle_core::{DType, Device, IndexOp, Module, Result, Tensor, D};
use candle_nn::{Linear, VarBuilder};

/// A multi-layer perceptron with ReLU between layers (none after the last).
#[derive(Debug, Clone)]
pub struct Mlp {
    layers: Vec<Linear>,
    /// The fused inference kernels, built on first use when the weights are constants (a
    /// loaded checkpoint, never a training run's variables, which change).
    kernels: Box<FusedKernels>,
}

/// See [`Mlp::kernels`].
#[derive(Debug, Clone, Default)]
struct FusedKernels {
    /// The whole stack.
    mlp: std::sync::OnceLock<vcdn_kernels::FusedMlp>,
    /// The stack with its first layer split for edge rows (see [`Mlp::forward_edges`]).
    edges: std::sync::OnceLock<EdgeSplit>,
}

/// An MLP whose input rows are `[edge features, receiver's node row, sender's node row]`,
/// with its first layer `W = [W_e | W_r | W_s]` split by those parts: `W_e e + W_r h_r +
/// W_s h_s`, where `W_r h` and `W_s h` are computed once per node instead of once per edge.
#[derive(Debug, Clone)]
pub(crate) struct EdgeSplit {
    /// `e -> W_e e + b`.
    pub(crate) edge: vcdn_kernels::FusedMlp,
    /// `h -> [W_r h, W_s h]` (no bias).
    pub(crate) ends: vcdn_kernels::FusedMlp,
    /// The layers after the first (None: the MLP has one layer).
    pub(crate) tail: Option<vcdn_kernels::FusedMlp>,
}

impl Mlp {
    /// Layers `dims[0] -> dims[1] -> ... -> dims[last]`, named `0`, `1`, ... under `vb`.
    pub fn new(dims: &[usize], vb: VarBuilder) -> Result<Self> {
        let layers = dims
            .windows(2)
            .enumerate()
            .map(|(i, w)| candle_nn::linear(w[0], w[1], vb.pp(i.to_string())))
            .collect::<Result<_>>()?;
        Ok(Mlp {
            layers,
            kernels: Box::default(),
        })
    }

    /// The same layers as one inference-only kernel on plain rows (weights copied out).
    pub fn fused(&self) -> Result<vcdn_kernels::FusedMlp> {
        let mut values = Vec::with_capacity(self.layers.len());
        for layer in &self.layers {
            let (out, inp) = layer.weight().dims2()?;
            let w: Vec<f32> = layer.weight().flatten_all()?.to_vec1()?;
            let b: Vec<f32> = match layer.bias() {
                Some(b) => b.to_vec1()?,
                None => vec![0.0; out],
            };
            values.push((w, b, out, inp));
        }
        let layers: Vec<(&[f32], &[f32], usize, usize)> = values
            .iter()
            .map(|(w, b, o, i)| (w.as_slice(), b.as_slice(), *o, *i))
            .collect();
        vcdn_kernels::FusedMlp::new(&layers).map_err(candle_core::Error::msg)
    }

    /// Whether nothing can take a gradient through `self` applied to `x`: constant weights
    /// and an input that depends on no variable, f32 on the CPU. The fused kernel runs then.
    fn is_constant_on_cpu(&self, x: &Tensor) -> bool {
        is_plain_cpu_f32(x) && self.has_constant_weights()
    }

    /// Whether every weight and bias is an f32 CPU constant (a loaded checkpoint's, not a
    /// training run's variable).
    pub(crate) fn has_constant_weights(&self) -> bool {
        let constant = |t: &Tensor| is_plain_cpu_f32(t);
        self.layers
            .iter()
            .all(|l| constant(l.weight()) && l.bias().is_none_or(constant))
    }

    /// The MLP on every window of `k` consecutive frames of `x` `[S, T, F]`, the window's
    /// frames concatenated (`[x[t], ..., x[t + k - 1]]`, `k F` inputs): `[S, T - k + 1, out]`.
    /// A temporal convolution; fused, the windows are read where they lie.
    pub fn forward_windows(&self, x: &Tensor, k: usize) -> Result<Tensor> {
        let (s, t, f) = x.dims3()?;
        if k == 0 || t < k {
            candle_core::bail!("windows of {k} frames do not fit sequences of {t}");
        }
        let len = t + 1 - k;
        if self.is_constant_on_cpu(x) {
            let fused = self.fused_kernel()?;
            if fused.inputs() != k * f {
                candle_core::bail!(
                    "an MLP of {} inputs was given windows of {k} x {f}",
                    fused.inputs()
                );
            }
            let values: Vec<f32> = x.flatten_all()?.to_vec1()?;
            let offsets: Vec<usize> = (0..s)
                .flat_map(|q| (0..len).map(move |w| (q * t + w) * f))
                .collect();
            let mut out = vec![0f32; s * len * fused.outputs()];
            fused.forward_gather(vcdn_kernels::isa(), &values, &offsets, &mut out);
            return Tensor::from_vec(out, (s, len, fused.outputs()), x.device());
        }
        // Each window copied out first: candle concatenates contiguous tensors along the
        // last dimension with row copies, but strided ones element by element.
        let windows: Vec<Tensor> = (0..k)
            .map(|i| x.narrow(1, i, len)?.contiguous())
            .collect::<Result<_>>()?;
        self.forward(&Tensor::cat(&windows, D::Minus1)?)
    }

    /// The MLP on the rows `[edges[b, k], nodes[b, receiver k], nodes[b, sender k]]` of every
    /// directed edge `k` of `topology` (`edges` `[B, E, Fe]`, `nodes` `[B, N, Fn]`):
    /// `[B, E, out]`. Fused, the first layer's node parts run once per node (see
    /// `EdgeSplit`); otherwise the rows are gathered and concatenated.
    pub fn forward_edges(
        &self,
        topology: &Topology,
        edges: &Tensor,
        nodes: &Tensor,
    ) -> Result<Tensor> {
        let (b, e, fe) = edges.dims3()?;
        let (nb, n, fnode) = nodes.dims3()?;
        if nb != b || n != topology.nodes || e != topology.num_edges() {
            candle_core::bail!(
                "edge rows {:?} and node rows {:?} do not fit a graph of {} nodes",
                edges.dims(),
                nodes.dims(),
                topology.nodes
            );
        }
        if !(self.is_constant_on_cpu(edges) && self.is_constant_on_cpu(nodes)) {
            let (hr, hs) = topology.ends(nodes)?;
            return self.forward(&Tensor::cat(&[edges, &hr, &hs], D::Minus1)?);
        }
        let split = match self.kernels.edges.get() {
            Some(s) => s,
            None => {
                let built = self.split_first_layer(fe, fnode)?;
                self.kernels.edges.get_or_init(|| built)
            }
        };
        let isa = vcdn_kernels::isa();
        let h1 = split.edge.outputs();
        if split.edge.inputs() != fe || split.ends.inputs() != fnode {
            candle_core::bail!(
                "an MLP split for edge rows of {} + 2 x {} features was given {fe} + 2 x {fnode}",
                split.edge.inputs(),
                split.ends.inputs()
            );
        }
        let ev: Vec<f32> = edges.flatten_all()?.to_vec1()?;
        let nv: Vec<f32> = nodes.flatten_all()?.to_vec1()?;
        let mut pre = vec![0f32; b * e * h1];
        split.edge.forward_parallel(isa, &ev, b * e, &mut pre);
        let mut ends = vec![0f32; b * n * 2 * h1];
        split.ends.forward_parallel(isa, &nv, b * n, &mut ends);
        let relu = split.tail.is_some();
        for bi in 0..b {
            for (k, &(r, snd)) in topology.edges.iter().enumerate() {
                let row = &mut pre[(bi * e + k) * h1..(bi * e + k + 1) * h1];
                let hr = &ends[(bi * n + r) * 2 * h1..(bi * n + r) * 2 * h1 + h1];
                let hs = &ends[(bi * n + snd) * 2 * h1 + h1..(bi * n + snd + 1) * 2 * h1];
                for ((v, a), c) in row.iter_mut().zip(hr).zip(hs) {
                    let sum = *v + a + c;
                    *v = if relu { sum.max(0.0) } else { sum };
                }
            }
        }
        let out = match &split.tail {
            Some(tail) => {
                let mut out = vec![0f32; b * e * tail.outputs()];
                tail.forward_parallel(isa, &pre, b * e, &mut out);
                out
            }
            None => pre,
        };
        let width = out.len() / (b * e).max(1);
        Tensor::from_vec(out, (b, e, width), edges.device())
    }

    /// [`EdgeSplit`] of these weights for `fe` edge features and node rows of `fnode`.
    pub(crate) fn split_first_layer(&self, fe: usize, fnode: usize) -> Result<EdgeSplit> {
        let first = &self.layers[0];
        let (h1, inputs) = first.weight().dims2()?;
        if inputs != fe + 2 * fnode {
            candle_core::bail!(
                "an MLP of {inputs} inputs cannot take edge rows of {fe} + 2 x {fnode} features"
            );
        }
        let w = first.weight();
        let bias: Vec<f32> = match first.bias() {
            Some(b) => b.to_vec1()?,
            None => vec![0.0; h1],
        };
        let values = |t: Tensor| -> Result<Vec<f32>> { t.contiguous()?.flatten_all()?.to_vec1() };
        let we = values(w.narrow(1, 0, fe)?)?;
        let ends = values(Tensor::cat(
            &[w.narrow(1, fe, fnode)?, w.narrow(1, fe + fnode, fnode)?],
            0,
        )?)?;
        let no_bias = vec![0f32; 2 * h1];
        let kernel = |layers: &[(&[f32], &[f32], usize, usize)]| {
            vcdn_kernels::FusedMlp::new(layers).map_err(candle_core::Error::msg)
        };
        let tail = if self.layers.len() > 1 {
            let rest = Mlp {
                layers: self.layers[1..].to_vec(),
                kernels: Box::default(),
            };
            Some(rest.fused()?)
        } else {
            None
        };
        Ok(EdgeSplit {
            edge: kernel(&[(&we, &bias, h1, fe)])?,
            ends: kernel(&[(&ends, &no_bias, 2 * h1, fnode)])?,
            tail,
        })
    }

    /// The fused kernel of these weights, built on first use.
    fn fused_kernel(&self) -> Result<&vcdn_kernels::FusedMlp> {
        Ok(match self.kernels.mlp.get() {
            Some(f) => f,
            None => {
                let built = self.fused()?;
                self.kernels.mlp.get_or_init(|| built)
            }
        })
    }

    /// Applies the MLP to the last dimension of `x` (any leading dimensions): the fused
    /// kernel when no gradient can flow (see [`Mlp::fused`]), candle ops otherwise.
    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let lead: usize = dims[..dims.len() - 1].iter().product();
        if self.is_constant_on_cpu(x) {
            let fused = self.fused_kernel()?;
            if fused.inputs() != dims[dims.len() - 1] {
                candle_core::bail!(
                    "an MLP of {} inputs was given rows of {}",
                    fused.inputs(),
                    dims[dims.len() - 1]
                );
            }
            let input: Vec<f32> = x.flatten_all()?.to_vec1()?;
            let mut out = vec![0f32; lead * fused.outputs()];
            fused.forward_parallel(vcdn_kernels::isa(), &input, lead, &mut out);
            let mut shape = dims;
            let last = shape.len() - 1;
            shape[last] = fused.outputs();
            return Tensor::from_vec(out, shape, x.device());
        }
        let mut h = x.reshape((lead, dims[dims.len() - 1]))?;
        for (i, layer) in self.layers.iter().enumerate() {
            h = layer.forward(&h)?;
            if i + 1 < self.layers.len() {
                h = h.relu()?;
            }
        }
        let mut out = dims;
        let last = out.len() - 1;
        out[last] = h.dim(1)?;
        h.reshape(out)
    }
}

/// Index tensors of the fully connected directed graph on `n` nodes (no self-loops).
#[derive(Debug, Clone)]
pub struct Topology {
    /// Number of nodes `N`.
    pub nodes: usize,
    /// `(receiver, sender)` of each directed edge, receiver-major.
    pub edges: Vec<(usize, usize)>,
    receivers: Tensor,
    senders: Tensor,
    /// For each directed edge, the index of the edge in the other direction.
    reverse: Tensor,
    /// For each directed edge, its unordered pair in the reference order (`(1,0), (2,0), ...`).
    pair_of_edge: Tensor,
    /// For each unordered pair `(i, j)`, `i > j`, the directed edge `i <- j`.
    edge_of_pair: Tensor,
}

impl Topology {
    /// The topology of `n >= 2` nodes.
    pub fn new(n: usize, device: &Device) -> Result<Self> {
        if n < 2 {
            candle_core::bail!("a graph needs at least 2 nodes, got {n}");
        }
        let edges: Vec<(usize, usize)> = (0..n)
            .flat_map(|r| (0..n).filter(move |&s| s != r).map(move |s| (r, s)))
            .collect();
        let pair = |a: usize, b: usize| {
            let (i, j) = if a > b { (a, b) } else { (b, a) };
            i * (i - 1) / 2 + j
        };
        let t = |v: Vec<usize>| {
            let v: Vec<u32> = v.into_iter().map(|x| x as u32).collect();
            let len = v.len();
            Tensor::from_vec(v, len, device)
        };
        let pairs: Vec<(usize, usize)> = (1..n).flat_map(|i| (0..i).map(move |j| (i, j))).collect();
        Ok(Topology {
            nodes: n,
            receivers: t(edges.iter().map(|e| e.0).collect())?,
            senders: t(edges.iter().map(|e| e.1).collect())?,
            reverse: t(edges.iter().map(|&(r, s)| edge_index(n, s, r)).collect())?,
            pair_of_edge: t(edges.iter().map(|&(r, s)| pair(r, s)).collect())?,
            edge_of_pair: t(pairs.iter().map(|&(i, j)| edge_index(n, i, j)).collect())?,
            edges,
        })
    }

    /// The index of the directed edge `r <- s` (receiver `r`, sender `s != r`) in
    /// [`Topology::edges`].
    pub fn edge_index(&self, r: usize, s: usize) -> usize {
        edge_index(self.nodes, r, s)
    }

    /// Number of directed edges, `N (N - 1)`.
    pub fn num_edges(&self) -> usize {
        self.edges.len()
    }

    /// Number of unordered pairs, `N (N - 1) / 2`.
    pub fn num_pairs(&self) -> usize {
        self.edges.len() / 2
    }

    /// Node features `[B, N, F]` gathered at each edge's receiver and sender: `[B, E, F]` each.
    pub fn ends(&self, nodes: &Tensor) -> Result<(Tensor, Tensor)> {
        let nodes = nodes.contiguous()?;
        Ok((
            nodes.index_select(&self.receivers, 1)?,
            nodes.index_select(&self.senders, 1)?,
        ))
    }

    /// Sum of edge values `[B, E, F]` at their receivers: `[B, N, F]`.
    ///
    /// Where no gradient can flow (inference) the sum runs on a plain copy of the values:
    /// candle's reduction over a middle axis walks the tensor element by element, and took
    /// a seventh of the inference module's time on 100 frames.
    pub fn sum_at_receivers(&self, edges: &Tensor) -> Result<Tensor> {
        let (b, _, f) = edges.dims3()?;
        let k = self.nodes - 1;
        if !is_plain_cpu_f32(edges) {
            return edges.reshape((b, self.nodes, k, f))?.sum(2);
        }
        let values = edges.flatten_all()?.to_vec1::<f32>()?;
        let mut out = vec![0f32; b * self.nodes * f];
        for (node, incoming) in out.chunks_exact_mut(f).zip(values.chunks_exact(k * f)) {
            for edge in incoming.chunks_exact(f) {
                node.iter_mut().zip(edge).for_each(|(o, v)| *o += v);
            }
        }
        Tensor::from_vec(out, (b, self.nodes, f), edges.device())
    }

    /// The mean of each edge's value and its reverse edge's: symmetric in the two directions.
    pub fn symmetrise(&self, edges: &Tensor) -> Result<Tensor> {
        (edges + edges.contiguous()?.index_select(&self.reverse, 1)?)? * 0.5
    }

    /// Per-edge values `[B, E, F]` at the unordered pairs: `[B, P, F]` (edge `i <- j`).
    pub fn at_pairs(&self, edges: &Tensor) -> Result<Tensor> {
        edges.contiguous()?.index_select(&self.edge_of_pair, 1)
    }

    /// Per-pair values `[B, P, F]` spread to both directed edges of each pair: `[B, E, F]`.
    pub fn from_pairs(&self, pairs: &Tensor) -> Result<Tensor> {
        pairs.contiguous()?.index_select(&self.pair_of_edge, 1)
    }
}

/// The index of edge `r <- s` among the receiver-major edges of `n` nodes.
fn edge_index(n: usize, r: usize, s: usize) -> usize {
    r * (n - 1) + if s < r { s } else { s - 1 }
}

/// Sizes of one [`GraphBlock`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct GraphBlockConfig {
    /// Width of each node's input features.
    pub node_in: usize,
    /// Width of each directed edge's input features.
    pub edge_in: usize,
    /// Width `H` of the embeddings and messages.
    pub hidden: usize,
    /// Relation encoders (edge types). With [`EdgeTypes::Weighted`], type 0 may be silent.
    pub edge_types: usize,
    /// Propagation steps.
    pub steps: usize,
}

/// How edges are typed in one forward pass.
pub enum EdgeTypes<'a> {
    /// One relation encoder (type 0) for every edge.
    Single,
    /// Per-edge type weights `[B, E, K]` (one-hot or soft); the message is the weighted sum of
    /// the relation encoders' outputs. With `silent_first`, type 0 ("no relation") has no
    /// encoder output: its weight only scales the others down.
    Weighted {
        /// `[B, E, K]` type weights of each directed edge.
        weights: &'a Tensor,
        /// Whether type 0 sends nothing.
        silent_first: bool,
    },
}

/// Interaction network: object encoder, relation encoders, residual node update, repeated
/// `steps` times with shared weights.
#[derive(Debug, Clone)]
pub struct GraphBlock {
    /// Its sizes.
    pub config: GraphBlockConfig,
    object_encoder: Mlp,
    relation_encoders: Vec<Mlp>,
    node_update: Mlp,
}

impl GraphBlock {
    /// Builds the object encoder, one relation encoder per edge type and the node update under `vb`
    /// (`object_encoder.*`, `relation_encoder.K.*`, `node_update.*`).
    pub fn new(config: GraphBlockConfig, vb: VarBuilder) -> Result<Self> {
        let h = config.hidden;
        let object_encoder = Mlp::new(&[config.node_in, h, h], vb.pp("object_encoder"))?;
        let relation_encoders = (0..config.edge_types.max(1))
            .map(|k| {
                Mlp::new(
                    &[config.edge_in + 2 * h, h, h],
                    vb.pp(format!("relation_encoder.{k}")),
                )
            })
            .collect::<Result<_>>()?;
        let node_update = Mlp::new(&[2 * h, h, h], vb.pp("node_update"))?;
        Ok(GraphBlock {
            config,
            object_encoder,
            relation_encoders,
            node_update,
        })
    }

    /// Nodes `[B, N, node_in]` and edges `[B, E, edge_in]` to node embeddings `[B, N, H]`
    /// and the last step's edge messages `[B, E, H]`.
    pub fn forward(
        &self,
        topology: &Topology,
        nodes: &Tensor,
        edges: &Tensor,
        types: &EdgeTypes,
    ) -> Result<(Tensor, Tensor)> {
        let mut h = self.object_encoder.forward(nodes)?;
        let mut messages = None;
        for _ in 0..self.config.steps.max(1) {
            let m = match types {
                EdgeTypes::Single => {
                    self.relation_encoders[0].forward_edges(topology, edges, &h)?
                }
                EdgeTypes::Weighted {
                    weights,
                    silent_first,
                } => {
                    let (hr, hs) = topology.ends(&h)?;
                    let input = Tensor::cat(&[edges, &hr, &hs], D::Minus1)?;
                    let first = usize::from(*silent_first);
                    let mut sum: Option<Tensor> = None;
                    for k in first..self.relation_encoders.len() {
                        let w = weights.i((.., .., k..k + 1))?;
                        let term = self.relation_encoders[k]
                            .forward(&input)?
                            .broadcast_mul(&w)?;
                        sum = Some(match sum {
                            Some(s) => (s + term)?,
                            None => term,
                        });
                    }
                    match sum {
                        Some(s) => s,
                        None => input.narrow(D::Minus1, 0, 1)?.zeros_like()?,
                    }
                }
            };
            let received = topology.sum_at_receivers(&m)?;
            h = (&h
                + self
                    .node_update
                    .forward(&Tensor::cat(&[&h, &received], D::Minus1)?)?)?;
            messages = Some(m);
        }
        Ok((h, messages.expect("at least one step")))
    }
}

impl GraphBlock {
    /// The object encoder, the relation encoders and the node update (for the inference
    /// module's forward pass on plain arrays).
    pub(crate) fn networks(&self) -> (&Mlp, &[Mlp], &Mlp) {
        (
            &self.object_encoder,
            &self.relation_encoders,
            &self.node_update,
        )
    }
}

/// Whether `t` is an f32 CPU tensor that depends on no variable: no gradient can flow
/// through it, so inference paths may compute on plain copies of its values.
pub(crate) fn is_plain_cpu_f32(t: &Tensor) -> bool {
    t.device().is_cpu() && t.dtype() == DType::F32 && !t.track_op()
}

/// The current values of `varmap`'s variables as constants, as a loaded checkpoint holds
/// them: a model built on these runs the fused inference kernels (see [`Mlp::forward`]).
pub fn constant_weights(varmap: &candle_nn::VarMap) -> std::collections::HashMap<String, Tensor> {
    let data = varmap.data().lock().expect("var map lock");
    data.iter()
        .map(|(name, var)| (name.clone(), var.as_tensor().detach()))
        .collect()
}

/// Seeds every linear layer of a var map like PyTorch's default (`U(-1/sqrt(fan_in),
/// 1/sqrt(fan_in))` for weight and bias), from the run seed and each parameter's name, so
/// that a run is reproducible (candle's initialisers draw from an unseeded generator).
pub fn seeded_linear_init(varmap: &candle_nn::VarMap, seed: u64) -> Result<()> {
    use rand::{Rng, SeedableRng};
    let data = varmap.data().lock().expect("var map lock");
    let mut names: Vec<&String> = data.keys().collect();
    names.sort();
    for name in names {
        let Some((prefix, _)) = name.rsplit_once('.') else {
            continue;
        };
        let Some(w) = data.get(&format!("{prefix}.weight")) else {
            continue;
        };
        let [_, fan_in] = w.dims() else { continue };
        let bound = 1.0 / (*fan_in as f64).sqrt();
        let hash = name.bytes().fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ b as u64).wrapping_mul(0x100_0000_01b3)
        });
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed ^ hash);
        let var = &data[name];
        let values: Vec<f32> = (0..var.elem_count())
            .map(|_| rng.random_range(-bound..bound) as f32)
            .collect();
        var.set(&Tensor::from_vec(values, var.shape(), var.device())?)?;
    }
    Ok(())
}

/// A `[B, E, K]` one-hot tensor from per-edge type indices.
pub fn one_hot(types: &[Vec<usize>], k: usize, device: &Device) -> Result<Tensor> {
    let b = types.len();
    let e = types.first().map_or(0, Vec::len);
    let mut v = vec![0f32; b * e * k];
    for (bi, row) in types.iter().enumerate() {
        for (ei, &t) in row.iter().enumerate() {
            v[(bi * e + ei) * k + t] = 1.0;
        }
    }
    Tensor::from_vec(v, (b, e, k), device)?.to_dtype(DType::F32)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_nn::VarMap;

    /// With constant weights the MLP runs the fused kernel and gives candle's rows to float
    /// rounding; with a training run's variables it stays differentiable.
    #[test]
    fn an_mlp_of_constants_is_fused_and_one_of_variables_keeps_its_gradient() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let dims = [7, 64, 33, 3];
        let trained = Mlp::new(&dims, VarBuilder::from_varmap(&varmap, DType::F32, &dev)).unwrap();
        seeded_linear_init(&varmap, 3).unwrap();
        let constants = constant_weights(&varmap);
        let loaded =
            Mlp::new(&dims, VarBuilder::from_tensors(constants, DType::F32, &dev)).unwrap();
        let x = Tensor::randn(0f32, 1.0, (2, 9, 7), &dev).unwrap();
        let want = trained.forward(&x).unwrap();
        assert!(
            want.track_op(),
            "the variables' path must stay differentiable"
        );
        assert!(!trained.is_constant_on_cpu(&x) && loaded.is_constant_on_cpu(&x));
        let got = loaded.forward(&x).unwrap();
        assert_eq!(got.dims(), &[2, 9, 3]);
        let (g, w): (Vec<f32>, Vec<f32>) = (
            got.flatten_all().unwrap().to_vec1().unwrap(),
            want.flatten_all().unwrap().to_vec1().unwrap(),
        );
        for (a, b) in g.iter().zip(&w) {
            assert!((a - b).abs() <= 1e-5 * (1.0 + b.abs()), "{a} vs {b}");
        }
        // An input of the wrong width is an error, not a panic.
        let bad = Tensor::zeros((4, 6), DType::F32, &dev).unwrap();
        assert!(loaded.forward(&bad).is_err());
        // Windows of frames, read in place, are the concatenated windows.
        let seq = Tensor::randn(0f32, 1.0, (3, 11, 7), &dev).unwrap();
        let window_mlp = |vb: VarBuilder| Mlp::new(&[21, 16, 5], vb).unwrap();
        let varmap = VarMap::new();
        let trained = window_mlp(VarBuilder::from_varmap(&varmap, DType::F32, &dev));
        seeded_linear_init(&varmap, 4).unwrap();
        let constants = constant_weights(&varmap);
        let loaded = window_mlp(VarBuilder::from_tensors(constants, DType::F32, &dev));
        let want = trained.forward_windows(&seq, 3).unwrap();
        let got = loaded.forward_windows(&seq, 3).unwrap();
        assert_eq!(got.dims(), &[3, 9, 5]);
        let diff = (got - want).unwrap().abs().unwrap().max_all().unwrap();
        assert!(diff.to_scalar::<f32>().unwrap() < 1e-5);
        assert!(loaded.forward_windows(&seq, 12).is_err());
    }

    #[test]
    fn topology_indices_agree() {
        let dev = Device::Cpu;
        let t = Topology::new(4, &dev).unwrap();
        assert_eq!(t.num_edges(), 12);
        // Node values = node index; edge value = 10 * receiver + sender.
        let nodes = Tensor::new(&[[[0f32], [1.], [2.], [3.]]], &dev).unwrap();
        let (r, s) = t.ends(&nodes).unwrap();
        let e = ((r * 10.0).unwrap() + s).unwrap();
        let v: Vec<f32> = e.flatten_all().unwrap().to_vec1().unwrap();
        let want: Vec<f32> = t.edges.iter().map(|&(r, s)| (10 * r + s) as f32).collect();
        assert_eq!(v, want);
        // Reverse of edge r<-s is s<-r.
        let sym: Vec<f32> = t
            .symmetrise(&e)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (k, &(r, s)) in t.edges.iter().enumerate() {
            assert_eq!(sym[k], (11 * (r + s)) as f32 / 2.0);
        }
        // Pairs in reference order (1,0),(2,0),(2,1),(3,0),...
        let p: Vec<f32> = t
            .at_pairs(&e)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert_eq!(p, vec![10., 20., 21., 30., 31., 32.]);
        let back: Vec<f32> = t
            .from_pairs(&t.at_pairs(&e).unwrap())
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (k, &(r, s)) in t.edges.iter().enumerate() {
            let (i, j) = (r.max(s), r.min(s));
            assert_eq!(back[k], (10 * i + j) as f32);
        }
        // Receivers sum their incoming edges.
        let sums: Vec<f32> = t
            .sum_at_receivers(&e)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        for (n, &got) in sums.iter().enumerate() {
            let want: usize = (0..4).filter(|&s| s != n).map(|s| 10 * n + s).sum();
            assert_eq!(got, want as f32);
        }
        // The same sums through candle's differentiable ops when the edges track a variable
        // (training), on several frames and features, non-contiguous input included.
        let wide = Tensor::randn(0f32, 1.0, (3, 12, 7), &dev).unwrap();
        let x = wide.narrow(2, 1, 5).unwrap().contiguous().unwrap();
        let var = candle_core::Var::from_tensor(&x).unwrap();
        let plain = t.sum_at_receivers(&x).unwrap();
        let tracked = t.sum_at_receivers(var.as_tensor()).unwrap();
        let strided = t.sum_at_receivers(&wide.narrow(2, 1, 5).unwrap()).unwrap();
        assert!(tracked.track_op() && !plain.track_op());
        for other in [&tracked, &strided] {
            let diff = (&plain - other).unwrap().abs().unwrap().max_all().unwrap();
            assert!(diff.to_scalar::<f32>().unwrap() < 1e-6);
        }
    }

    #[test]
    fn silent_type_sends_nothing() {
        let dev = Device::Cpu;
        let varmap = VarMap::new();
        let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
        let cfg = GraphBlockConfig {
            node_in: 2,
            edge_in: 1,
            hidden: 8,
            edge_types: 3,
            steps: 2,
        };
        let block = GraphBlock::new(cfg, vb).unwrap();
        seeded_linear_init(&varmap, 3).unwrap();
        let topo = Topology::new(3, &dev).unwrap();
        let nodes = Tensor::randn(0f32, 1., (1, 3, 2), &dev).unwrap();
        let edges = Tensor::randn(0f32, 1., (1, 6, 1), &dev).unwrap();
        let none = one_hot(&[vec![0; 6]], 3, &dev).unwrap();
        let (_, m) = block
            .forward(
                &topo,
                &nodes,
                &edges,
                &EdgeTypes::Weighted {
                    weights: &none,
                    silent_first: true,
                },
            )
            .unwrap();
        let max: f32 = m.abs().unwrap().max_all().unwrap().to_scalar().unwrap();
        assert_eq!(max, 0.0);
        let spring = one_hot(&[vec![1; 6]], 3, &dev).unwrap();
        let (_, m) = block
            .forward(
                &topo,
                &nodes,
                &edges,
                &EdgeTypes::Weighted {
                    weights: &spring,
                    silent_first: true,
                },
            )
            .unwrap();
        assert!(
            m.abs()
                .unwrap()
                .max_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
                > 0.0
        );
    }
}
