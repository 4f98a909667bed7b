//! The inference module: from keypoint tracks over any number of observed frames to a
//! posterior over the causal graph (edge-type logits per unordered pair) and a continuous
//! edge parameter (the hidden confounder, e.g. rest length).
//!
//! Per frame, a graph network encodes positions, velocities and actions into edge
//! embeddings; a temporal convolution (unfolded windows + linear layers, then a max over time)
//! aggregates them, so any length from [`InferenceConfig::min_frames`] up works; a second
//! graph network turns the aggregate into edge-type logits, a third into the parameter. Both
//! outputs are symmetrised (the relations are undirected) and read at the unordered pairs.

use candle_core::{Result, Tensor, D};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::graph::{EdgeTypes, GraphBlock, GraphBlockConfig, Mlp, Topology};

/// Keypoints live in [-1, 1]; one frame moves them by a few hundredths. Velocities are
/// multiplied by this so that network inputs are of order one.
pub const VELOCITY_SCALE: f64 = 20.0;
/// Forces reach 1000 in the Multi-Body world; actions are divided by this.
pub const ACTION_SCALE: f64 = 1000.0;

/// Sizes of the inference module.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
pub struct InferenceConfig {
    pub hidden: usize,
    /// Edge types, type 0 being "no relation".
    pub edge_types: usize,
    /// Window of each temporal convolution layer (frames).
    pub kernel: usize,
    /// Temporal convolution layers.
    pub temporal_layers: usize,
    /// Propagation steps of each graph network.
    pub steps: usize,
}

impl InferenceConfig {
    /// Observed frames the module needs: one for the first velocity, then enough for every
    /// temporal window.
    pub fn min_frames(&self) -> usize {
        1 + self.temporal_layers * (self.kernel - 1) + 1
    }
}

/// Posterior over the graph, per unordered pair in the reference order.
#[derive(Debug, Clone)]
pub struct EdgePosterior {
    /// `[B, P, K]` unnormalised log-probabilities of the edge types.
    pub logits: Tensor,
    /// `[B, P, 1]` the continuous edge parameter.
    pub param: Tensor,
}

/// The inference module.
#[derive(Debug, Clone)]
pub struct InferenceModule {
    pub config: InferenceConfig,
    frame_graph: GraphBlock,
    temporal: Vec<Mlp>,
    type_graph: GraphBlock,
    type_head: Mlp,
    param_graph: GraphBlock,
    param_head: Mlp,
}

/// Node features per frame: position, velocity, action.
const NODE_IN: usize = 6;
/// Edge features per frame: relative position, distance, relative velocity.
const EDGE_IN: usize = 5;

impl InferenceModule {
    pub fn new(config: InferenceConfig, vb: VarBuilder) -> Result<Self> {
        let h = config.hidden;
        let block = |node_in, edge_in| GraphBlockConfig {
            node_in,
            edge_in,
            hidden: h,
            edge_types: 1,
            steps: config.steps,
        };
        Ok(InferenceModule {
            config,
            frame_graph: GraphBlock::new(block(NODE_IN, EDGE_IN), vb.pp("frame_graph"))?,
            temporal: (0..config.temporal_layers)
                .map(|l| Mlp::new(&[config.kernel * h, h], vb.pp(format!("temporal.{l}"))))
                .collect::<Result<_>>()?,
            type_graph: GraphBlock::new(block(h, h), vb.pp("type_graph"))?,
            type_head: Mlp::new(&[h, h, config.edge_types], vb.pp("type_head"))?,
            param_graph: GraphBlock::new(block(h, h), vb.pp("param_graph"))?,
            param_head: Mlp::new(&[h, h, 1], vb.pp("param_head"))?,
        })
    }

    /// Keypoints `[B, T, N, 2]` and actions `[B, T, N, 2]` (raw forces; zeros when the data has
    /// none) to the posterior over the graph.
    pub fn forward(
        &self,
        topology: &Topology,
        keypoints: &Tensor,
        actions: &Tensor,
    ) -> Result<EdgePosterior> {
        let (b, t, n, _) = keypoints.dims4()?;
        if t < self.config.min_frames() {
            candle_core::bail!(
                "the inference module needs at least {} observed frames, got {t}",
                self.config.min_frames()
            );
        }
        let e = topology.num_edges();
        let h = self.config.hidden;
        let tf = t - 1;
        let pos = keypoints.narrow(1, 1, tf)?;
        let vel = ((&pos - keypoints.narrow(1, 0, tf)?)? * VELOCITY_SCALE)?;
        let act = (actions.narrow(1, 1, tf)? / ACTION_SCALE)?;
        let nodes = Tensor::cat(&[&pos, &vel, &act], D::Minus1)?.reshape((b * tf, n, NODE_IN))?;
        let pos = pos.reshape((b * tf, n, 2))?;
        let vel = vel.reshape((b * tf, n, 2))?;
        let edges = edge_features(topology, &pos, &vel)?;
        let (node_h, edge_h) =
            self.frame_graph
                .forward(topology, &nodes, &edges, &EdgeTypes::Single)?;
        // Temporal aggregation per edge: [B*E, T', H].
        let mut x = edge_h
            .reshape((b, tf, e, h))?
            .permute((0, 2, 1, 3))?
            .reshape((b * e, tf, h))?;
        for layer in &self.temporal {
            let len = x.dim(1)? + 1 - self.config.kernel;
            let windows: Vec<Tensor> = (0..self.config.kernel)
                .map(|i| x.narrow(1, i, len))
                .collect::<Result<_>>()?;
            x = layer.forward(&Tensor::cat(&windows, D::Minus1)?)?.relu()?;
        }
        let edge_summary = x.max(1)?.reshape((b, e, h))?;
        let node_summary = node_h.reshape((b, tf, n, h))?.mean(1)?;
        let (_, type_m) =
            self.type_graph
                .forward(topology, &node_summary, &edge_summary, &EdgeTypes::Single)?;
        let logits = self
            .type_head
            .forward(&topology.at_pairs(&topology.symmetrise(&type_m)?)?)?;
        let (_, param_m) =
            self.param_graph
                .forward(topology, &node_summary, &edge_summary, &EdgeTypes::Single)?;
        let param = self
            .param_head
            .forward(&topology.at_pairs(&topology.symmetrise(&param_m)?)?)?;
        Ok(EdgePosterior { logits, param })
    }
}

/// Per-edge features of one frame: sender minus receiver position (2), distance (1), sender
/// minus receiver velocity (2). `pos`, `vel`: `[B, N, 2]`.
pub fn edge_features(topology: &Topology, pos: &Tensor, vel: &Tensor) -> Result<Tensor> {
    let (pr, ps) = topology.ends(pos)?;
    let (vr, vs) = topology.ends(vel)?;
    let d = (ps - pr)?;
    let dist = (d.sqr()?.sum_keepdim(D::Minus1)? + 1e-8)?.sqrt()?;
    Tensor::cat(&[&d, &dist, &(vs - vr)?], D::Minus1)
}
