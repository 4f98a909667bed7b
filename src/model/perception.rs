//! Perception: Transporter keypoints (Kulkarni et al. 2019) as V-CDN uses them.
//!
//! Two CNNs share one body of five blocks (conv, BatchNorm, LeakyReLU 0.2):
//! `k7 s1 (3->nf)`, `k5 s1 (nf->nf)`, `k4 s2 (nf->2nf)`, `k3 s1 (2nf->2nf)`, `k4 s2 (2nf->4nf)`,
//! taking a 64x64 image to a 16x16 map. The feature extractor's map is `F`; the keypoint
//! detector adds a 1x1 conv to `K` heatmap logits `h_k`, and each keypoint is the expected
//! position under a spatial softmax:
//!
//! `p_k = sum_ij softmax(h_k)_ij (x_j, y_i)`, with `x`, `y` = linspace(-1, 1) along columns, rows.
//!
//! Keypoints become Gaussian heatmaps `H_k(u) = exp(-|u - p_k|^2 inv_std^2)`, summed over `k`.
//! Transport moves the target's features at its keypoints into the source's feature map:
//!
//! `F_mix = F_src (1 - H_src) (1 - H_tgt) + H_tgt F_tgt`,
//!
//! and the refiner (`convT k4 s2`, `conv k3`, `convT k4 s2`, `conv k5`, `conv k7`, linear
//! output) decodes `F_mix` into the target image. Loss: `10 * MSE(reconstruction, target)`.
//!
//! Parameter names are the reference's (`feature_extractor.model.0.weight`, ...,
//! `keypoint_predictor.model.15.bias`, `keypoint_predictor.integrater.pos_x`,
//! `refiner.model.12.bias`), so the released checkpoints load unchanged.

use candle_core::Var;
use candle_core::{Device, Module, Result, Tensor, D};
use candle_nn::{Init, VarBuilder};
use serde::{Deserialize, Serialize};

use vcdn_kernels as kernels;

/// Architecture of a Transporter.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct PerceptionConfig {
    /// Number of keypoints `K`.
    pub num_keypoints: usize,
    /// Base width `nf` of the CNNs.
    pub nf: usize,
    /// Inverse standard deviation of the Gaussian heatmaps (in [-1, 1] units).
    pub inv_std: f64,
    /// Side of the square model input in pixels (64 in the reference).
    pub image_size: usize,
}

impl PerceptionConfig {
    /// The reference's Multi-Body (Ball) model.
    pub fn ball() -> Self {
        PerceptionConfig {
            num_keypoints: 5,
            nf: 16,
            inv_std: 10.0,
            image_size: 64,
        }
    }

    /// The reference's Fabric (Cloth) model.
    pub fn cloth() -> Self {
        PerceptionConfig {
            num_keypoints: 10,
            nf: 32,
            inv_std: 10.0,
            image_size: 64,
        }
    }

    /// Side of the feature map and heatmaps (`image_size / 4`).
    pub fn map_size(&self) -> usize {
        self.image_size / 4
    }

    /// Floating-point operations of the convolutions (2 per multiply-add; BatchNorm,
    /// activations and the spatial softmax are not counted): `(detection of one frame, one
    /// training pair)`. A training pair runs both CNNs on the source and the target and the
    /// refiner once; its backward pass costs a weight gradient and an input gradient per
    /// convolution (each as many operations as the forward), except the input gradients of
    /// the first layers, which nothing needs.
    pub fn conv_flops(&self) -> (f64, f64) {
        let (nf, k, s) = (self.nf, self.num_keypoints, self.image_size);
        // (cin, cout, kernel side, pixels the kernel is applied at: output pixels of a
        // convolution, input pixels of a transposed one)
        let conv = |cin: usize, cout: usize, ks: usize, pixels: usize| {
            2.0 * (cin * cout * ks * ks * pixels) as f64
        };
        let (p1, p2, p4) = (s * s, (s / 2) * (s / 2), (s / 4) * (s / 4));
        let first = conv(3, nf, 7, p1);
        let encoder = first
            + conv(nf, nf, 5, p1)
            + conv(nf, 2 * nf, 4, p2)
            + conv(2 * nf, 2 * nf, 3, p2)
            + conv(2 * nf, 4 * nf, 4, p4);
        let detector = encoder + conv(4 * nf, k, 1, p4);
        let refiner = conv(4 * nf, 4 * nf, 4, p4)
            + conv(4 * nf, 2 * nf, 3, p2)
            + conv(2 * nf, 2 * nf, 4, p2)
            + conv(2 * nf, nf, 5, p1)
            + conv(nf, 3, 7, p1);
        let forward = 2.0 * (encoder + detector) + refiner;
        (detector, 3.0 * forward - 4.0 * first)
    }

    /// Checks the configuration.
    pub fn validate(&self) -> std::result::Result<(), String> {
        if !(1..=MAX_KEYPOINTS).contains(&self.num_keypoints) || !(1..=MAX_NF).contains(&self.nf) {
            return Err(format!(
                "num_keypoints must be 1..={MAX_KEYPOINTS} and nf 1..={MAX_NF}, got {} and {}",
                self.num_keypoints, self.nf
            ));
        }
        if !(8..=MAX_IMAGE_SIZE).contains(&self.image_size) || !self.image_size.is_multiple_of(4) {
            return Err(format!(
                "image_size must be a multiple of 4 from 8 to {MAX_IMAGE_SIZE}, got {}",
                self.image_size
            ));
        }
        if !(self.inv_std.is_finite() && self.inv_std > 0.0 && self.inv_std <= 1000.0) {
            return Err(format!(
                "inv_std must be a number in (0, 1000], got {}",
                self.inv_std
            ));
        }
        Ok(())
    }
}

/// The most keypoints a perception model may have.
pub const MAX_KEYPOINTS: usize = 64;
/// The widest base width of the CNNs.
pub const MAX_NF: usize = 512;
/// The largest model input (pixels per side).
pub const MAX_IMAGE_SIZE: usize = 1024;

const BN_EPS: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;
const LEAKY_SLOPE: f64 = 0.2;

thread_local! {
    /// The momentum of running-statistics updates made on this thread.
    static MOMENTUM_NOW: std::cell::Cell<f64> = const { std::cell::Cell::new(BN_MOMENTUM) };
}

/// Runs `f` with every training-mode BatchNorm on this thread updating its running statistics
/// at `momentum` instead of 0.1 (`1.0` replaces them with the batch's). Used to re-estimate the
/// statistics as exact averages over many batches (see
/// `train::perception::PerceptionRun::recalibrate_batch_norm`).
pub fn with_batch_norm_momentum<T>(momentum: f64, f: impl FnOnce() -> T) -> T {
    struct Restore(f64);
    impl Drop for Restore {
        fn drop(&mut self) {
            MOMENTUM_NOW.with(|m| m.set(self.0));
        }
    }
    let _restore = Restore(MOMENTUM_NOW.with(|m| m.replace(momentum)));
    f()
}

/// `max(x, 0.2 x)`.
pub fn leaky_relu(x: &Tensor) -> Result<Tensor> {
    x.maximum(&(x * LEAKY_SLOPE)?)
}

/// One convolution (plain or transposed) with its parameters.
#[derive(Debug, Clone)]
pub struct Conv {
    /// `[cout, cin, k, k]`, or `[cin, cout, k, k]` when transposed (PyTorch's layouts).
    pub weight: Tensor,
    /// `[cout]`.
    pub bias: Tensor,
    /// Stride along both axes.
    pub stride: usize,
    /// Zero padding on every side: 1 for the 4x4 kernels, `(k - 1) / 2` otherwise.
    pub padding: usize,
    /// Whether this is a transposed convolution (the refiner's upsampling).
    pub transposed: bool,
}

impl Conv {
    /// Loads or initialises `{prefix}.weight` and `{prefix}.bias` (PyTorch's default
    /// uniform initialisation bound `1 / sqrt(fan_in)`).
    pub fn new(
        vb: VarBuilder,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        transposed: bool,
    ) -> Result<Self> {
        let padding = if k == 4 { 1 } else { (k - 1) / 2 };
        let (shape, fan_in) = if transposed {
            ((cin, cout, k, k), cout * k * k)
        } else {
            ((cout, cin, k, k), cin * k * k)
        };
        let bound = 1.0 / (fan_in as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        let weight = vb.get_with_hints(shape, "weight", init)?;
        let bias = vb.get_with_hints(cout, "bias", init)?;
        Ok(Conv {
            weight,
            bias,
            stride,
            padding,
            transposed,
        })
    }
}

impl Conv {
    /// The same convolution on detached copies of its weights: no gradient flows into them
    /// and ops on them record no graph.
    pub fn detached(&self) -> Conv {
        Conv {
            weight: self.weight.detach(),
            bias: self.bias.detach(),
            ..self.clone()
        }
    }

    /// `leaky_relu(self.forward(x))` in one op, for inference (no backward).
    pub fn forward_leaky_inference(&self, x: &Tensor) -> Result<Tensor> {
        kernels::conv_leaky_inference(
            x,
            &self.weight,
            &self.bias,
            self.stride,
            self.padding,
            self.transposed,
            LEAKY_SLOPE as f32,
        )
    }
}

impl Module for Conv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if self.transposed {
            kernels::conv_transpose2d(x, &self.weight, Some(&self.bias), self.stride, self.padding)
        } else {
            kernels::conv2d(x, &self.weight, Some(&self.bias), self.stride, self.padding)
        }
    }
}

/// BatchNorm2d (eps 1e-5, momentum 0.1) with its parameters and running statistics, run by
/// the fused BatchNorm + LeakyReLU ops of [`vcdn_kernels::norm`].
#[derive(Debug, Clone)]
pub struct Norm {
    /// `[C]` scale (PyTorch's `weight`).
    pub gamma: Tensor,
    /// `[C]` shift (PyTorch's `bias`).
    pub beta: Tensor,
    /// `[C]` running mean, updated in training mode (a variable of the `VarMap`, so it is saved
    /// with the weights).
    pub running_mean: Var,
    /// `[C]` running variance, updated and saved likewise.
    pub running_var: Var,
}

impl Norm {
    /// Loads or initialises `{vb}.weight`, `.bias`, `.running_mean`, `.running_var`.
    pub fn new(vb: VarBuilder, channels: usize) -> Result<Self> {
        let gamma = vb.get_with_hints(channels, "weight", Init::Const(1.0))?;
        let beta = vb.get_with_hints(channels, "bias", Init::Const(0.0))?;
        // Variables of a VarMap are shared, so the running statistics are saved with the weights.
        let running_mean =
            Var::from_tensor(&vb.get_with_hints(channels, "running_mean", Init::Const(0.0))?)?;
        let running_var =
            Var::from_tensor(&vb.get_with_hints(channels, "running_var", Init::Const(1.0))?)?;
        Ok(Norm {
            gamma,
            beta,
            running_mean,
            running_var,
        })
    }

    /// `leaky(BatchNorm(x))`: batch statistics (and a running-statistics update) in training,
    /// running statistics in evaluation.
    pub fn forward_leaky(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if !train {
            return kernels::batch_norm_leaky_eval(
                x,
                &self.gamma,
                &self.beta,
                self.running_mean.as_tensor(),
                self.running_var.as_tensor(),
                BN_EPS,
                LEAKY_SLOPE,
            );
        }
        let (y, mean, var) =
            kernels::batch_norm_leaky_train(x, &self.gamma, &self.beta, BN_EPS, LEAKY_SLOPE)?;
        let momentum = MOMENTUM_NOW.with(|m| m.get());
        for (running, batch) in [(&self.running_mean, mean), (&self.running_var, var)] {
            let updated = ((running.as_tensor() * (1.0 - momentum))? + (batch * momentum)?)?;
            running.set(&updated)?;
        }
        Ok(y)
    }
}

/// Conv, BatchNorm, LeakyReLU: modules `{3i}`, `{3i+1}` and `{3i+2}` of a reference
/// `nn.Sequential` (the LeakyReLU has no parameters).
#[derive(Debug, Clone)]
pub struct ConvBlock {
    /// The convolution (module `{3i}`).
    pub conv: Conv,
    /// Its BatchNorm (module `{3i+1}`).
    pub norm: Norm,
    /// The folded convolution, precomputed by [`Transporter::freeze`] for inference-only models.
    frozen: Option<Conv>,
}

impl ConvBlock {
    fn new(
        vb: &VarBuilder,
        index: usize,
        cin: usize,
        cout: usize,
        k: usize,
        stride: usize,
        transposed: bool,
    ) -> Result<Self> {
        let conv = Conv::new(vb.pp(index), cin, cout, k, stride, transposed)?;
        let norm = Norm::new(vb.pp(index + 1), cout)?;
        Ok(ConvBlock {
            conv,
            norm,
            frozen: None,
        })
    }

    fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        if train {
            self.norm.forward_leaky(&self.conv.forward(x)?, true)
        } else {
            match &self.frozen {
                Some(conv) => conv.forward_leaky_inference(x),
                None => leaky_relu(&self.folded()?.forward(x)?),
            }
        }
    }

    /// The convolution with evaluation-mode BatchNorm folded into it:
    /// `w' = w s`, `b' = (b - mean) s + beta`, `s = gamma / sqrt(var + eps)` per output channel.
    /// Recomputed on every call (it is cheap next to the convolution), so it never goes stale
    /// while the weights train.
    pub fn folded(&self) -> Result<Conv> {
        let n = &self.norm;
        let scale = n
            .gamma
            .broadcast_div(&(n.running_var.as_tensor() + BN_EPS)?.sqrt()?)?;
        let bias = ((&self.conv.bias - n.running_mean.as_tensor())? * &scale)?.add(&n.beta)?;
        let c = scale.dim(0)?;
        // Output channels are dim 0 of a conv weight, dim 1 of a transposed conv's.
        let shape = if self.conv.transposed {
            (1, c, 1, 1)
        } else {
            (c, 1, 1, 1)
        };
        let weight = self.conv.weight.broadcast_mul(&scale.reshape(shape)?)?;
        Ok(Conv {
            weight,
            bias,
            ..self.conv.clone()
        })
    }
}

/// The shared CNN body: 64x64x3 -> 16x16x4nf.
#[derive(Debug, Clone)]
pub struct Encoder {
    /// The five blocks, input first.
    pub blocks: Vec<ConvBlock>,
}

impl Encoder {
    /// Builds `{vb}.{0,1,3,4,...,12,13}` (`vb` is a reference module's `model`).
    pub fn new(vb: &VarBuilder, nf: usize) -> Result<Self> {
        let specs = [
            (3, nf, 7, 1),
            (nf, nf, 5, 1),
            (nf, 2 * nf, 4, 2),
            (2 * nf, 2 * nf, 3, 1),
            (2 * nf, 4 * nf, 4, 2),
        ];
        let blocks = specs
            .iter()
            .enumerate()
            .map(|(i, &(cin, cout, k, s))| ConvBlock::new(vb, 3 * i, cin, cout, k, s, false))
            .collect::<Result<_>>()?;
        Ok(Encoder { blocks })
    }

    /// `[B, 3, S, S] -> [B, 4nf, S/4, S/4]`.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.blocks
            .iter()
            .try_fold(x.clone(), |h, b| b.forward_t(&h, train))
    }
}

/// Heatmap logits and their spatial-softmax expectation.
#[derive(Debug, Clone)]
pub struct KeypointDetector {
    /// The CNN body (its own weights; the feature extractor's architecture).
    pub encoder: Encoder,
    /// The 1x1 convolution from `4nf` channels to the `K` heatmap logits (module 15).
    pub head: Conv,
    /// `[h*w]` x coordinate of every heatmap cell (row-major), linspace(-1, 1) along columns.
    pub pos_x: Tensor,
    /// `[h*w]` y coordinate of every heatmap cell, linspace(-1, 1) along rows.
    pub pos_y: Tensor,
}

/// The reference's `integrater.pos_x` and `pos_y` buffers for an `n x n` map.
pub fn position_grid(n: usize, device: &Device) -> Result<(Tensor, Tensor)> {
    let lin: Vec<f32> = (0..n)
        .map(|i| {
            if n == 1 {
                0.0
            } else {
                -1.0 + 2.0 * i as f32 / (n - 1) as f32
            }
        })
        .collect();
    let xs: Vec<f32> = (0..n * n).map(|k| lin[k % n]).collect();
    let ys: Vec<f32> = (0..n * n).map(|k| lin[k / n]).collect();
    Ok((
        Tensor::from_vec(xs, n * n, device)?,
        Tensor::from_vec(ys, n * n, device)?,
    ))
}

impl KeypointDetector {
    fn new(vb: &VarBuilder, cfg: &PerceptionConfig) -> Result<Self> {
        let encoder = Encoder::new(&vb.pp("model"), cfg.nf)?;
        let head = Conv::new(
            vb.pp("model").pp(15),
            4 * cfg.nf,
            cfg.num_keypoints,
            1,
            1,
            false,
        )?;
        let cells = cfg.map_size() * cfg.map_size();
        let grid = vb.pp("integrater");
        let (pos_x, pos_y) = if grid.contains_tensor("pos_x") {
            (grid.get(cells, "pos_x")?, grid.get(cells, "pos_y")?)
        } else {
            position_grid(cfg.map_size(), vb.device())?
        };
        Ok(KeypointDetector {
            encoder,
            head,
            pos_x,
            pos_y,
        })
    }

    /// Heatmap logits `[B, K, h, w]`.
    pub fn heatmap_logits(&self, x: &Tensor, train: bool) -> Result<Tensor> {
        self.head.forward(&self.encoder.forward_t(x, train)?)
    }

    /// Keypoints `[B, K, 2]` (x, y in [-1, 1]) and the softmax heatmaps `[B, K, h*w]`.
    pub fn keypoints_and_softmax(&self, x: &Tensor, train: bool) -> Result<(Tensor, Tensor)> {
        let logits = self.heatmap_logits(x, train)?;
        let (b, k, h, w) = logits.dims4()?;
        let prob = candle_nn::ops::softmax(&logits.reshape((b, k, h * w))?, D::Minus1)?;
        let kx = prob.broadcast_mul(&self.pos_x)?.sum_keepdim(D::Minus1)?;
        let ky = prob.broadcast_mul(&self.pos_y)?.sum_keepdim(D::Minus1)?;
        Ok((Tensor::cat(&[kx, ky], D::Minus1)?, prob))
    }
}

/// The whole Transporter.
#[derive(Debug, Clone)]
pub struct Transporter {
    /// The architecture.
    pub config: PerceptionConfig,
    /// The CNN whose features are transported (`feature_extractor.model.*`).
    pub feature_extractor: Encoder,
    /// The keypoint detector (`keypoint_predictor.*`).
    pub keypoint_predictor: KeypointDetector,
    /// The refiner's four blocks (transposed conv, conv, transposed conv, conv), which decode the
    /// mixed features toward the image.
    pub refiner_blocks: Vec<ConvBlock>,
    /// The refiner's last convolution, `k7` to 3 channels with a linear output
    /// (`refiner.model.12`).
    pub refiner_out: Conv,
    /// `[h]` linspace(-1, 1), for the Gaussian heatmaps.
    grid: Tensor,
    /// How [`Transporter::detect`] refines its keypoints to sub-pixel precision in the
    /// dynamics' coordinates (None: the detector's keypoints as they are).
    pub subpixel: Option<super::subpixel::Subpixel>,
}

impl Transporter {
    /// Builds the network; `vb` either holds the weights (inference) or backs a `VarMap` (training).
    pub fn new(config: PerceptionConfig, vb: VarBuilder) -> Result<Self> {
        config.validate().map_err(candle_core::Error::Msg)?;
        let nf = config.nf;
        let feature_extractor = Encoder::new(&vb.pp("feature_extractor").pp("model"), nf)?;
        let keypoint_predictor = KeypointDetector::new(&vb.pp("keypoint_predictor"), &config)?;
        let rvb = vb.pp("refiner").pp("model");
        let refiner_blocks = vec![
            ConvBlock::new(&rvb, 0, 4 * nf, 4 * nf, 4, 2, true)?,
            ConvBlock::new(&rvb, 3, 4 * nf, 2 * nf, 3, 1, false)?,
            ConvBlock::new(&rvb, 6, 2 * nf, 2 * nf, 4, 2, true)?,
            ConvBlock::new(&rvb, 9, 2 * nf, nf, 5, 1, false)?,
        ];
        let refiner_out = Conv::new(rvb.pp(12), nf, 3, 7, 1, false)?;
        let n = config.map_size();
        let (lin, _) = position_grid(n, vb.device())?;
        let grid = lin.narrow(0, 0, n)?;
        Ok(Transporter {
            config,
            feature_extractor,
            keypoint_predictor,
            refiner_blocks,
            refiner_out,
            grid,
            subpixel: None,
        })
    }

    /// Precomputes every block's BatchNorm-folded convolution, for a model that will only run
    /// in evaluation mode (a loaded checkpoint); a model that trains must not be frozen.
    ///
    /// The folded weights and the heads are detached: the running statistics are variables
    /// (so that training saves them), and without this every detection would build a
    /// backward graph, hold each layer's activations until its output is dropped, and hand
    /// the graph networks an input that "needs gradients", which sends them down candle's
    /// differentiable path instead of the fused one (a graph from 100 detected frames took
    /// 9-12 ms instead of 2-3 ms that way).
    pub fn freeze(&mut self) -> Result<()> {
        let blocks = self
            .feature_extractor
            .blocks
            .iter_mut()
            .chain(self.keypoint_predictor.encoder.blocks.iter_mut())
            .chain(self.refiner_blocks.iter_mut());
        for block in blocks {
            block.frozen = Some(block.folded()?.detached());
        }
        self.keypoint_predictor.head = self.keypoint_predictor.head.detached();
        self.refiner_out = self.refiner_out.detached();
        Ok(())
    }

    /// Keypoints `[B, K, 2]` of preprocessed images `[B, 3, S, S]` (evaluation mode).
    pub fn keypoints(&self, images: &Tensor) -> Result<Tensor> {
        Ok(self
            .keypoint_predictor
            .keypoints_and_softmax(images, false)?
            .0)
    }

    /// Gaussian heatmaps `[B, K, h, w]` of keypoints `[B, K, 2]`.
    pub fn gaussian_heatmaps(&self, keypoints: &Tensor) -> Result<Tensor> {
        let (b, k, _) = keypoints.dims3()?;
        let n = self.config.map_size();
        let mu_x = keypoints.narrow(2, 0, 1)?.reshape((b, k, 1, 1))?;
        let mu_y = keypoints.narrow(2, 1, 1)?.reshape((b, k, 1, 1))?;
        let gx = self
            .grid
            .reshape((1, 1, 1, n))?
            .broadcast_sub(&mu_x)?
            .sqr()?;
        let gy = self
            .grid
            .reshape((1, 1, n, 1))?
            .broadcast_sub(&mu_y)?
            .sqr()?;
        let dist = (gx.broadcast_add(&gy)? * (self.config.inv_std * self.config.inv_std))?;
        dist.neg()?.exp()
    }

    /// Decodes mixed features `[B, 4nf, h, w]` into an image `[B, 3, S, S]`.
    pub fn refine(&self, features: &Tensor, train: bool) -> Result<Tensor> {
        let h = self
            .refiner_blocks
            .iter()
            .try_fold(features.clone(), |h, b| b.forward_t(&h, train))?;
        self.refiner_out.forward(&h)
    }

    /// Reconstructs `target` from `source` (both `[B, 3, S, S]`): features and keypoints of both
    /// images are computed in one batch, as the reference does (BatchNorm sees both).
    /// Returns the reconstruction and the keypoints of source and target.
    pub fn reconstruct(
        &self,
        source: &Tensor,
        target: &Tensor,
        train: bool,
    ) -> Result<Reconstruction> {
        let b = source.dim(0)?;
        let both = Tensor::cat(&[source, target], 0)?;
        let features = self.feature_extractor.forward_t(&both, train)?;
        let (keypoints, _) = self
            .keypoint_predictor
            .keypoints_and_softmax(&both, train)?;
        let heat = self.gaussian_heatmaps(&keypoints)?.sum_keepdim(1)?;
        let (f_src, f_tgt) = (features.narrow(0, 0, b)?, features.narrow(0, b, b)?);
        let (h_src, h_tgt) = (heat.narrow(0, 0, b)?, heat.narrow(0, b, b)?);
        let keep = h_src
            .affine(-1.0, 1.0)?
            .broadcast_mul(&h_tgt.affine(-1.0, 1.0)?)?;
        let mixed = (f_src.broadcast_mul(&keep)? + f_tgt.broadcast_mul(&h_tgt)?)?;
        let output = self.refine(&mixed, train)?;
        Ok(Reconstruction {
            output,
            source_keypoints: keypoints.narrow(0, 0, b)?,
            target_keypoints: keypoints.narrow(0, b, b)?,
        })
    }

    /// The reference loss, `10 * MSE(reconstruction, target)`.
    pub fn loss(output: &Tensor, target: &Tensor) -> Result<Tensor> {
        (output - target)?.sqr()?.mean_all()? * 10.0
    }
}

/// What [`Transporter::reconstruct`] returns.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    /// `[B, 3, S, S]`.
    pub output: Tensor,
    /// `[B, K, 2]`.
    pub source_keypoints: Tensor,
    /// `[B, K, 2]`.
    pub target_keypoints: Tensor,
}

/// What perception finds in a video: the one detection path of vcdn (tracks, caches, the
/// inspection pipeline, `vcdn keypoints`, evaluation and figures all detect through it).
#[derive(Debug, Clone)]
pub struct Detections {
    /// `keypoints[t][k]`: x, y in [-1, 1] (x rightward, y downward).
    pub keypoints: Vec<Vec<[f32; 2]>>,
    /// Per frame, the softmax heatmaps `[K, h*w]` (when asked for).
    pub heatmaps: Option<Vec<Tensor>>,
    /// `spread[t][k]`: the spatial standard deviation of keypoint `k`'s softmax heatmap
    /// (`sqrt(var x + var y)`, normalised units): small for a keypoint on an object, large for
    /// one whose heatmap finds nothing to sit on (a keypoint more than there are objects).
    pub spread: Vec<Vec<f32>>,
    /// `recovered[t][k]`: keypoint `k`'s heatmap lost its object in frame `t` (spread above
    /// [`LOST_KEYPOINT_SPREAD`]) but the sub-pixel step found the object again by its colour
    /// ([`super::subpixel::Subpixel::refine_video`]): its position is seen, not lost. All
    /// false without that step.
    pub recovered: Vec<Vec<bool>>,
}

/// A keypoint whose heatmap spreads wider than this (median over an episode's frames,
/// normalised units) has found no object to sit on. Measured with the shipped Ball
/// perception (5 keypoints) on 3- and 4-ball videos: keypoints on a ball 0.21-0.30, the
/// keypoints left over 0.63-0.89.
pub const UNUSED_KEYPOINT_SPREAD: f32 = 0.45;

/// A keypoint whose heatmap spreads wider than this in one frame has lost its object there
/// (mostly a ball at or beyond the picture's edge): measured with the shipped Ball perception
/// on the 50 validation episodes of seed 31 (37,500 keypoint frames), a keypoint lands more
/// than 0.1 units from its ball in 1% of the frames with a spread up to 0.35, 7% at 0.35-0.4,
/// 31% at 0.4-0.45, 53% at 0.45-0.5 and 95-100% above 0.6. The same bound as
/// [`UNUSED_KEYPOINT_SPREAD`]: lost in most frames is unused.
pub const LOST_KEYPOINT_SPREAD: f32 = UNUSED_KEYPOINT_SPREAD;

/// Frames per forward pass of [`Transporter::detect`]: large enough to keep the GEMMs busy,
/// small enough to keep a batch's activations in a few tens of megabytes.
pub const DETECT_BATCH: usize = 64;

impl Transporter {
    /// Detects keypoints (and, with `heatmaps`, keeps the softmax heatmaps) on every frame,
    /// [`DETECT_BATCH`] frames per forward pass in evaluation mode, then refines them where
    /// [`Transporter::subpixel`] says how; `on_frames` is told how
    /// many frames each batch finished (for progress). Batches always start at the first frame,
    /// so the same video gives the same keypoints whichever command detects them.
    pub fn detect(
        &self,
        frames: &[image::RgbImage],
        heatmaps: bool,
        device: &Device,
        on_frames: &mut dyn FnMut(usize),
    ) -> crate::Result<Detections> {
        self.detect_then(frames, heatmaps, self.subpixel.as_ref(), device, on_frames)
    }

    /// [`Transporter::detect`] without the sub-pixel refinement or heatmaps: the detector's
    /// own keypoints (what a refinement is fitted on).
    pub fn detect_unrefined(
        &self,
        frames: &[image::RgbImage],
        device: &Device,
    ) -> crate::Result<Detections> {
        self.detect_then(frames, false, None, device, &mut |_| ())
    }

    fn detect_then(
        &self,
        frames: &[image::RgbImage],
        heatmaps: bool,
        subpixel: Option<&super::subpixel::Subpixel>,
        device: &Device,
        on_frames: &mut dyn FnMut(usize),
    ) -> crate::Result<Detections> {
        let mut keypoints = Vec::with_capacity(frames.len());
        let mut spread = Vec::with_capacity(frames.len());
        let mut maps = heatmaps.then(|| Vec::with_capacity(frames.len()));
        let predictor = &self.keypoint_predictor;
        for chunk in frames.chunks(DETECT_BATCH) {
            crate::interrupt::check()?;
            let x = preprocess(chunk, self.config.image_size, device)?;
            let (kp, prob) = self.keypoint_predictor.keypoints_and_softmax(&x, false)?;
            let kp: Vec<Vec<Vec<f32>>> = kp.to_vec3()?;
            if kp.iter().flatten().flatten().any(|v| !v.is_finite()) {
                return Err(crate::Error::internal(
                    "the perception model gave non-finite keypoints",
                ));
            }
            // E[x^2] + E[y^2] - |E[x, y]|^2 per keypoint.
            let second = (prob.broadcast_mul(&predictor.pos_x.sqr()?)?
                + prob.broadcast_mul(&predictor.pos_y.sqr()?)?)?
            .sum(D::Minus1)?
            .to_vec2::<f32>()?;
            spread.extend(second.iter().zip(&kp).map(|(m2, f)| {
                m2.iter()
                    .zip(f)
                    .map(|(m2, p)| (m2 - p[0] * p[0] - p[1] * p[1]).max(0.0).sqrt())
                    .collect::<Vec<f32>>()
            }));
            keypoints.extend(
                kp.into_iter()
                    .map(|f| f.into_iter().map(|p| [p[0], p[1]]).collect::<Vec<_>>()),
            );
            if let Some(maps) = &mut maps {
                for t in 0..chunk.len() {
                    maps.push(prob.get(t)?);
                }
            }
            on_frames(chunk.len());
        }
        let mut recovered: Vec<Vec<bool>> = spread.iter().map(|f| vec![false; f.len()]).collect();
        if let Some(subpixel) = subpixel {
            (keypoints, recovered) =
                subpixel.refine_video(frames, &keypoints, &spread, LOST_KEYPOINT_SPREAD);
        }
        Ok(Detections {
            keypoints,
            heatmaps: maps,
            spread,
            recovered,
        })
    }
}

/// Turns frames into model input `[B, 3, S, S]`: antialiased bilinear resize to `size`
/// (a triangle filter whose support widens with the downscale factor, like PIL's bilinear),
/// then `(v / 255 - 0.5) / 0.5`.
///
/// Frames are resized in parallel (a serial resize took a tenth of `vcdn keypoints` on 500
/// frames while the other core waited).
pub fn preprocess(frames: &[image::RgbImage], size: usize, device: &Device) -> Result<Tensor> {
    use rayon::prelude::*;
    let item = 3 * size * size;
    let mut data = vec![0f32; frames.len() * item];
    data.par_chunks_mut(item.max(1))
        .zip(frames.par_iter())
        .for_each(|(out, frame)| {
            for (o, v) in out.iter_mut().zip(model_bytes(frame, size)) {
                *o = normalise_byte(v);
            }
        });
    Tensor::from_vec(data, (frames.len(), 3, size, size), device)
}

/// A frame resized to the model input (antialiased bilinear) as channel-major bytes
/// `[3, size, size]`: the first half of [`preprocess`], for callers that keep frames as bytes.
pub fn model_bytes(frame: &image::RgbImage, size: usize) -> Vec<u8> {
    super::resample::resize_planar(frame, size)
}

/// The reference's input scaling, `(v / 255 - 0.5) / 0.5`.
pub fn normalise_byte(v: u8) -> f32 {
    (v as f32 / 255.0 - 0.5) / 0.5
}

/// Where a keypoint coordinate in [-1, 1] lies across the image, as a fraction in [0, 1] of
/// its width (or height): the keypoint grid spans the centres of the first and last cells of
/// the `map_size`-wide heatmap, not the image edges.
pub fn keypoint_to_image_fraction(p: f64, map_size: usize) -> f64 {
    let n = map_size as f64;
    ((p + 1.0) * 0.5 * (n - 1.0) + 0.5) / n
}

/// Maps keypoint coordinates in [-1, 1] to the pixels of frames `width` x `height`.
#[derive(Debug, Clone, Copy)]
pub struct PixelMap {
    /// Frame width in pixels.
    pub width: u32,
    /// Frame height in pixels.
    pub height: u32,
    /// Heatmap side of the perception model (keypoints are cell centres of that grid).
    pub map_size: usize,
    /// When the keypoints are sub-pixel refined: the map from image coordinates to theirs
    /// (they are drawn where its inverse puts them).
    pub image_to_keypoint: Option<super::subpixel::AxisMap>,
}

impl PixelMap {
    /// The map of `model`'s keypoints onto frames `width` x `height`.
    pub fn of(model: &Transporter, width: u32, height: u32) -> Self {
        PixelMap {
            width,
            height,
            map_size: model.config.map_size(),
            image_to_keypoint: model.subpixel.map(|s| s.image_to_keypoint),
        }
    }

    /// Pixel position of a keypoint in [-1, 1] (0 at the frame's left or top edge).
    pub fn keypoint(&self, p: [f32; 2]) -> [f32; 2] {
        let fraction = |v: f32, axis: usize| match self.image_to_keypoint {
            Some(m) => ((v - m.offset[axis]) / m.scale[axis] + 1.0) as f64 * 0.5,
            None => keypoint_to_image_fraction(v as f64, self.map_size),
        };
        [
            (fraction(p[0], 0) * self.width as f64) as f32,
            (fraction(p[1], 1) * self.height as f64) as f32,
        ]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::DType;
    use candle_nn::VarMap;

    #[test]
    fn a_frozen_model_detects_the_same_keypoints_without_recording_a_graph() -> Result<()> {
        let device = Device::Cpu;
        let vars = VarMap::new();
        let cfg = PerceptionConfig {
            num_keypoints: 3,
            nf: 4,
            inv_std: 10.0,
            image_size: 16,
        };
        let model = Transporter::new(cfg, VarBuilder::from_varmap(&vars, DType::F32, &device))?;
        let x = Tensor::randn(0f32, 1.0, (2, 3, 16, 16), &device)?;
        // Trainable weights: evaluation mode still records the ops for a backward pass.
        let before = model.keypoints(&x)?;
        assert!(before.track_op());
        let mut frozen = model.clone();
        frozen.freeze()?;
        let after = frozen.keypoints(&x)?;
        assert!(
            !after.track_op(),
            "a frozen model's detections need no gradients"
        );
        let diff = (before - &after)?.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(diff < 1e-5, "frozen keypoints differ by {diff}");
        // The model it was cloned from still trains.
        assert!(model.keypoints(&x)?.track_op());
        Ok(())
    }
}
