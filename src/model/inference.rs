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

use super::features::{
    edge_features, lengths, moving_average, ACCELERATION_SCALE, ACTION_SCALE, VELOCITY_SCALE,
};
use super::graph::{is_plain_cpu_f32, EdgeTypes, GraphBlock, GraphBlockConfig, Mlp, Topology};
use super::inference_fused::{FusedInference, Networks, Settings, Tracks};

/// The default bound of the edge parameter's offset from the pair's mean distance (keypoint
/// units, 24 world units): it covers how far the Ball world's springs sit from their rest
/// lengths on average over the observed frames (std 0.23 over 100 frames).
pub const DEFAULT_PARAM_OFFSET: f64 = 0.3;

/// Sizes of the inference module.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct InferenceConfig {
    /// Width of the hidden layers.
    pub hidden: usize,
    /// Edge types, type 0 being "no relation".
    pub edge_types: usize,
    /// Window of each temporal convolution layer (frames).
    pub kernel: usize,
    /// Temporal convolution layers.
    pub temporal_layers: usize,
    /// Propagation steps of each graph network.
    pub steps: usize,
    /// Whether each frame also carries accelerations (per node, relative per edge, and the
    /// radial relative acceleration). A relation shows itself in the pair's accelerations,
    /// which a per-frame network given only positions and velocities has to reconstruct by
    /// differencing embeddings across frames (measured without them: edge types stayed at
    /// chance for 4,400 steps while the rollout error fell). Off in older checkpoints.
    #[serde(default)]
    pub accelerations: bool,
    /// When set, the edge parameter is a length: the pair's mean distance over the observed
    /// frames plus a learned offset of at most this much (keypoint units). Why: a free
    /// parameter can sit far from any distance the pair takes, where a force law of the
    /// stretch `d - L` is free to vanish, and one active edge type then imitates "no
    /// relation" (measured: every pair took one type). Near the observed distances the law
    /// is pinned down by the springs and rods that live there. None: unbounded.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub param_offset: Option<f64>,
    /// Half-width (frames) of a moving average over the observed keypoints before any
    /// differencing (0: none; the ends repeat the first and last frame). Detected keypoints
    /// jitter: their second differences carry noise as large as the true accelerations
    /// (measured on the shipped Ball perception: median 0.69 against 0.57, in units of
    /// 1/200 of the keypoint range per frame squared), and averaging 2w + 1 frames divides
    /// white noise by sqrt(2w + 1).
    #[serde(default, skip_serializing_if = "is_zero")]
    pub smoothing: usize,
}

fn is_zero(v: &usize) -> bool {
    *v == 0
}

impl InferenceConfig {
    /// Observed frames the module needs: one for the first velocity, then enough for every
    /// temporal window.
    pub fn min_frames(&self) -> usize {
        self.differenced_frames() + self.temporal_layers * (self.kernel - 1) + 1
    }

    /// Frames consumed by differencing before the first feature frame (velocity, then
    /// acceleration).
    fn differenced_frames(&self) -> usize {
        if self.accelerations {
            2
        } else {
            1
        }
    }

    fn node_in(&self) -> usize {
        if self.accelerations {
            8
        } else {
            6
        }
    }

    fn edge_in(&self) -> usize {
        if self.accelerations {
            8
        } else {
            5
        }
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
    /// Its sizes.
    pub config: InferenceConfig,
    frame_graph: GraphBlock,
    temporal: Vec<Mlp>,
    type_graph: GraphBlock,
    type_head: Mlp,
    param_graph: GraphBlock,
    param_head: Mlp,
    /// The forward pass on plain arrays, built on first use when the weights are constants
    /// (None inside: they are variables, and the candle graph runs).
    fused: Box<std::sync::OnceLock<Option<FusedInference>>>,
}

impl InferenceModule {
    /// Builds the module's networks under `vb` (`frame_graph.*`, `temporal.L.*`, `type_graph.*`,
    /// `type_head.*`, `param_graph.*`, `param_head.*`); `vb` either holds the weights or backs a
    /// `VarMap`.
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
            frame_graph: GraphBlock::new(
                block(config.node_in(), config.edge_in()),
                vb.pp("frame_graph"),
            )?,
            temporal: (0..config.temporal_layers)
                .map(|l| Mlp::new(&[config.kernel * h, h], vb.pp(format!("temporal.{l}"))))
                .collect::<Result<_>>()?,
            type_graph: GraphBlock::new(block(h, h), vb.pp("type_graph"))?,
            type_head: Mlp::new(&[h, h, config.edge_types], vb.pp("type_head"))?,
            param_graph: GraphBlock::new(block(h, h), vb.pp("param_graph"))?,
            param_head: Mlp::new(&[h, h, 1], vb.pp("param_head"))?,
            fused: Box::default(),
        })
    }

    /// The fused forward pass of these weights (None when they are variables).
    fn fused(&self) -> Result<Option<&FusedInference>> {
        if let Some(built) = self.fused.get() {
            return Ok(built.as_ref());
        }
        let c = self.config;
        let built = FusedInference::new(
            Settings {
                accelerations: c.accelerations,
                smoothing: c.smoothing,
                kernel: c.kernel,
                param_offset: c.param_offset,
            },
            Networks {
                frame_graph: &self.frame_graph,
                temporal: &self.temporal,
                type_graph: &self.type_graph,
                type_head: &self.type_head,
                param_graph: &self.param_graph,
                param_head: &self.param_head,
            },
        )?;
        Ok(self.fused.get_or_init(|| built).as_ref())
    }

    /// Keypoints `[B, T, N, 2]` and actions `[B, T, N, 2]` (raw forces; zeros when the data has
    /// none) to the posterior over the graph.
    pub fn forward(
        &self,
        topology: &Topology,
        keypoints: &Tensor,
        actions: &Tensor,
    ) -> Result<EdgePosterior> {
        let (_, t, n, _) = keypoints.dims4()?;
        if t < self.config.min_frames() {
            candle_core::bail!(
                "the inference module needs at least {} observed frames, got {t}",
                self.config.min_frames()
            );
        }
        if n != topology.nodes {
            candle_core::bail!(
                "keypoints of {n} nodes given a graph of {} nodes",
                topology.nodes
            );
        }
        if is_plain_cpu_f32(keypoints)
            && is_plain_cpu_f32(actions)
            && actions.dims() == keypoints.dims()
        {
            if let Some(fused) = self.fused()? {
                return self.forward_fused(fused, topology, keypoints, actions);
            }
        }
        self.forward_candle(topology, keypoints, actions)
    }

    /// [`InferenceModule::forward`] through the fused arrays (same arithmetic, no gradient).
    fn forward_fused(
        &self,
        fused: &FusedInference,
        topology: &Topology,
        keypoints: &Tensor,
        actions: &Tensor,
    ) -> Result<EdgePosterior> {
        let (b, t, n, _) = keypoints.dims4()?;
        let kp: Vec<f32> = keypoints.flatten_all()?.to_vec1()?;
        let act: Vec<f32> = actions.flatten_all()?.to_vec1()?;
        let out = fused.forward(
            topology,
            Tracks {
                batch: b,
                frames: t,
                nodes: n,
                keypoints: &kp,
                actions: &act,
            },
        );
        let (p, device) = (topology.num_pairs(), keypoints.device());
        Ok(EdgePosterior {
            logits: Tensor::from_vec(out.logits, (b, p, self.config.edge_types), device)?,
            param: Tensor::from_vec(out.param, (b, p, 1), device)?,
        })
    }

    /// [`InferenceModule::forward`] as candle ops: differentiable, and what the fused path is
    /// tested against.
    fn forward_candle(
        &self,
        topology: &Topology,
        keypoints: &Tensor,
        actions: &Tensor,
    ) -> Result<EdgePosterior> {
        let (b, t, n, _) = keypoints.dims4()?;
        let e = topology.num_edges();
        let h = self.config.hidden;
        let smoothed = moving_average(keypoints, self.config.smoothing)?;
        let keypoints = &smoothed;
        let skip = self.config.differenced_frames();
        let tf = t - skip;
        let pos = keypoints.narrow(1, skip, tf)?;
        let vel = ((&pos - keypoints.narrow(1, skip - 1, tf)?)? * VELOCITY_SCALE)?;
        let act = (actions.narrow(1, skip, tf)? / ACTION_SCALE)?;
        let (nodes, edges) = if self.config.accelerations {
            let before = keypoints.narrow(1, 0, tf)?;
            let prev = keypoints.narrow(1, 1, tf)?;
            let acc = (((&pos - &prev)? - (&prev - before)?)? * ACCELERATION_SCALE)?;
            let nodes = Tensor::cat(&[&pos, &vel, &acc, &act], D::Minus1)?.reshape((
                b * tf,
                n,
                self.config.node_in(),
            ))?;
            let pos = pos.reshape((b * tf, n, 2))?;
            let vel = vel.reshape((b * tf, n, 2))?;
            let acc = acc.reshape((b * tf, n, 2))?;
            let edges = Tensor::cat(
                &[
                    &edge_features(topology, &pos, &vel)?,
                    &acceleration_features(topology, &pos, &acc)?,
                ],
                D::Minus1,
            )?;
            (nodes, edges)
        } else {
            let nodes = Tensor::cat(&[&pos, &vel, &act], D::Minus1)?.reshape((
                b * tf,
                n,
                self.config.node_in(),
            ))?;
            let pos = pos.reshape((b * tf, n, 2))?;
            let vel = vel.reshape((b * tf, n, 2))?;
            (nodes, edge_features(topology, &pos, &vel)?)
        };
        let (node_h, edge_h) =
            self.frame_graph
                .forward(topology, &nodes, &edges, &EdgeTypes::Single)?;
        // Temporal aggregation per edge: [B*E, T', H].
        let mut x = edge_h
            .reshape((b, tf, e, h))?
            .permute((0, 2, 1, 3))?
            .reshape((b * e, tf, h))?;
        for layer in &self.temporal {
            x = layer.forward_windows(&x, self.config.kernel)?.relu()?;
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
        let mut param = self
            .param_head
            .forward(&topology.at_pairs(&topology.symmetrise(&param_m)?)?)?;
        if let Some(offset) = self.config.param_offset {
            let mean_distance = topology.at_pairs(&mean_distances(topology, keypoints)?)?;
            param = (mean_distance + (param.tanh()? * offset)?)?;
        }
        Ok(EdgePosterior { logits, param })
    }
}

/// Each directed edge's distance averaged over the frames of `keypoints` `[B, T, N, 2]`:
/// `[B, E, 1]`.
fn mean_distances(topology: &Topology, keypoints: &Tensor) -> Result<Tensor> {
    let (b, t, n, _) = keypoints.dims4()?;
    let (pr, ps) = topology.ends(&keypoints.reshape((b * t, n, 2))?)?;
    let dist = lengths(&(ps - pr)?)?;
    dist.reshape((b, t, topology.num_edges(), 1))?.mean(1)
}

/// Per-edge acceleration features of one frame: sender minus receiver acceleration (2) and its
/// component along the receiver-to-sender direction (1), where a spring or rod acts.
/// `pos`, `acc`: `[B, N, 2]`.
fn acceleration_features(topology: &Topology, pos: &Tensor, acc: &Tensor) -> Result<Tensor> {
    let (pr, ps) = topology.ends(pos)?;
    let (ar, as_) = topology.ends(acc)?;
    let d = (ps - pr)?;
    let dist = lengths(&d)?;
    let rel = (as_ - ar)?;
    let radial = (&rel * d.broadcast_div(&dist)?)?.sum_keepdim(D::Minus1)?;
    Tensor::cat(&[&rel, &radial], D::Minus1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{DType, Device};
    use candle_nn::VarMap;

    #[test]
    fn older_configs_without_accelerations_keep_their_shapes() {
        let old: InferenceConfig = serde_json::from_str(
            r#"{"hidden": 8, "edge_types": 3, "kernel": 5, "temporal_layers": 2, "steps": 1}"#,
        )
        .unwrap();
        assert!(!old.accelerations);
        assert_eq!(old.min_frames(), 10);
        assert_eq!(old.param_offset, None);
        let new = InferenceConfig {
            accelerations: true,
            ..old
        };
        assert_eq!(new.min_frames(), 11);
        // Both run on their minimum number of frames and give one posterior per pair.
        let dev = Device::Cpu;
        for cfg in [old, new] {
            let varmap = VarMap::new();
            let vb = VarBuilder::from_varmap(&varmap, DType::F32, &dev);
            let m = InferenceModule::new(cfg, vb).unwrap();
            let topo = Topology::new(4, &dev).unwrap();
            let t = cfg.min_frames();
            let kp = Tensor::randn(0f32, 0.3, (2, t, 4, 2), &dev).unwrap();
            let post = m.forward(&topo, &kp, &kp.zeros_like().unwrap()).unwrap();
            assert_eq!(post.logits.dims(), &[2, 6, 3]);
            assert_eq!(post.param.dims(), &[2, 6, 1]);
            let short = kp.narrow(1, 0, t - 1).unwrap();
            assert!(m.forward(&topo, &short, &short).is_err());
        }
    }

    /// A module of constant weights (a loaded checkpoint: the forward pass on plain arrays)
    /// gives the posterior of the same module as variables (candle's differentiable ops), on
    /// every instruction set the CPU has, with and without accelerations, smoothing and a
    /// bounded parameter, on inputs small enough for one thread and large enough to split.
    #[test]
    fn constant_weights_give_the_posterior_of_the_variables() {
        let dev = Device::Cpu;
        let ball = crate::model::discovery::CausalConfig::ball().inference;
        let older = InferenceConfig {
            accelerations: false,
            smoothing: 2,
            param_offset: None,
            steps: 1,
            ..ball
        };
        let smoothed = InferenceConfig {
            smoothing: 1,
            ..ball
        };
        let isas = [
            vcdn_kernels::Isa::Avx512,
            vcdn_kernels::Isa::Avx2,
            vcdn_kernels::Isa::Scalar,
        ];
        for (c, cfg) in [ball, older, smoothed].into_iter().enumerate() {
            let varmap = VarMap::new();
            let trained =
                InferenceModule::new(cfg, VarBuilder::from_varmap(&varmap, DType::F32, &dev))
                    .unwrap();
            crate::model::graph::seeded_linear_init(&varmap, 9 + c as u64).unwrap();
            let constants = crate::model::graph::constant_weights(&varmap);
            let loaded =
                InferenceModule::new(cfg, VarBuilder::from_tensors(constants, DType::F32, &dev))
                    .unwrap();
            assert!(trained.fused().unwrap().is_none());
            let mut fused = loaded.fused().unwrap().expect("constant weights").clone();
            for (b, t, n) in [(2, 40, 5), (1, cfg.min_frames(), 4), (3, 30, 3)] {
                let topo = Topology::new(n, &dev).unwrap();
                let kp = Tensor::randn(0f32, 0.4, (b, t, n, 2), &dev).unwrap();
                let act = Tensor::randn(0f32, 300.0, (b, t, n, 2), &dev).unwrap();
                let want = trained.forward(&topo, &kp, &act).unwrap();
                assert!(want.logits.track_op());
                let default = loaded.forward(&topo, &kp, &act).unwrap();
                assert!(!default.logits.track_op());
                let mut runs = vec![default];
                for isa in isas.into_iter().filter(|i| i.supported()) {
                    fused.isa = isa;
                    runs.push(loaded.forward_fused(&fused, &topo, &kp, &act).unwrap());
                }
                for got in &runs {
                    assert_eq!(got.logits.dims(), want.logits.dims());
                    assert_eq!(got.param.dims(), want.param.dims());
                    for (a, b) in [(&got.logits, &want.logits), (&got.param, &want.param)] {
                        let scale = b
                            .abs()
                            .unwrap()
                            .max_all()
                            .unwrap()
                            .to_scalar::<f32>()
                            .unwrap();
                        let diff = (a - b).unwrap().abs().unwrap().max_all().unwrap();
                        let diff = diff.to_scalar::<f32>().unwrap();
                        assert!(
                            diff <= 1e-4 * (1.0 + scale),
                            "config {c}: {diff} of {scale}"
                        );
                    }
                }
            }
        }
    }
}
