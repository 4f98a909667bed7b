//! Fast CPU 2-D convolution and transposed convolution (f32) for candle, with autograd.
//!
//! candle's CPU `conv2d` spends most of its time in a scalar im2col copy and its
//! `conv_transpose2d` (which every conv backward goes through) is a direct loop without GEMM.
//! The ops here are candle custom ops (`CustomOp2` without bias, `CustomOp3` with bias) whose
//! forward and backward passes are all "im2col/col2im over a tile of pixels + one GEMM".
//!
//! # Layout and notation
//!
//! Every tensor is NCHW, row-major and contiguous (inputs are made contiguous first). For a
//! convolution write `z: [B, Cz, Hz, Wz]` (input), `w: [Co, Cz, KH, KW]` (the PyTorch `Conv2d`
//! weight), `y: [B, Co, Ho, Wo]` (output), with stride `s`, zero padding `p`,
//! `Ho = (Hz + 2p - KH) / s + 1` (same for `Wo`) and `K = Cz * KH * KW`. Seen as a matrix,
//! `w` is `W[Co x K]` with row-major `K` index `r = (c * KH + i) * KW + j`.
//!
//! # Math
//!
//! For one batch item and a tile `P = [p0, p0 + n)` of at most [`TILE`] output pixels (flat
//! index `oh * Wo + ow`), im2col builds the row-major matrix `col[K x n]`:
//!
//! ```text
//! col[(c, i, j), t] = z[c, oh*s + i - p, ow*s + j - p]   (0 outside the image),  (oh, ow) = pixel p0 + t
//! ```
//!
//! Then, with `dy` the gradient of the loss with respect to `y`:
//!
//! * forward:      `y[:, P]ᵀ = colᵀ · Wᵀ` into a compact `[n x Co]` tile, then written
//!   transposed into `y` with the bias added;
//! * weight grad:  `dWᵀ[K x Co] += col · dy[:, P]ᵀ`, summed over tiles and batch items;
//! * input grad:   `dcol = Wᵀ · dy[:, P]`, then col2im scatter-adds `dcol` back into `dz`
//!   (the exact adjoint of im2col);
//! * bias grad:    `db[c] = Σ_{b, h, w} dy[b, c, h, w]`.
//!
//! (The GEMM orientations were picked by measurement: writing straight into `y`, whose rows
//! are `Ho·Wo` apart, or accumulating `dW` row-major, was 2-3x slower in `gemm`.)
//!
//! A transposed convolution with weight `[Cin, Cout, KH, KW]` (PyTorch `ConvTranspose2d`
//! layout) is the input gradient of the convolution whose weight is that same buffer read as
//! `[Co = Cin, Cz = Cout, KH, KW]`; its output size is `(H - 1) * s - 2p + KH`. Hence:
//!
//! * convT forward     = conv input grad of `x` (GEMM + col2im), bias fused;
//! * convT input grad  = conv forward of `dy` with the same weight;
//! * convT weight grad = conv weight grad with `z = dy` and the "output gradient" `x`.
//!
//! The convolution's own input gradient is the transposed op with an output padding of
//! `(Hz + 2p - KH) % s` so that it reproduces `Hz` exactly.
//!
//! # Stride-1 shortcut
//!
//! At stride 1 (square kernel, `p < KH`) the input gradient is also a plain convolution of
//! `dy` with the flipped, channel-swapped weight `wf[c, o, a, b] = w[o, c, KH-1-a, KW-1-b]` and
//! padding `KH - 1 - p` (`Geom::flipped`). im2col/col2im traffic is proportional to the
//! channel count of the side being unfolded, so each of forward, input grad and weight grad
//! picks whichever of the two equivalent formulations unfolds the side with fewer channels
//! (e.g. the 16->3 k7 output layer unfolds 3·49 rows instead of 16·49).
//!
//! # Parallelism
//!
//! rayon runs over batch items: each item owns a disjoint slice of the output (or of `dz`), so
//! no two threads ever write the same memory, and each thread keeps reusable tile buffers. The weight gradient is accumulated in per-thread buffers (rayon `fold`) and reduced.
//! When the batch is smaller than the thread pool, the GEMMs themselves run multi-threaded.
//!
//! Double backward is not supported (the gradient ops are applied without backprop tracking).

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use gemm::Parallelism;
use rayon::prelude::*;

use std::mem::MaybeUninit;

use crate::direct::{filled, tap_conv, ConvWeights, CorrAcc, Epilogue, Planes, SharedInput, Tap};
use crate::simd::Isa;

/// Number of output pixels per im2col tile (keeps `col` around L2-cache size).
pub const TILE: usize = 256;

// ---------------------------------------------------------------------------------------------
// Public API
// ---------------------------------------------------------------------------------------------

/// 2-D convolution (dilation 1, groups 1), differentiable with respect to `x`, `w` and `b`.
///
/// `x: [B, Cin, H, W]`, `w: [Cout, Cin, KH, KW]` (PyTorch `Conv2d` layout), `b: [Cout]`;
/// returns `[B, Cout, (H + 2p - KH) / s + 1, (W + 2p - KW) / s + 1]`.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    check_tensor(x, "x")?;
    check_tensor(w, "w")?;
    let geom = Geom::conv(x.dims(), w.dims(), stride, padding)?;
    let op = Conv { stride, padding };
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        None => x.apply_op2(&w, op),
        Some(b) => {
            check_bias(b, geom.co)?;
            x.apply_op3(&w, &b.contiguous()?, op)
        }
    }
}

/// 2-D transposed convolution (no output padding, dilation 1, groups 1), differentiable with
/// respect to `x`, `w` and `b`.
///
/// `x: [B, Cin, H, W]`, `w: [Cin, Cout, KH, KW]` (PyTorch `ConvTranspose2d` layout),
/// `b: [Cout]`; returns `[B, Cout, (H - 1) * s - 2p + KH, (W - 1) * s - 2p + KW]`.
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    check_tensor(x, "x")?;
    check_tensor(w, "w")?;
    let op = ConvT {
        stride,
        padding,
        out_pad: (0, 0),
    };
    let geom = Geom::conv_transpose(x.dims(), w.dims(), stride, padding, op.out_pad)?;
    let (x, w) = (x.contiguous()?, w.contiguous()?);
    match b {
        None => x.apply_op2(&w, op),
        Some(b) => {
            check_bias(b, geom.cz)?;
            x.apply_op3(&w, &b.contiguous()?, op)
        }
    }
}

/// Inference only: `leaky_relu(conv2d(x, w, b))` (or of `conv_transpose2d` when `transposed`)
/// with the activation applied in place on the freshly written output, instead of two more
/// passes and two allocations of candle element-wise ops. It has no backward.
pub fn conv_leaky_inference(
    x: &Tensor,
    w: &Tensor,
    b: &Tensor,
    stride: usize,
    padding: usize,
    transposed: bool,
    slope: f32,
) -> Result<Tensor> {
    check_tensor(x, "x")?;
    check_tensor(w, "w")?;
    let (x, w, b) = (x.contiguous()?, w.contiguous()?, b.contiguous()?);
    if transposed {
        let op = ConvT {
            stride,
            padding,
            out_pad: (0, 0),
        };
        let geom = Geom::conv_transpose(x.dims(), w.dims(), stride, padding, op.out_pad)?;
        check_bias(&b, geom.cz)?;
        x.apply_op3_no_bwd(&w, &b, &LeakyAfter::Transposed(op, slope))
    } else {
        let geom = Geom::conv(x.dims(), w.dims(), stride, padding)?;
        check_bias(&b, geom.co)?;
        x.apply_op3_no_bwd(&w, &b, &LeakyAfter::Conv(Conv { stride, padding }, slope))
    }
}

/// A forward op with a LeakyReLU of the given slope applied as its outputs are stored (in the
/// microkernels' epilogue: no second pass over the output); no backward.
enum LeakyAfter {
    Conv(Conv, f32),
    Transposed(ConvT, f32),
}

impl CustomOp3 for LeakyAfter {
    fn name(&self) -> &'static str {
        "fast-conv-leaky-inference"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        match self {
            LeakyAfter::Conv(op, slope) => op.fwd((s1, l1), (s2, l2), Some((s3, l3)), Some(*slope)),
            LeakyAfter::Transposed(op, slope) => {
                op.fwd((s1, l1), (s2, l2), Some((s3, l3)), Some(*slope))
            }
        }
    }
}

/// LeakyReLU in place, for the paths whose kernels have no epilogue (im2col + GEMM).
fn leaky_in_place(y: &mut [f32], slope: Option<f32>) {
    let Some(slope) = slope else { return };
    y.par_chunks_mut(16 * 1024).for_each(|c| {
        for v in c {
            *v = if *v < 0.0 { *v * slope } else { *v };
        }
    });
}

fn check_tensor(t: &Tensor, what: &str) -> Result<()> {
    if !t.device().is_cpu() {
        bail!(
            "fast conv: `{what}` must be on the CPU, got {:?}",
            t.device().location()
        )
    }
    if t.dtype() != DType::F32 {
        bail!("fast conv: `{what}` must be f32, got {:?}", t.dtype())
    }
    Ok(())
}

fn check_bias(b: &Tensor, channels: usize) -> Result<()> {
    check_tensor(b, "b")?;
    if b.dims() != [channels] {
        bail!(
            "fast conv: bias shape {:?} does not match [{channels}]",
            b.dims()
        )
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Geometry
// ---------------------------------------------------------------------------------------------

/// Shape of one convolution `z: [b, cz, hz, wz]` * `w: [co, cz, kh, kw]` -> `y: [b, co, ho, wo]`.
/// The transposed convolution and all gradients are expressed with the same struct.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Geom {
    b: usize,
    cz: usize,
    hz: usize,
    wz: usize,
    co: usize,
    kh: usize,
    kw: usize,
    ho: usize,
    wo: usize,
    s: usize,
    p: usize,
}

fn dims4(d: &[usize], what: &str) -> Result<[usize; 4]> {
    match *d {
        [a, b, c, e] if a > 0 && b > 0 && c > 0 && e > 0 => Ok([a, b, c, e]),
        _ => bail!("fast conv: `{what}` must be 4-D with non-zero dims, got {d:?}"),
    }
}

impl Geom {
    /// Convolution of `z: [B, Cz, Hz, Wz]` with `w: [Co, Cz, KH, KW]`.
    fn conv(z: &[usize], w: &[usize], s: usize, p: usize) -> Result<Self> {
        let [b, cz, hz, wz] = dims4(z, "input")?;
        let [co, cz_w, kh, kw] = dims4(w, "weight")?;
        if cz != cz_w {
            bail!("fast conv2d: input has {cz} channels but weight {w:?} expects {cz_w}")
        }
        if s == 0 {
            bail!("fast conv2d: stride must be positive")
        }
        if hz + 2 * p < kh || wz + 2 * p < kw {
            bail!("fast conv2d: kernel {kh}x{kw} larger than padded input {hz}x{wz} (p={p})")
        }
        let (ho, wo) = ((hz + 2 * p - kh) / s + 1, (wz + 2 * p - kw) / s + 1);
        Ok(Self {
            b,
            cz,
            hz,
            wz,
            co,
            kh,
            kw,
            ho,
            wo,
            s,
            p,
        })
    }

    /// Transposed convolution of `x: [B, Cin, H, W]` with `w: [Cin, Cout, KH, KW]`, i.e. the
    /// input gradient of the convolution `[B, Cout, Hz, Wz] -> [B, Cin, H, W]` with weight `w`.
    fn conv_transpose(
        x: &[usize],
        w: &[usize],
        s: usize,
        p: usize,
        out_pad: (usize, usize),
    ) -> Result<Self> {
        let [b, cin, h, wd] = dims4(x, "input")?;
        let [cin_w, cout, kh, kw] = dims4(w, "weight")?;
        if cin != cin_w {
            bail!(
                "fast conv_transpose2d: input has {cin} channels but weight {w:?} expects {cin_w}"
            )
        }
        if s == 0 || out_pad.0 >= s || out_pad.1 >= s {
            bail!("fast conv_transpose2d: need stride > 0 and output padding < stride")
        }
        let full = ((h - 1) * s + kh + out_pad.0, (wd - 1) * s + kw + out_pad.1);
        if full.0 <= 2 * p || full.1 <= 2 * p {
            bail!("fast conv_transpose2d: padding {p} leaves an empty output for input {x:?}")
        }
        let geom = Self::conv(&[b, cout, full.0 - 2 * p, full.1 - 2 * p], w, s, p)?;
        if (geom.ho, geom.wo) != (h, wd) {
            bail!("fast conv_transpose2d: inconsistent geometry {geom:?} for input {x:?}")
        }
        Ok(geom)
    }

    /// Weight gradient of the convolution `z -> dy` with a `kh x kw` kernel.
    fn weight_grad(
        z: &[usize],
        dy: &[usize],
        kh: usize,
        kw: usize,
        s: usize,
        p: usize,
    ) -> Result<Self> {
        let [_, cz, _, _] = dims4(z, "input")?;
        let [_, co, _, _] = dims4(dy, "output gradient")?;
        let geom = Self::conv(z, &[co, cz, kh, kw], s, p)?;
        if dy != [geom.b, geom.co, geom.ho, geom.wo] {
            bail!("fast conv weight grad: output gradient {dy:?} does not match {geom:?}")
        }
        Ok(geom)
    }

    /// For stride 1, a square kernel and `p < KH`: the convolution `dy -> dz` whose forward
    /// pass is this convolution's input gradient, given the flipped weight of [`flip_weight`]:
    /// `dz[c, h, w] = Σ_{o,a,b} wf[c, o, a, b] · dy[o, h + a - p', w + b - p']` with
    /// `p' = KH - 1 - p`. Its weight gradient (with `z` and `dy` swapped) is, flipped back,
    /// this convolution's weight gradient.
    fn flipped(&self) -> Option<Self> {
        (self.s == 1 && self.kh == self.kw && self.p < self.kh).then(|| Self {
            b: self.b,
            cz: self.co,
            hz: self.ho,
            wz: self.wo,
            co: self.cz,
            kh: self.kh,
            kw: self.kw,
            ho: self.hz,
            wo: self.wz,
            s: 1,
            p: self.kh - 1 - self.p,
        })
    }

    /// Rows of the im2col matrix.
    fn k(&self) -> usize {
        self.cz * self.kh * self.kw
    }
    /// Elements of one batch item of `z`.
    fn z_item(&self) -> usize {
        self.cz * self.hz * self.wz
    }
    /// Output pixels per channel.
    fn npix(&self) -> usize {
        self.ho * self.wo
    }
    /// Elements of one batch item of `y`.
    fn y_item(&self) -> usize {
        self.co * self.npix()
    }
}

// ---------------------------------------------------------------------------------------------
// Custom ops
// ---------------------------------------------------------------------------------------------

/// Returns the contiguous f32 data of a custom-op argument.
fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else {
        bail!("fast conv: `{what}` must be f32")
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("fast conv: `{what}` must be contiguous"),
    }
}

fn bias_data<'a>(s: &'a CpuStorage, l: &Layout, channels: usize) -> Result<&'a [f32]> {
    let b = f32_data(s, l, "bias")?;
    if b.len() != channels {
        bail!(
            "fast conv: bias has {} elements, expected {channels}",
            b.len()
        )
    }
    Ok(b)
}

/// Convolution forward op; `(x, w)` or `(x, w, b)`.
#[derive(Clone, Copy, Debug)]
struct Conv {
    stride: usize,
    padding: usize,
}

impl Conv {
    fn fwd(
        &self,
        (xs, xl): (&CpuStorage, &Layout),
        (ws, wl): (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
        leaky: Option<f32>,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geom::conv(xl.dims(), wl.dims(), self.stride, self.padding)?;
        let x = f32_data(xs, xl, "x")?;
        let w = f32_data(ws, wl, "w")?;
        let bias = b.map(|(s, l)| bias_data(s, l, g.co)).transpose()?;
        let y = forward(&g, x, w, bias, leaky);
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.co, g.ho, g.wo))))
    }

    /// Gradients with respect to `x` (skipped when `x` needs none), `w` and (if `with_bias`) `b`.
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        dy: &Tensor,
        with_bias: bool,
    ) -> Result<(Option<Tensor>, Tensor, Option<Tensor>)> {
        let (s, p) = (self.stride, self.padding);
        let (x, w, dy) = (x.contiguous()?, w.contiguous()?, dy.contiguous()?);
        let (_, _, h, wd) = x.dims4()?;
        let (_, _, kh, kw) = w.dims4()?;
        // Output padding so that the transposed op reproduces exactly H x W.
        let out_pad = ((h + 2 * p - kh) % s, (wd + 2 * p - kw) % s);
        let dx = x
            .track_op()
            .then(|| {
                dy.apply_op2_no_bwd(
                    &w,
                    &ConvT {
                        stride: s,
                        padding: p,
                        out_pad,
                    },
                )
            })
            .transpose()?;
        let dw = x.apply_op2_no_bwd(
            &dy,
            &WeightGrad {
                stride: s,
                padding: p,
                kh,
                kw,
            },
        )?;
        let db = with_bias
            .then(|| dy.apply_op1_no_bwd(&ChannelSum))
            .transpose()?;
        Ok((dx, dw, db))
    }
}

/// The candle op impls of a convolution kind: `(x, w)` as a `CustomOp2` named `$name`,
/// `(x, w, b)` as a `CustomOp3` named `$name-bias`, both computed by the kind's own `fwd`
/// and differentiated by its `grads` (the forward and transposed convolutions share them).
macro_rules! conv_ops {
    ($kind:ty, $name:literal) => {
        impl CustomOp2 for $kind {
            fn name(&self) -> &'static str {
                $name
            }

            fn cpu_fwd(
                &self,
                s1: &CpuStorage,
                l1: &Layout,
                s2: &CpuStorage,
                l2: &Layout,
            ) -> Result<(CpuStorage, Shape)> {
                self.fwd((s1, l1), (s2, l2), None, None)
            }

            fn bwd(
                &self,
                x: &Tensor,
                w: &Tensor,
                _res: &Tensor,
                dy: &Tensor,
            ) -> Result<(Option<Tensor>, Option<Tensor>)> {
                let (dx, dw, _) = self.grads(x, w, dy, false)?;
                Ok((dx, Some(dw)))
            }
        }

        impl CustomOp3 for $kind {
            fn name(&self) -> &'static str {
                concat!($name, "-bias")
            }

            fn cpu_fwd(
                &self,
                s1: &CpuStorage,
                l1: &Layout,
                s2: &CpuStorage,
                l2: &Layout,
                s3: &CpuStorage,
                l3: &Layout,
            ) -> Result<(CpuStorage, Shape)> {
                self.fwd((s1, l1), (s2, l2), Some((s3, l3)), None)
            }

            fn bwd(
                &self,
                x: &Tensor,
                w: &Tensor,
                _b: &Tensor,
                _res: &Tensor,
                dy: &Tensor,
            ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
                let (dx, dw, db) = self.grads(x, w, dy, true)?;
                Ok((dx, Some(dw), db))
            }
        }
    };
}

conv_ops!(Conv, "fast-conv2d");

/// Transposed convolution forward op; `(x, w)` or `(x, w, b)`. `out_pad` is only non-zero when
/// the op computes a convolution's input gradient.
#[derive(Clone, Copy, Debug)]
struct ConvT {
    stride: usize,
    padding: usize,
    out_pad: (usize, usize),
}

impl ConvT {
    fn fwd(
        &self,
        (xs, xl): (&CpuStorage, &Layout),
        (ws, wl): (&CpuStorage, &Layout),
        b: Option<(&CpuStorage, &Layout)>,
        leaky: Option<f32>,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geom::conv_transpose(
            xl.dims(),
            wl.dims(),
            self.stride,
            self.padding,
            self.out_pad,
        )?;
        let x = f32_data(xs, xl, "x")?;
        let w = f32_data(ws, wl, "w")?;
        let bias = b.map(|(s, l)| bias_data(s, l, g.cz)).transpose()?;
        let y = input_grad(&g, x, w, bias, leaky);
        Ok((CpuStorage::F32(y), Shape::from((g.b, g.cz, g.hz, g.wz))))
    }

    /// Gradients with respect to `x` (skipped when `x` needs none), `w` and (if `with_bias`) `b`.
    fn grads(
        &self,
        x: &Tensor,
        w: &Tensor,
        dy: &Tensor,
        with_bias: bool,
    ) -> Result<(Option<Tensor>, Tensor, Option<Tensor>)> {
        let (s, p) = (self.stride, self.padding);
        let (x, w, dy) = (x.contiguous()?, w.contiguous()?, dy.contiguous()?);
        let (_, _, kh, kw) = w.dims4()?;
        let dx = x
            .track_op()
            .then(|| {
                dy.apply_op2_no_bwd(
                    &w,
                    &Conv {
                        stride: s,
                        padding: p,
                    },
                )
            })
            .transpose()?;
        let dw = dy.apply_op2_no_bwd(
            &x,
            &WeightGrad {
                stride: s,
                padding: p,
                kh,
                kw,
            },
        )?;
        let db = with_bias
            .then(|| dy.apply_op1_no_bwd(&ChannelSum))
            .transpose()?;
        Ok((dx, dw, db))
    }
}

conv_ops!(ConvT, "fast-conv-transpose2d");

/// Weight gradient `(z, dy) -> dW: [Co, Cz, KH, KW]` of the convolution `z -> y` (no backward).
#[derive(Clone, Copy, Debug)]
struct WeightGrad {
    stride: usize,
    padding: usize,
    kh: usize,
    kw: usize,
}

impl CustomOp2 for WeightGrad {
    fn name(&self) -> &'static str {
        "fast-conv2d-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = Geom::weight_grad(
            l1.dims(),
            l2.dims(),
            self.kh,
            self.kw,
            self.stride,
            self.padding,
        )?;
        let z = f32_data(s1, l1, "z")?;
        let dy = f32_data(s2, l2, "dy")?;
        let dw = weight_grad(&g, z, dy);
        Ok((CpuStorage::F32(dw), Shape::from((g.co, g.cz, g.kh, g.kw))))
    }
}

/// Per-channel sum `[B, C, H, W] -> [C]` (bias gradient, no backward).
#[derive(Clone, Copy, Debug)]
struct ChannelSum;

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "fast-conv-channel-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let [b, c, h, w] = dims4(l.dims(), "dy")?;
        let t = f32_data(s, l, "dy")?;
        let (hw, isa) = (h * w, crate::simd::isa());
        let sums: Vec<f32> = (0..c)
            .into_par_iter()
            .map(|ci| {
                (0..b)
                    .map(|bi| lane_parallel_sum(isa, &t[(bi * c + ci) * hw..][..hw]))
                    .sum()
            })
            .collect();
        Ok((CpuStorage::F32(sums), Shape::from(c)))
    }
}

// ---------------------------------------------------------------------------------------------
// Kernels on contiguous slices
// ---------------------------------------------------------------------------------------------

crate::simd::multiversion! {
    /// The sum of `v` in 32 independent lanes, summed by a halving tree at the end: a vector
    /// add per 8 or 16 floats, where `iter().sum()` is one dependent scalar add per float
    /// (the bias gradient summed so took 3% of a training step).
    fn lane_parallel_sum(v: &[f32]) -> f32 {
        const L: usize = 32;
        let mut acc = [0f32; L];
        let chunks = v.chunks_exact(L);
        let rest = chunks.remainder();
        for c in chunks {
            acc.iter_mut().zip(c).for_each(|(a, v)| *a += v);
        }
        crate::direct::lane_sum::<L>(&acc) + rest.iter().sum::<f32>()
    }
}

/// GEMM threading: batch items are already spread over the rayon pool, so the GEMM only
/// threads itself when there are fewer items than threads.
fn gemm_parallelism(batch: usize) -> Parallelism {
    let threads = rayon::current_num_threads();
    if batch < threads {
        Parallelism::Rayon(threads)
    } else {
        Parallelism::None
    }
}

/// `(start, len)` of the pixel tiles covering `0..npix`.
fn tiles(npix: usize, tile: usize) -> impl Iterator<Item = (usize, usize)> {
    (0..npix)
        .step_by(tile)
        .map(move |p0| (p0, tile.min(npix - p0)))
}

/// Forward convolution `y = conv(z, w) + bias`: the direct engine where it applies (input
/// sides divisible by the stride, a SIMD path on this CPU), otherwise im2col + GEMM. At
/// stride 1 with at least twice as many input as output channels, the GEMM + col2im
/// formulation of the flipped convolution (see [`Geom::flipped`]) touches far fewer im2col
/// rows (`Co·KH·KW` instead of `Cz·KH·KW`).
fn forward(g: &Geom, z: &[f32], w: &[f32], bias: Option<&[f32]>, leaky: Option<f32>) -> Vec<f32> {
    if let Some(plan) = DirectPlan::new(g) {
        return plan.forward(z, w, bias, leaky);
    }
    let mut y = match g.flipped() {
        Some(f) if g.cz >= 2 * g.co => {
            let wf = flip_weight(w, [g.co, g.cz, g.kh, g.kw]);
            conv_backward_input(&f, z, &wf, bias, TILE)
        }
        _ => conv_forward(g, z, w, bias, TILE),
    };
    leaky_in_place(&mut y, leaky);
    y
}

/// Input gradient `dz` of the convolution `g` (= transposed convolution of `dy`) plus `bias`
/// (`Cz` entries): the direct engine where it applies, otherwise GEMM + col2im. At stride 1
/// with fewer than twice as many output as input channels, a forward convolution of `dy` with
/// the flipped weight is cheaper than GEMM + col2im.
fn input_grad(
    g: &Geom,
    dy: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    leaky: Option<f32>,
) -> Vec<f32> {
    if let Some(plan) = DirectPlan::new(g) {
        return plan.input_grad(dy, w, bias, leaky);
    }
    let mut dz = match g.flipped() {
        Some(f) if g.co < 2 * g.cz => {
            let wf = flip_weight(w, [g.co, g.cz, g.kh, g.kw]);
            conv_forward(&f, dy, &wf, bias, TILE)
        }
        _ => conv_backward_input(g, dy, w, bias, TILE),
    };
    leaky_in_place(&mut dz, leaky);
    dz
}

/// Weight gradient `[Co, Cz, KH, KW]` of the convolution `g`: the direct engine where it
/// applies, otherwise im2col + GEMM. At stride 1 with fewer output than input channels,
/// im2col over `dy` (the flipped convolution) moves less memory.
fn weight_grad(g: &Geom, z: &[f32], dy: &[f32]) -> Vec<f32> {
    if let Some(plan) = DirectPlan::new(g) {
        return plan.weight_grad(z, dy);
    }
    match g.flipped() {
        Some(f) if g.co < g.cz => {
            let dwf = conv_backward_weight(&f, dy, z, TILE);
            flip_weight(&dwf, [g.cz, g.co, g.kh, g.kw])
        }
        _ => conv_backward_weight(g, z, dy, TILE),
    }
}

// ---------------------------------------------------------------------------------------------
// The direct engine's plans (see `direct` for the formulation)
// ---------------------------------------------------------------------------------------------

/// A convolution `g` as tap convolutions over the phase planes of its input (module
/// `direct`): built when the input's sides are multiples of the stride and the CPU has a SIMD
/// path.
struct DirectPlan {
    g: Geom,
    isa: Isa,
    /// Phase plane sides `(hz / s, wz / s)`.
    ph: usize,
    pw: usize,
    /// The forward taps, one per `(c, i, j)` in the weight's natural order.
    taps: Vec<Tap>,
}

impl DirectPlan {
    /// The plan on the process's SIMD path ([`crate::simd::isa`]); `None` on CPUs without one,
    /// where im2col + GEMM (whose `gemm` crate has its own dispatch) is faster than the scalar
    /// direct loops.
    fn new(g: &Geom) -> Option<Self> {
        match crate::simd::isa() {
            Isa::Scalar => None,
            isa => Self::with_isa(g, isa),
        }
    }

    /// The plan on a given path (which the CPU must support), or `None` where the input's sides
    /// are not multiples of the stride.
    fn with_isa(g: &Geom, isa: Isa) -> Option<Self> {
        if !g.hz.is_multiple_of(g.s) || !g.wz.is_multiple_of(g.s) {
            return None;
        }
        let (s, p) = (g.s as isize, g.p as isize);
        let split = |k: usize| {
            let d = k as isize - p;
            (d.div_euclid(s), d.rem_euclid(s) as usize)
        };
        let mut taps = Vec::with_capacity(g.k());
        for c in 0..g.cz {
            for i in 0..g.kh {
                let (qi, ri) = split(i);
                for j in 0..g.kw {
                    let (qj, rj) = split(j);
                    taps.push(Tap {
                        plane: (c * g.s + ri) * g.s + rj,
                        dy: qi,
                        dx: qj,
                    });
                }
            }
        }
        Some(Self {
            g: *g,
            isa,
            ph: g.hz / g.s,
            pw: g.wz / g.s,
            taps,
        })
    }

    /// Few items: each item's work is spread over the threads instead of the items.
    fn few_items(&self) -> bool {
        self.g.b < rayon::current_num_threads()
    }

    /// One item of `z` as the phase planes the taps read (`z` itself at stride 1), read in
    /// place by the padding copy.
    fn input<'a>(&self, zb: &'a [f32]) -> Planes<'a> {
        Planes {
            data: zb,
            h: self.ph,
            w: self.pw,
            phases: self.g.s,
        }
    }

    fn forward(&self, z: &[f32], w: &[f32], bias: Option<&[f32]>, leaky: Option<f32>) -> Vec<f32> {
        let g = &self.g;
        let few = self.few_items();
        let w = ConvWeights::new(self.isa, w, g.co, self.taps.len());
        let item = |(yb, zb): (&mut [MaybeUninit<f32>], &[f32])| {
            let input = self.input(zb);
            let ep = Epilogue { bias, leaky };
            tap_conv(self.isa, input, &self.taps, &w, (g.ho, g.wo), ep, yb, few);
        };
        // tap_conv writes every output element (see `filled`).
        filled(g.b * g.y_item(), |y| {
            if few {
                y.chunks_mut(g.y_item())
                    .zip(z.chunks(g.z_item()))
                    .for_each(item);
            } else {
                y.par_chunks_mut(g.y_item())
                    .zip(z.par_chunks(g.z_item()))
                    .for_each(item);
            }
        })
    }

    /// The output phases of the input gradient: for phase `(a, b)` of `dz`, the taps over the
    /// planes of `dy` and their weights `[cz][taps]` (module doc of `direct`), packed.
    fn input_grad_phases(&self, w: &[f32]) -> Vec<(usize, usize, Vec<Tap>, ConvWeights)> {
        let g = &self.g;
        let (s, p) = (g.s as isize, g.p as isize);
        let mut out = Vec::with_capacity(g.s * g.s);
        for a in 0..g.s {
            for b in 0..g.s {
                let mut taps = Vec::new();
                let mut idx = Vec::new();
                for o in 0..g.co {
                    for i in 0..g.kh {
                        let di = i as isize - p - a as isize;
                        if di.rem_euclid(s) != 0 {
                            continue;
                        }
                        for j in 0..g.kw {
                            let dj = j as isize - p - b as isize;
                            if dj.rem_euclid(s) != 0 {
                                continue;
                            }
                            taps.push(Tap {
                                plane: o,
                                dy: -di.div_euclid(s),
                                dx: -dj.div_euclid(s),
                            });
                            idx.push((o, i, j));
                        }
                    }
                }
                let mut wt = vec![0f32; g.cz * taps.len()];
                for c in 0..g.cz {
                    for (t, &(o, i, j)) in idx.iter().enumerate() {
                        wt[c * taps.len() + t] = w[((o * g.cz + c) * g.kh + i) * g.kw + j];
                    }
                }
                let wt = ConvWeights::new(self.isa, &wt, g.cz, taps.len());
                out.push((a, b, taps, wt));
            }
        }
        out
    }

    fn input_grad(
        &self,
        dy: &[f32],
        w: &[f32],
        bias: Option<&[f32]>,
        leaky: Option<f32>,
    ) -> Vec<f32> {
        let g = &self.g;
        let phases = self.input_grad_phases(w);
        let few = self.few_items();
        let plane = self.ph * self.pw;
        let item = |(zb, dyb): (&mut [MaybeUninit<f32>], &[f32])| {
            let input = Planes {
                data: dyb,
                h: g.ho,
                w: g.wo,
                phases: 1,
            };
            let ep = Epilogue { bias, leaky };
            if g.s == 1 {
                let (_, _, taps, wt) = &phases[0];
                tap_conv(self.isa, input, taps, wt, (g.hz, g.wz), ep, zb, few);
                return;
            }
            // The s² phases partition the pixels of `dz`: each is written exactly once. They
            // read the same planes of `dy` with different taps, padded once for all.
            let lists: Vec<&[Tap]> = phases.iter().map(|(_, _, taps, _)| &taps[..]).collect();
            let mut shared = SharedInput::new(self.isa, input, &lists, (self.ph, self.pw));
            let mut buf = Vec::with_capacity(g.cz * plane);
            for (a, b, taps, wt) in &phases {
                let phase = &mut buf.spare_capacity_mut()[..g.cz * plane];
                shared.tap_conv(taps, wt, (self.ph, self.pw), ep, phase, few);
                // SAFETY: tap_conv wrote all `cz * plane` elements.
                let phase: &[f32] =
                    unsafe { std::slice::from_raw_parts(phase.as_ptr().cast(), phase.len()) };
                for c in 0..g.cz {
                    for u in 0..self.ph {
                        let dst = &mut zb[(c * g.hz + u * g.s + a) * g.wz..][..g.wz];
                        let src = &phase[c * plane + u * self.pw..][..self.pw];
                        if g.s == 2 {
                            interleave_row2(self.isa, dst, src, *b);
                        } else {
                            for (v, val) in src.iter().enumerate() {
                                dst[v * g.s + b].write(*val);
                            }
                        }
                    }
                }
            }
        };
        filled(g.b * g.z_item(), |dz| {
            if few {
                dz.chunks_mut(g.z_item())
                    .zip(dy.chunks(g.y_item()))
                    .for_each(item);
            } else {
                dz.par_chunks_mut(g.z_item())
                    .zip(dy.par_chunks(g.y_item()))
                    .for_each(item);
            }
        })
    }

    fn weight_grad(&self, z: &[f32], dy: &[f32]) -> Vec<f32> {
        let g = &self.g;
        // Items in groups, one or two per thread: each group sums its items' lanes before
        // reducing them (see `CorrAcc::add`).
        let group = g.b.div_ceil(rayon::current_num_threads()).clamp(1, 8);
        let sums = z
            .par_chunks(g.z_item() * group)
            .zip(dy.par_chunks(g.y_item() * group))
            .map(|(zs, dys)| {
                let items: Vec<(Planes, &[f32])> = zs
                    .chunks(g.z_item())
                    .map(|zb| self.input(zb))
                    .zip(dys.chunks(g.y_item()))
                    .collect();
                let mut acc = CorrAcc::new(self.isa, g.co, g.k());
                acc.add(&items, &self.taps, (g.ho, g.wo));
                acc
            })
            .reduce_with(|a, b| a.merge(&b));
        match sums {
            Some(sums) => sums.finish(),
            None => vec![0f32; g.co * g.k()],
        }
    }
}

crate::simd::multiversion! {
    /// `dst[2v + b] = src[v]` (`b` 0 or 1): one row of a stride-2 output phase put in place,
    /// over pairs so that the compiler vectorises it. The other half of each pair is left for
    /// the other phase.
    fn interleave_row2(dst: &mut [MaybeUninit<f32>], src: &[f32], b: usize) {
        let pairs = dst[..2 * src.len()].chunks_exact_mut(2);
        if b == 0 {
            pairs.zip(src).for_each(|(p, v)| {
                p[0].write(*v);
            });
        } else {
            pairs.zip(src).for_each(|(p, v)| {
                p[1].write(*v);
            });
        }
    }
}

/// `[A, B, KH, KW] -> [B, A, KH, KW]` with both kernel axes reversed:
/// `out[b, a, i, j] = w[a, b, KH - 1 - i, KW - 1 - j]`. An involution up to the swapped dims.
fn flip_weight(w: &[f32], [a, b, kh, kw]: [usize; 4]) -> Vec<f32> {
    let mut out = vec![0f32; w.len()];
    for ai in 0..a {
        for bi in 0..b {
            let src = &w[(ai * b + bi) * kh * kw..][..kh * kw];
            let dst = &mut out[(bi * a + ai) * kh * kw..][..kh * kw];
            for (d, v) in dst.iter_mut().zip(src.iter().rev()) {
                *d = *v;
            }
        }
    }
    out
}

/// `y = conv(z, w) + bias`, returns `[B, Co, Ho, Wo]`.
fn conv_forward(g: &Geom, z: &[f32], w: &[f32], bias: Option<&[f32]>, tile: usize) -> Vec<f32> {
    let threads = rayon::current_num_threads();
    if g.b < threads {
        return conv_forward_few_items(g, z, w, bias, tile, threads);
    }
    let (k, npix) = (g.k(), g.npix());
    let par = gemm_parallelism(g.b);
    let mut y = vec![0f32; g.b * g.y_item()];
    y.par_chunks_mut(g.y_item())
        .zip(z.par_chunks(g.z_item()))
        .for_each_init(
            || {
                (
                    vec![0f32; k * tile.min(npix)],
                    vec![0f32; tile.min(npix) * g.co],
                )
            },
            |(col, yt), (yb, zb)| {
                for (p0, n) in tiles(npix, tile) {
                    let col = &mut col[..k * n];
                    im2col(g, zb, p0, n, col);
                    // yᵀ[n x Co] = colᵀ[n x K] · Wᵀ[K x Co]. Writing a compact transposed tile
                    // is much faster than writing straight into `y`, whose rows are `npix`
                    // apart (often a multiple of 4 KiB: cache-set aliasing).
                    let yt = &mut yt[..n * g.co];
                    gemm_f32(
                        (n, g.co, k),
                        MatMut::new(yt, g.co, 1),
                        false,
                        Mat::new(col, 1, n),
                        Mat::new(w, 1, k),
                        par,
                    );
                    write_tile(yb, yt, g.co, npix, p0, bias);
                }
            },
        );
    y
}

/// Writes a compact transposed output tile `yt: [n x co]` (pixels `p0..p0 + n`) into one
/// item's `yb: [co, npix]`, adding the bias.
fn write_tile(yb: &mut [f32], yt: &[f32], co: usize, npix: usize, p0: usize, bias: Option<&[f32]>) {
    let n = yt.len() / co;
    for c in 0..co {
        let bv = bias.map_or(0.0, |b| b[c]);
        let dst = &mut yb[c * npix + p0..][..n];
        for (d, v) in dst.iter_mut().zip(yt[c..].iter().step_by(co)) {
            *d = v + bv;
        }
    }
}

/// [`conv_forward`] for fewer batch items than threads (batch-1 detection): the pixel tiles of
/// each item run in parallel, each with a single-threaded GEMM, so that im2col is parallel
/// too and no GEMM pays for thread synchronisation. Tiles are at most `tile` pixels and small
/// enough that every thread gets one.
fn conv_forward_few_items(
    g: &Geom,
    z: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    tile: usize,
    threads: usize,
) -> Vec<f32> {
    let (k, npix) = (g.k(), g.npix());
    let tile = tile.min(npix.div_ceil(threads)).max(1);
    let mut y = vec![0f32; g.b * g.y_item()];
    let parts: Vec<(usize, usize)> = tiles(npix, tile).collect();
    for (yb, zb) in y.chunks_mut(g.y_item()).zip(z.chunks(g.z_item())) {
        let done: Vec<(usize, Vec<f32>)> = parts
            .par_iter()
            .map_init(
                || vec![0f32; k * tile],
                |col, &(p0, n)| {
                    let col = &mut col[..k * n];
                    im2col(g, zb, p0, n, col);
                    let mut yt = vec![0f32; n * g.co];
                    gemm_f32(
                        (n, g.co, k),
                        MatMut::new(&mut yt, g.co, 1),
                        false,
                        Mat::new(col, 1, n),
                        Mat::new(w, 1, k),
                        Parallelism::None,
                    );
                    (p0, yt)
                },
            )
            .collect();
        for (p0, yt) in done {
            write_tile(yb, &yt, g.co, npix, p0, bias);
        }
    }
    y
}

/// `dz = conv_input_grad(dy, w) + bias` (= transposed convolution of `dy`), returns
/// `[B, Cz, Hz, Wz]`; `bias` has `Cz` entries.
fn conv_backward_input(
    g: &Geom,
    dy: &[f32],
    w: &[f32],
    bias: Option<&[f32]>,
    tile: usize,
) -> Vec<f32> {
    let (k, npix) = (g.k(), g.npix());
    let plane = g.hz * g.wz;
    let par = gemm_parallelism(g.b);
    let mut dz = vec![0f32; g.b * g.z_item()];
    dz.par_chunks_mut(g.z_item())
        .zip(dy.par_chunks(g.y_item()))
        .for_each_init(
            || vec![0f32; k * tile.min(npix)],
            |dcol, (zb, dyb)| {
                if let Some(bias) = bias {
                    for (c, &bv) in bias.iter().enumerate() {
                        zb[c * plane..][..plane].fill(bv);
                    }
                }
                for (p0, n) in tiles(npix, tile) {
                    let dcol = &mut dcol[..k * n];
                    // dcol[K x n] = Wᵀ[K x Co] · dy[:, P]
                    gemm_f32(
                        (k, n, g.co),
                        MatMut::new(dcol, n, 1),
                        false,
                        Mat::new(w, 1, k),
                        Mat::new(&dyb[p0..], npix, 1),
                        par,
                    );
                    col2im(g, dcol, p0, n, zb);
                }
            },
        );
    dz
}

/// `dWᵀ[K x Co] = Σ_b Σ_tiles col · dy[:, P]ᵀ`, returns (transposed back) `[Co, Cz, KH, KW]`.
fn conv_backward_weight(g: &Geom, z: &[f32], dy: &[f32], tile: usize) -> Vec<f32> {
    let (k, npix) = (g.k(), g.npix());
    let par = gemm_parallelism(g.b);
    let wlen = g.co * k;
    let dwt = z
        .par_chunks(g.z_item())
        .zip(dy.par_chunks(g.y_item()))
        .fold(
            || (vec![0f32; wlen], vec![0f32; k * tile.min(npix)]),
            |(mut acc, mut col), (zb, dyb)| {
                for (p0, n) in tiles(npix, tile) {
                    let col = &mut col[..k * n];
                    im2col(g, zb, p0, n, col);
                    // dWᵀ[K x Co] += col[K x n] · dy[:, P]ᵀ[n x Co]; accumulating the transposed
                    // weight lets gemm stream `col` without repacking (about 2x faster).
                    gemm_f32(
                        (k, g.co, n),
                        MatMut::new(&mut acc, g.co, 1),
                        true,
                        Mat::new(col, n, 1),
                        Mat::new(&dyb[p0..], 1, npix),
                        par,
                    );
                }
                (acc, col)
            },
        )
        .map(|(acc, _)| acc)
        .reduce(
            || vec![0f32; wlen],
            |mut a, b| {
                a.iter_mut().zip(&b).for_each(|(x, y)| *x += y);
                a
            },
        );
    // [K x Co] -> [Co x K]
    let mut dw = vec![0f32; wlen];
    for (r, row) in dwt.chunks_exact(g.co).enumerate() {
        for (c, v) in row.iter().enumerate() {
            dw[c * k + r] = *v;
        }
    }
    dw
}

/// One run of tile pixels that share an output row `oh`, seen from im2col row `(c, i, j)`.
struct Seg {
    /// im2col row `(c * KH + i) * KW + j`.
    row: usize,
    /// Input channel.
    c: usize,
    /// Offset of the run inside the tile.
    t: usize,
    /// Run length.
    len: usize,
    /// Input row `oh * s + i - p`, `None` when it falls in the padding.
    ih: Option<usize>,
    /// Run positions `lo..hi` read real input columns, the rest is padding.
    lo: usize,
    hi: usize,
    /// Input column read by run position `lo`; position `q` reads `iw0 + (q - lo) * s`.
    iw0: usize,
}

/// Calls `f` for every im2col row and every output-row run of the tile `p0..p0 + n`.
fn for_each_seg(g: &Geom, p0: usize, n: usize, mut f: impl FnMut(&Seg)) {
    let (s, p) = (g.s, g.p);
    for c in 0..g.cz {
        for i in 0..g.kh {
            for j in 0..g.kw {
                let row = (c * g.kh + i) * g.kw + j;
                // Output columns `ow` with 0 <= ow*s + j - p < wz.
                let ow_hi = if g.wz + p > j {
                    ((g.wz + p - j - 1) / s + 1).min(g.wo)
                } else {
                    0
                };
                let ow_lo = p.saturating_sub(j).div_ceil(s).min(ow_hi);
                let mut t = 0;
                while t < n {
                    let (oh, ow0) = ((p0 + t) / g.wo, (p0 + t) % g.wo);
                    let len = (g.wo - ow0).min(n - t);
                    let ih = (oh * s + i).checked_sub(p).filter(|&h| h < g.hz);
                    let a = ow_lo.clamp(ow0, ow0 + len);
                    let b = ow_hi.clamp(a, ow0 + len);
                    f(&Seg {
                        row,
                        c,
                        t,
                        len,
                        ih,
                        lo: a - ow0,
                        hi: b - ow0,
                        iw0: (a * s + j).saturating_sub(p),
                    });
                    t += len;
                }
            }
        }
    }
}

/// Fills `col[K x n]` (row-major) from one batch item `zb: [Cz, Hz, Wz]`.
fn im2col(g: &Geom, zb: &[f32], p0: usize, n: usize, col: &mut [f32]) {
    let s = g.s;
    for_each_seg(g, p0, n, |sg| {
        let dst = &mut col[sg.row * n + sg.t..][..sg.len];
        let Some(ih) = sg.ih else {
            dst.fill(0.0);
            return;
        };
        dst[..sg.lo].fill(0.0);
        dst[sg.hi..].fill(0.0);
        let src = &zb[(sg.c * g.hz + ih) * g.wz..][..g.wz];
        let dst = &mut dst[sg.lo..sg.hi];
        if s == 1 {
            dst.copy_from_slice(&src[sg.iw0..sg.iw0 + dst.len()]);
        } else {
            for (d, v) in dst.iter_mut().zip(src[sg.iw0..].iter().step_by(s)) {
                *d = *v;
            }
        }
    });
}

/// Scatter-adds `col[K x n]` into one batch item `zb: [Cz, Hz, Wz]` (adjoint of [`im2col`]).
fn col2im(g: &Geom, col: &[f32], p0: usize, n: usize, zb: &mut [f32]) {
    let s = g.s;
    for_each_seg(g, p0, n, |sg| {
        let Some(ih) = sg.ih else { return };
        let src = &col[sg.row * n + sg.t..][sg.lo..sg.hi];
        let dst = &mut zb[(sg.c * g.hz + ih) * g.wz..][..g.wz];
        if s == 1 {
            for (d, v) in dst[sg.iw0..sg.iw0 + src.len()].iter_mut().zip(src) {
                *d += v;
            }
        } else {
            for (d, v) in dst[sg.iw0..].iter_mut().step_by(s).zip(src) {
                *d += v;
            }
        }
    });
}

// ---------------------------------------------------------------------------------------------
// Safe GEMM wrapper
// ---------------------------------------------------------------------------------------------

/// Read-only strided matrix view: element `(r, c)` is `data[r * rs + c * cs]`.
struct Mat<'a> {
    data: &'a [f32],
    rs: usize,
    cs: usize,
}

impl<'a> Mat<'a> {
    fn new(data: &'a [f32], rs: usize, cs: usize) -> Self {
        Self { data, rs, cs }
    }
}

/// Mutable strided matrix view: element `(r, c)` is `data[r * rs + c * cs]`.
struct MatMut<'a> {
    data: &'a mut [f32],
    rs: usize,
    cs: usize,
}

impl<'a> MatMut<'a> {
    fn new(data: &'a mut [f32], rs: usize, cs: usize) -> Self {
        Self { data, rs, cs }
    }
}

/// Whether a `rows x cols` view with strides `(rs, cs)` stays inside a slice of length `len`.
fn in_bounds(len: usize, rows: usize, cols: usize, rs: usize, cs: usize) -> bool {
    (rows - 1) * rs + (cols - 1) * cs < len
}

/// `dst[m x n] = lhs[m x k] · rhs[k x n]`, or `dst += lhs · rhs` when `accumulate`.
///
/// Panics (internal invariant, never reachable from validated shapes) if a view leaves its
/// slice or if the destination view maps two elements to the same address.
fn gemm_f32(
    (m, n, k): (usize, usize, usize),
    dst: MatMut<'_>,
    accumulate: bool,
    lhs: Mat<'_>,
    rhs: Mat<'_>,
    par: Parallelism,
) {
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            for r in 0..m {
                for c in 0..n {
                    dst.data[r * dst.rs + c * dst.cs] = 0.0;
                }
            }
        }
        return;
    }
    assert!(in_bounds(dst.data.len(), m, n, dst.rs, dst.cs), "gemm dst");
    assert!(in_bounds(lhs.data.len(), m, k, lhs.rs, lhs.cs), "gemm lhs");
    assert!(in_bounds(rhs.data.len(), k, n, rhs.rs, rhs.cs), "gemm rhs");
    let injective = (dst.cs >= 1 && dst.rs >= n * dst.cs) || (dst.rs >= 1 && dst.cs >= m * dst.rs);
    assert!(injective, "gemm dst view overlaps itself");
    // SAFETY: the asserts above guarantee every element gemm reads or writes lies inside the
    // corresponding slice and that distinct destination elements are distinct addresses; `dst`
    // is borrowed mutably, so it aliases neither `lhs` nor `rhs`, and all three borrows outlive
    // the call. With `read_dst = false`, `dst := 1·lhs·rhs`; otherwise `dst := 1·dst + 1·lhs·rhs`.
    unsafe {
        gemm::gemm(
            m,
            n,
            k,
            dst.data.as_mut_ptr(),
            dst.cs as isize,
            dst.rs as isize,
            accumulate,
            lhs.data.as_ptr(),
            lhs.cs as isize,
            lhs.rs as isize,
            rhs.data.as_ptr(),
            rhs.cs as isize,
            rhs.rs as isize,
            1.0f32,
            1.0f32,
            false,
            false,
            false,
            par,
        )
    }
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;

    /// The lane-parallel sum is the sum (to float rounding) on every path, at lengths around
    /// its 32 lanes and long ones.
    #[test]
    fn the_lane_parallel_sum_is_the_sum() {
        for isa in [Isa::Avx512, Isa::Avx2, Isa::Scalar] {
            if !isa.supported() {
                continue;
            }
            for n in [0, 1, 7, 31, 32, 33, 64, 1000, 4099] {
                let v: Vec<f32> = (0..n)
                    .map(|i| ((i * 37 % 101) as f32 - 50.0) * 0.1)
                    .collect();
                let want: f64 = v.iter().map(|&x| x as f64).sum();
                let got = lane_parallel_sum(isa, &v) as f64;
                assert!(
                    (got - want).abs() <= 1e-4 * (1.0 + want.abs()),
                    "{isa:?} {n}: {got} vs {want}"
                );
            }
        }
    }
    use candle_core::{Device, Var};

    /// One layer configuration: `transpose` selects `conv_transpose2d`.
    #[derive(Clone, Copy, Debug)]
    struct Case {
        b: usize,
        cin: usize,
        cout: usize,
        h: usize,
        w: usize,
        k: usize,
        s: usize,
        p: usize,
        transpose: bool,
        bias: bool,
    }

    const fn case(cin: usize, cout: usize, hw: usize, k: usize, s: usize, p: usize) -> Case {
        Case {
            b: 2,
            cin,
            cout,
            h: hw,
            w: hw,
            k,
            s,
            p,
            transpose: false,
            bias: true,
        }
    }

    const fn tcase(cin: usize, cout: usize, hw: usize, k: usize, s: usize, p: usize) -> Case {
        Case {
            transpose: true,
            ..case(cin, cout, hw, k, s, p)
        }
    }

    /// Elementwise `|a - r| <= 1e-4 * max(1, max|r|) + 1e-3 * |r|`.
    fn assert_close(a: &Tensor, r: &Tensor, what: &str, c: &Case) {
        assert_eq!(a.dims(), r.dims(), "{what} shape {c:?}");
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let r = r.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let scale = r.iter().fold(1f32, |m, v| m.max(v.abs()));
        for (i, (x, y)) in a.iter().zip(&r).enumerate() {
            let tol = 1e-4 * scale + 1e-3 * y.abs();
            assert!((x - y).abs() <= tol, "{what} [{i}]: {x} vs {y} {c:?}");
        }
    }

    fn check(c: Case) {
        let dev = Device::Cpu;
        let wshape = if c.transpose {
            (c.cin, c.cout, c.k, c.k)
        } else {
            (c.cout, c.cin, c.k, c.k)
        };
        let std = 1.0 / ((c.cin * c.k * c.k) as f32).sqrt();
        let x = Var::randn(0f32, 1., (c.b, c.cin, c.h, c.w), &dev).unwrap();
        let w = Var::randn(0f32, std, wshape, &dev).unwrap();
        let b = Var::randn(0f32, 1., c.cout, &dev).unwrap();
        let bias = c.bias.then_some(b.as_tensor());

        let ours = if c.transpose {
            conv_transpose2d(&x, &w, bias, c.s, c.p).unwrap()
        } else {
            conv2d(&x, &w, bias, c.s, c.p).unwrap()
        };
        let reference = if c.transpose {
            x.conv_transpose2d(&w, c.p, 0, c.s, 1).unwrap()
        } else {
            x.conv2d(&w, c.p, c.s, 1, 1).unwrap()
        };
        let reference = match bias {
            Some(b) => reference
                .broadcast_add(&b.reshape((1, c.cout, 1, 1)).unwrap())
                .unwrap(),
            None => reference,
        };
        assert_close(&ours, &reference, "forward", &c);

        let r = Tensor::randn(0f32, 1., reference.dims(), &dev).unwrap();
        let g_ours = (ours * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_ref = (reference * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        for (v, name) in [(&x, "dx"), (&w, "dw")] {
            assert_close(g_ours.get(v).unwrap(), g_ref.get(v).unwrap(), name, &c);
        }
        if c.bias {
            assert_close(g_ours.get(&b).unwrap(), g_ref.get(&b).unwrap(), "db", &c);
        } else {
            assert!(g_ours.get(&b).is_none());
        }
    }

    #[test]
    fn network_layers_match_candle() {
        for c in [
            case(3, 16, 64, 7, 1, 3),
            case(16, 16, 64, 5, 1, 2),
            case(16, 32, 64, 4, 2, 1),
            case(32, 32, 32, 3, 1, 1),
            case(32, 64, 32, 4, 2, 1),
            case(64, 5, 16, 1, 1, 0),
            tcase(64, 64, 16, 4, 2, 1),
            tcase(32, 32, 32, 4, 2, 1),
            // Remaining refiner layers.
            case(64, 32, 32, 3, 1, 1),
            case(32, 16, 64, 5, 1, 2),
            case(16, 3, 64, 7, 1, 3),
        ] {
            check(c);
        }
    }

    /// Every SIMD path of the direct engine (AVX-512, AVX2, scalar, as far as this CPU runs
    /// them) and the im2col + GEMM engine compute the same forward pass, input gradient and
    /// weight gradient on every layer of the Transporter, at batch 1 (the threads split one
    /// item) and batch 3.
    #[test]
    fn simd_paths_and_engines_agree_on_every_network_layer() {
        let layers = [
            (3, 16, 64, 7, 1, 3),
            (16, 16, 64, 5, 1, 2),
            (16, 32, 64, 4, 2, 1),
            (32, 32, 32, 3, 1, 1),
            (32, 64, 32, 4, 2, 1),
            (64, 5, 16, 1, 1, 0),
            (64, 32, 32, 3, 1, 1),
            (32, 16, 64, 5, 1, 2),
            (16, 3, 64, 7, 1, 3),
            // The refiner's transposed convolutions, as the convolutions whose input
            // gradients they are.
            (64, 64, 32, 4, 2, 1),
            (32, 32, 64, 4, 2, 1),
        ];
        let close = |a: &[f32], r: &[f32], what: &str| {
            let scale = r.iter().fold(1f32, |m, v| m.max(v.abs()));
            let worst = a
                .iter()
                .zip(r)
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max);
            assert!(
                worst <= 2e-5 * scale,
                "{what}: worst difference {worst} at scale {scale}"
            );
        };
        for b in [1usize, 3] {
            for (cz, co, side, k, s, p) in layers {
                let g = Geom::conv(&[b, cz, side, side], &[co, cz, k, k], s, p).unwrap();
                let z = Tensor::randn(0f32, 1., b * cz * side * side, &Device::Cpu)
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                let w = Tensor::randn(0f32, 0.2, co * cz * k * k, &Device::Cpu)
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                let dy = Tensor::randn(0f32, 1., b * g.y_item(), &Device::Cpu)
                    .unwrap()
                    .to_vec1::<f32>()
                    .unwrap();
                let bias: Vec<f32> = (0..co.max(cz)).map(|i| i as f32 * 0.1 - 0.3).collect();
                let y_ref = conv_forward(&g, &z, &w, Some(&bias[..co]), TILE);
                let dz_ref = conv_backward_input(&g, &dy, &w, Some(&bias[..cz]), TILE);
                let dw_ref = conv_backward_weight(&g, &z, &dy, TILE);
                let leaky = |v: &[f32]| -> Vec<f32> {
                    v.iter()
                        .map(|&x| if x < 0.0 { 0.2 * x } else { x })
                        .collect()
                };
                let (y_leaky, dz_leaky) = (leaky(&y_ref), leaky(&dz_ref));
                for isa in [Isa::Avx512, Isa::Avx2, Isa::Scalar] {
                    if !isa.supported() {
                        continue;
                    }
                    let plan = DirectPlan::with_isa(&g, isa).unwrap();
                    let what = format!("{isa:?} b {b} layer {cz}->{co} k{k} s{s} at {side}");
                    close(
                        &plan.forward(&z, &w, Some(&bias[..co]), None),
                        &y_ref,
                        &format!("{what} forward"),
                    );
                    close(
                        &plan.input_grad(&dy, &w, Some(&bias[..cz]), None),
                        &dz_ref,
                        &format!("{what} input grad"),
                    );
                    close(
                        &plan.weight_grad(&z, &dy),
                        &dw_ref,
                        &format!("{what} weight grad"),
                    );
                    // The LeakyReLU applied in the store of each output (inference).
                    close(
                        &plan.forward(&z, &w, Some(&bias[..co]), Some(0.2)),
                        &y_leaky,
                        &format!("{what} forward + leaky"),
                    );
                    close(
                        &plan.input_grad(&dy, &w, Some(&bias[..cz]), Some(0.2)),
                        &dz_leaky,
                        &format!("{what} transposed + leaky"),
                    );
                }
            }
        }
    }

    /// Batch 1 on a pool wider than the batch takes the tile-parallel forward path
    /// (detection on one frame); 16x16 maps split into tiles smaller than [`TILE`].
    #[test]
    fn batch_one_detection_layers_match_candle_in_parallel_tiles() {
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| {
            for c in [
                case(3, 16, 64, 7, 1, 3),
                case(16, 16, 64, 5, 1, 2),
                case(16, 32, 64, 4, 2, 1),
                case(32, 32, 32, 3, 1, 1),
                case(32, 64, 32, 4, 2, 1),
                case(64, 64, 16, 3, 1, 1),
            ] {
                check(Case { b: 1, ..c });
            }
        });
    }

    #[test]
    fn fused_inference_activation_equals_leaky_relu_of_the_conv() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (2, 4, 9, 9), &dev).unwrap();
        let b = Tensor::randn(0f32, 1., 6, &dev).unwrap();
        let leaky = |t: Tensor| t.maximum(&(&t * 0.2).unwrap()).unwrap();
        let c = case(4, 6, 9, 3, 2, 1);
        let w = Tensor::randn(0f32, 0.3, (6, 4, 3, 3), &dev).unwrap();
        let fused = conv_leaky_inference(&x, &w, &b, 2, 1, false, 0.2).unwrap();
        let plain = leaky(conv2d(&x, &w, Some(&b), 2, 1).unwrap());
        assert_close(&fused, &plain, "conv + leaky", &c);
        let wt = Tensor::randn(0f32, 0.3, (4, 6, 4, 4), &dev).unwrap();
        let fused = conv_leaky_inference(&x, &wt, &b, 2, 1, true, 0.2).unwrap();
        let plain = leaky(conv_transpose2d(&x, &wt, Some(&b), 2, 1).unwrap());
        assert_close(&fused, &plain, "convT + leaky", &c);
        let wrong_bias = Tensor::zeros(5, DType::F32, &dev).unwrap();
        assert!(conv_leaky_inference(&x, &w, &wrong_bias, 2, 1, false, 0.2).is_err());
    }

    #[test]
    fn odd_configurations_match_candle() {
        for c in [
            // Non-square, stride leaves a remainder (input grad needs output padding).
            Case {
                h: 10,
                w: 12,
                ..case(3, 4, 0, 3, 2, 1)
            },
            Case {
                h: 11,
                w: 8,
                ..case(2, 5, 0, 5, 3, 2)
            },
            // No bias, batch 1 (threaded GEMM path), more than TILE pixels per row.
            Case {
                b: 1,
                h: 3,
                w: 300,
                bias: false,
                ..case(3, 6, 0, 3, 1, 0)
            },
            // Padding larger than the kernel reach.
            Case {
                h: 5,
                w: 6,
                ..case(2, 3, 0, 2, 1, 2)
            },
            Case {
                h: 5,
                w: 7,
                ..tcase(3, 4, 0, 3, 2, 1)
            },
            Case {
                h: 6,
                w: 4,
                bias: false,
                ..tcase(4, 2, 0, 5, 3, 0)
            },
            Case {
                b: 1,
                h: 20,
                w: 20,
                ..tcase(5, 3, 0, 4, 2, 1)
            },
            // Stride 1 with more than twice the channels out (GEMM + col2im input grad),
            // stride-1 transposed conv (flipped path) and p = KH - 1.
            case(2, 5, 9, 3, 1, 1),
            tcase(4, 3, 9, 3, 1, 1),
            case(6, 2, 7, 3, 1, 2),
        ] {
            check(c);
        }
    }

    /// candle's own conv backward cannot handle H and W leaving different remainders modulo
    /// the stride, so check the input gradient through the adjoint identity
    /// `<conv(x), r> = <x, dx>` (conv is linear in `x` without bias) and the weight gradient
    /// through `<conv(x), r> = <w, dw>`.
    #[test]
    fn mixed_remainders_adjoint() {
        let dev = Device::Cpu;
        let x = Var::randn(0f32, 1., (2, 3, 9, 12), &dev).unwrap();
        let w = Var::randn(0f32, 0.2, (4, 3, 3, 3), &dev).unwrap();
        let y = conv2d(&x, &w, None, 2, 1).unwrap();
        let reference = x.conv2d(&w, 1, 2, 1, 1).unwrap();
        let c = case(3, 4, 0, 3, 2, 1);
        assert_close(&y, &reference, "forward", &c);
        let r = Tensor::randn(0f32, 1., y.dims(), &dev).unwrap();
        let loss = (&y * &r).unwrap().sum_all().unwrap();
        let grads = loss.backward().unwrap();
        let dot = |a: &Tensor, b: &Tensor| {
            (a * b)
                .unwrap()
                .sum_all()
                .unwrap()
                .to_scalar::<f32>()
                .unwrap()
        };
        let l = loss.to_scalar::<f32>().unwrap();
        let dx = grads.get(&x).unwrap();
        let dw = grads.get(&w).unwrap();
        assert_eq!(dx.dims(), x.dims());
        assert!((dot(&x, dx) - l).abs() <= 1e-3 * l.abs().max(1.0));
        assert!((dot(&w, dw) - l).abs() <= 1e-3 * l.abs().max(1.0));
    }

    #[test]
    fn non_contiguous_input() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1., (2, 3, 10, 8), &dev).unwrap();
        let xt = x.transpose(2, 3).unwrap();
        assert!(!xt.is_contiguous());
        let w = Tensor::randn(0f32, 0.3, (4, 3, 3, 3), &dev).unwrap();
        let c = case(3, 4, 0, 3, 1, 1);
        let ours = conv2d(&xt, &w, None, 1, 1).unwrap();
        let reference = xt.conv2d(&w, 1, 1, 1, 1).unwrap();
        assert_close(&ours, &reference, "non-contiguous forward", &c);
        let wt = Tensor::randn(0f32, 0.3, (3, 4, 4, 4), &dev).unwrap();
        let ours = conv_transpose2d(&xt, &wt, None, 2, 1).unwrap();
        let reference = xt.conv_transpose2d(&wt, 1, 0, 2, 1).unwrap();
        assert_close(&ours, &reference, "non-contiguous transposed", &c);
    }

    #[test]
    fn errors_instead_of_panics() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((1, 3, 8, 8), DType::F32, &dev).unwrap();
        let w = Tensor::zeros((4, 2, 3, 3), DType::F32, &dev).unwrap();
        assert!(conv2d(&x, &w, None, 1, 1).is_err(), "channel mismatch");
        let w = Tensor::zeros((4, 3, 3, 3), DType::F32, &dev).unwrap();
        let b = Tensor::zeros(5, DType::F32, &dev).unwrap();
        assert!(conv2d(&x, &w, Some(&b), 1, 1).is_err(), "bias mismatch");
        assert!(conv2d(&x, &w, None, 0, 1).is_err(), "zero stride");
        let big = Tensor::zeros((4, 3, 11, 11), DType::F32, &dev).unwrap();
        assert!(conv2d(&x, &big, None, 1, 1).is_err(), "kernel too large");
        let x64 = x.to_dtype(DType::F64).unwrap();
        assert!(conv2d(&x64, &w, None, 1, 1).is_err(), "f64");
        let x3 = Tensor::zeros((3, 8, 8), DType::F32, &dev).unwrap();
        assert!(conv2d(&x3, &w, None, 1, 1).is_err(), "rank 3");
        let wt = Tensor::zeros((4, 3, 3, 3), DType::F32, &dev).unwrap();
        assert!(
            conv_transpose2d(&x, &wt, None, 2, 1).is_err(),
            "convT channels"
        );
        let wt = Tensor::zeros((3, 4, 2, 2), DType::F32, &dev).unwrap();
        assert!(
            conv_transpose2d(&x, &wt, None, 1, 5).is_err(),
            "convT padding"
        );
    }
}
