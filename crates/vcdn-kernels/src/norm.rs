//! Fused BatchNorm2d + LeakyReLU (f32, CPU) for candle, with autograd.
//!
//! `candle_nn::BatchNorm::forward_train` followed by `x.maximum(&(x * slope))` runs a transpose,
//! contiguous copies and about a dozen broadcast ops, each of them again in the backward pass.
//! Here the whole layer is one candle custom op (`CustomOp3` over `x`, `gamma`, `beta`) whose
//! forward reads `x` twice (statistics, then output) and whose backward reads `x` and `dy`
//! twice (per-channel sums, then the input gradient).
//!
//! # Notation
//!
//! `x: [B, C, H, W]` is row-major and contiguous (inputs are made contiguous first), so channel
//! `c` is the `B` planes `x[b, c, .., ..]` of `H·W` values each; `N = B·H·W` values per channel.
//! `gamma`, `beta: [C]` are the affine parameters, `s` the negative slope of the activation
//! `leaky(p) = p` for `p > 0`, `s·p` otherwise (`s = 1` is plain batch norm).
//!
//! # Forward
//!
//! Training mode uses the batch statistics (accumulated in f64, shifted by the channel's first
//! value for robustness against large means):
//!
//! ```text
//! mu[c]     = (1/N) Σ x[b, c, h, w]
//! var[c]    = (1/N) Σ (x - mu)²                 (biased, used for normalising)
//! invstd[c] = 1 / sqrt(var[c] + eps)
//! p         = gamma[c] · invstd[c] · (x - mu[c]) + beta[c],      y = leaky(p)
//! ```
//!
//! and also returns `mu` and the unbiased variance `var · N / (N - 1)`, so the caller can update
//! the running statistics like PyTorch (and candle-nn) do:
//! `running = (1 - momentum) · running + momentum · batch_stat`.
//! Evaluation mode uses given running statistics for `mu` and `var` instead.
//!
//! The kernel evaluates `p = ((x - mu_hi) - mu_lo) · scale + beta` with `scale = gamma · invstd`
//! rounded to f32 and the f64 mean split into two f32 `mu_hi + mu_lo`, so a mean that is large
//! compared to the spread does not shift the normalised values by its f32 rounding error.
//!
//! # Backward
//!
//! With `dy` the gradient of the loss with respect to `y`, `xhat = (x - mu) · invstd` and
//! `dp = dy · leaky'(p)` (`1` where `p > 0`, `s` otherwise; `p` is recomputed from `x` with
//! exactly the forward's arithmetic, so both passes take the same branch):
//!
//! ```text
//! dbeta[c]  = Σ dp
//! dgamma[c] = Σ dp · xhat = invstd · Σ dp · (x - mu)
//! dx        = gamma · invstd · (dp - dbeta / N - xhat · dgamma / N)        (training)
//! dx        = gamma · invstd · dp                                          (evaluation)
//! ```
//!
//! The training `dx` includes the paths through `mu` and `var`; in evaluation mode the running
//! statistics are constants (as in candle-nn, which detaches them). The sums are one fused
//! reduction over `(x, dy)`, `dx` one fused elementwise pass.
//!
//! # Parallelism
//!
//! rayon runs reductions over channels (each task walks its channel's `B` planes) and
//! elementwise passes over the `B·C` planes, so every thread writes disjoint memory.
//!
//! Double backward is not supported (the gradient ops are applied without backprop tracking).

use std::mem::MaybeUninit;

use candle_core::{
    bail, CpuStorage, CustomOp1, CustomOp2, CustomOp3, DType, Layout, Result, Shape, Tensor,
};
use rayon::prelude::*;

use crate::direct::filled;
use crate::simd::{isa, Isa};

/// Independent partial sums per reduction (lets LLVM vectorise the f64 accumulation).
const LANES: usize = 8;

// ---------------------------------------------------------------------------------------------
// Public API
// ---------------------------------------------------------------------------------------------

/// Training mode: `x: [B, C, H, W]` normalised with the batch statistics over `(B, H, W)`
/// (biased variance, `eps` added inside the sqrt), then `y = leaky(gamma · xhat + beta)` with
/// negative slope `slope` (`slope = 1.0` gives plain batch norm). Differentiable with respect
/// to `x`, `gamma` and `beta` (both `[C]`).
///
/// Also returns the batch mean and the unbiased batch variance per channel (`[C]`, no grad)
/// for the running-statistics update
/// `running = (1 - momentum) · running + momentum · batch_stat`.
/// Needs at least two values per channel (`B·H·W >= 2`).
pub fn batch_norm_leaky_train(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    eps: f64,
    slope: f64,
) -> Result<(Tensor, Tensor, Tensor)> {
    check_tensor(x, "x")?;
    let d = Dims::new(x.dims())?;
    check_channels(gamma, "gamma", d.c)?;
    check_channels(beta, "beta", d.c)?;
    check_scalars(eps, slope)?;
    if d.n() < 2 {
        bail!(
            "fused batch norm: training needs more than one value per channel, got {:?}",
            x.dims()
        )
    }
    let x = x.contiguous()?;
    let stats = x.apply_op1_no_bwd(&ChannelStats)?.to_vec2::<f64>()?;
    let (mean, var) = (&stats[0], &stats[1]);
    let n = d.n() as f64;
    let op = BnLeaky {
        mean: mean.clone(),
        invstd: var.iter().map(|&v| 1.0 / (v + eps).sqrt()).collect(),
        slope: slope as f32,
        train: true,
    };
    let mean_t = Tensor::from_vec(
        mean.iter().map(|&m| m as f32).collect::<Vec<_>>(),
        d.c,
        x.device(),
    )?;
    let unbiased: Vec<f32> = var.iter().map(|&v| (v * n / (n - 1.0)) as f32).collect();
    let var_t = Tensor::from_vec(unbiased, d.c, x.device())?;
    let y = x.apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)?;
    Ok((y, mean_t, var_t))
}

/// Evaluation mode with given running statistics `mean`, `var: [C]`:
/// `y = leaky(gamma · (x - mean) / sqrt(var + eps) + beta)`. Differentiable with respect to
/// `x`, `gamma` and `beta`; `mean` and `var` are treated as constants.
pub fn batch_norm_leaky_eval(
    x: &Tensor,
    gamma: &Tensor,
    beta: &Tensor,
    mean: &Tensor,
    var: &Tensor,
    eps: f64,
    slope: f64,
) -> Result<Tensor> {
    check_tensor(x, "x")?;
    let d = Dims::new(x.dims())?;
    check_channels(gamma, "gamma", d.c)?;
    check_channels(beta, "beta", d.c)?;
    check_channels(mean, "mean", d.c)?;
    check_channels(var, "var", d.c)?;
    check_scalars(eps, slope)?;
    let op = BnLeaky {
        mean: mean.to_vec1::<f32>()?.into_iter().map(f64::from).collect(),
        invstd: var
            .to_vec1::<f32>()?
            .iter()
            .map(|&v| 1.0 / (f64::from(v) + eps).sqrt())
            .collect(),
        slope: slope as f32,
        train: false,
    };
    x.contiguous()?
        .apply_op3(&gamma.contiguous()?, &beta.contiguous()?, op)
}

fn check_tensor(t: &Tensor, what: &str) -> Result<()> {
    if !t.device().is_cpu() {
        bail!(
            "fused batch norm: `{what}` must be on the CPU, got {:?}",
            t.device().location()
        )
    }
    if t.dtype() != DType::F32 {
        bail!(
            "fused batch norm: `{what}` must be f32, got {:?}",
            t.dtype()
        )
    }
    Ok(())
}

fn check_channels(t: &Tensor, what: &str, channels: usize) -> Result<()> {
    check_tensor(t, what)?;
    if t.dims() != [channels] {
        bail!(
            "fused batch norm: `{what}` has shape {:?}, expected [{channels}]",
            t.dims()
        )
    }
    Ok(())
}

fn check_scalars(eps: f64, slope: f64) -> Result<()> {
    if !(eps >= 0.0 && eps.is_finite()) {
        bail!("fused batch norm: eps must be finite and non-negative, got {eps}")
    }
    if !slope.is_finite() {
        bail!("fused batch norm: slope must be finite, got {slope}")
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Geometry and per-channel coefficients
// ---------------------------------------------------------------------------------------------

/// `[B, C, H, W]` seen as `B·C` planes of `hw = H·W` values.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Dims {
    b: usize,
    c: usize,
    hw: usize,
}

impl Dims {
    fn new(d: &[usize]) -> Result<Self> {
        match *d {
            [b, c, h, w] if b > 0 && c > 0 && h > 0 && w > 0 => Ok(Self { b, c, hw: h * w }),
            _ => bail!("fused batch norm: `x` must be 4-D with non-zero dims, got {d:?}"),
        }
    }

    /// Values per channel.
    fn n(&self) -> usize {
        self.b * self.hw
    }

    /// Offsets of the `B` planes of channel `c`.
    fn planes(&self, c: usize) -> impl Iterator<Item = usize> {
        let Self { b, c: nc, hw } = *self;
        (0..b).map(move |bi| (bi * nc + c) * hw)
    }
}

/// Per-channel pre-activation `p = (x - mean) · scale + shift` and the activation slope.
/// Built by one function for the forward and the backward ops, so that both compute
/// bit-identical pre-activations and take the same activation branch.
///
/// The f64 mean is split into `mean + mean_lo` (two f32) and `x - mean` is evaluated as
/// `(x - mean) - mean_lo`: when the mean is large compared to the spread, rounding it to f32
/// alone would shift every normalised value by up to `ulp(mean) / 2 · invstd`.
#[derive(Clone, Debug)]
struct Affine {
    mean: Vec<f32>,
    mean_lo: Vec<f32>,
    scale: Vec<f32>,
    shift: Vec<f32>,
    slope: f32,
}

impl Affine {
    fn new(mean: &[f64], invstd: &[f64], gamma: &[f32], beta: &[f32], slope: f32) -> Self {
        Self {
            mean: mean.iter().map(|&m| m as f32).collect(),
            mean_lo: mean
                .iter()
                .map(|&m| (m - f64::from(m as f32)) as f32)
                .collect(),
            scale: gamma
                .iter()
                .zip(invstd)
                .map(|(&g, &i)| (f64::from(g) * i) as f32)
                .collect(),
            shift: beta.to_vec(),
            slope,
        }
    }

    /// `(mean, mean_lo, scale, shift)` of channel `c`.
    fn at(&self, c: usize) -> (f32, f32, f32, f32) {
        (self.mean[c], self.mean_lo[c], self.scale[c], self.shift[c])
    }
}

#[inline(always)]
fn leaky(p: f32, slope: f32) -> f32 {
    if p > 0.0 {
        p
    } else {
        p * slope
    }
}

/// `dy · leaky'(p)`.
#[inline(always)]
fn leaky_grad(p: f32, dy: f32, slope: f32) -> f32 {
    if p > 0.0 {
        dy
    } else {
        dy * slope
    }
}

/// Two running sums of f32 terms, kept in `LANES` f64 partial sums each.
struct Sums2([[f64; LANES]; 2]);

impl Sums2 {
    fn new() -> Self {
        Self([[0.0; LANES]; 2])
    }

    /// Adds `f(a[i], b[i]) = (u, v)` to the two sums for every `i` (`a`, `b` of equal length).
    #[inline(always)]
    fn add(&mut self, a: &[f32], b: &[f32], f: impl Fn(f32, f32) -> (f32, f32)) {
        let (ac, ar) = a.as_chunks::<LANES>();
        let (bc, br) = b.as_chunks::<LANES>();
        let [s0, s1] = &mut self.0;
        for (ca, cb) in ac.iter().zip(bc) {
            for l in 0..LANES {
                let (u, v) = f(ca[l], cb[l]);
                s0[l] += f64::from(u);
                s1[l] += f64::from(v);
            }
        }
        for (l, (&x, &y)) in ar.iter().zip(br).enumerate() {
            let (u, v) = f(x, y);
            s0[l] += f64::from(u);
            s1[l] += f64::from(v);
        }
    }

    fn total(&self) -> (f64, f64) {
        (self.0[0].iter().sum(), self.0[1].iter().sum())
    }
}

// ---------------------------------------------------------------------------------------------
// Custom ops
// ---------------------------------------------------------------------------------------------

/// Returns the contiguous f32 data of a custom-op argument.
fn f32_data<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else {
        bail!("fused batch norm: `{what}` must be f32")
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => bail!("fused batch norm: `{what}` must be contiguous"),
    }
}

/// f32 data of a per-channel argument with `channels` entries.
fn channel_data<'a>(
    s: &'a CpuStorage,
    l: &Layout,
    what: &str,
    channels: usize,
) -> Result<&'a [f32]> {
    let t = f32_data(s, l, what)?;
    if t.len() != channels {
        bail!(
            "fused batch norm: `{what}` has {} elements, expected {channels}",
            t.len()
        )
    }
    Ok(t)
}

/// Per-channel statistics `x: [B, C, H, W] -> [2, C]` (f64): mean, then biased variance.
#[derive(Clone, Copy, Debug)]
struct ChannelStats;

impl CustomOp1 for ChannelStats {
    fn name(&self) -> &'static str {
        "fused-batch-norm-stats"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let d = Dims::new(l.dims())?;
        let x = f32_data(s, l, "x")?;
        Ok((
            CpuStorage::F64(channel_stats(isa(), &d, x)),
            Shape::from((2, d.c)),
        ))
    }
}

/// The fused layer `(x, gamma, beta) -> y` with fixed statistics `mean`, `invstd`; `train`
/// selects the backward (whether the statistics depend on `x`).
#[derive(Clone, Debug)]
struct BnLeaky {
    mean: Vec<f64>,
    invstd: Vec<f64>,
    slope: f32,
    train: bool,
}

impl BnLeaky {
    fn affine(&self, gamma: &[f32], beta: &[f32]) -> Affine {
        Affine::new(&self.mean, &self.invstd, gamma, beta, self.slope)
    }
}

impl CustomOp3 for BnLeaky {
    fn name(&self) -> &'static str {
        "fused-batch-norm-leaky"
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
        let d = Dims::new(l1.dims())?;
        if d.c != self.mean.len() || d.c != self.invstd.len() {
            bail!(
                "fused batch norm: `x` {:?} does not match {} channel statistics",
                l1.dims(),
                self.mean.len()
            )
        }
        let x = f32_data(s1, l1, "x")?;
        let gamma = channel_data(s2, l2, "gamma", d.c)?;
        let beta = channel_data(s3, l3, "beta", d.c)?;
        let y = forward(isa(), &d, &self.affine(gamma, beta), x);
        Ok((CpuStorage::F32(y), l1.shape().clone()))
    }

    fn bwd(
        &self,
        x: &Tensor,
        gamma: &Tensor,
        beta: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let (need_x, need_gamma, need_beta) = (x.track_op(), gamma.track_op(), beta.track_op());
        let d = Dims::new(x.dims())?;
        let gamma_v = gamma.to_vec1::<f32>()?;
        let aff = self.affine(&gamma_v, &beta.to_vec1::<f32>()?);
        let (x, dy) = (x.contiguous()?, dy.contiguous()?);
        // sums[0][c] = Σ dp, sums[1][c] = Σ dp · (x - mean).
        let sums = if need_gamma || need_beta || (need_x && self.train) {
            Some(
                x.apply_op2_no_bwd(&dy, &GradSums { aff: &aff })?
                    .to_vec2::<f64>()?,
            )
        } else {
            None
        };
        let per_channel = |v: Vec<f32>| Tensor::from_vec(v, d.c, x.device());
        let (mut dgamma, mut dbeta) = (None, None);
        if let Some(sums) = &sums {
            if need_gamma {
                let v = sums[1]
                    .iter()
                    .zip(&self.invstd)
                    .map(|(s, i)| (s * i) as f32);
                dgamma = Some(per_channel(v.collect())?);
            }
            if need_beta {
                dbeta = Some(per_channel(sums[0].iter().map(|&s| s as f32).collect())?);
            }
        }
        let dx = if need_x {
            // dx = scale · dp + kx · (x - mean) + k0, with scale = gamma · invstd.
            let (mut k0, mut kx) = (vec![0f32; d.c], vec![0f32; d.c]);
            if let (true, Some(sums)) = (self.train, &sums) {
                let n = d.n() as f64;
                for c in 0..d.c {
                    let g = f64::from(gamma_v[c]) * self.invstd[c];
                    k0[c] = (-g * sums[0][c] / n) as f32;
                    kx[c] = (-g * self.invstd[c] * self.invstd[c] * sums[1][c] / n) as f32;
                }
            }
            let op = InputGrad {
                aff: &aff,
                k0: &k0,
                kx: &kx,
            };
            Some(x.apply_op2_no_bwd(&dy, &op)?)
        } else {
            None
        };
        Ok((dx, dgamma, dbeta))
    }
}

/// Gradient sums `(x, dy) -> [2, C]` (f64): `Σ dp` and `Σ dp · (x - mean)` per channel.
struct GradSums<'a> {
    aff: &'a Affine,
}

impl CustomOp2 for GradSums<'_> {
    fn name(&self) -> &'static str {
        "fused-batch-norm-grad-sums"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = Dims::new(l1.dims())?;
        if l2.dims() != l1.dims() || d.c != self.aff.mean.len() {
            bail!(
                "fused batch norm: gradient {:?} does not match input {:?}",
                l2.dims(),
                l1.dims()
            )
        }
        let x = f32_data(s1, l1, "x")?;
        let dy = f32_data(s2, l2, "dy")?;
        let sums = grad_sums(isa(), &d, self.aff, x, dy);
        Ok((CpuStorage::F64(sums), Shape::from((2, d.c))))
    }
}

/// Input gradient `(x, dy) -> dx = scale · dp + kx · (x - mean) + k0` (no backward).
struct InputGrad<'a> {
    aff: &'a Affine,
    k0: &'a [f32],
    kx: &'a [f32],
}

impl CustomOp2 for InputGrad<'_> {
    fn name(&self) -> &'static str {
        "fused-batch-norm-input-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let d = Dims::new(l1.dims())?;
        if l2.dims() != l1.dims() || d.c != self.aff.mean.len() {
            bail!(
                "fused batch norm: gradient {:?} does not match input {:?}",
                l2.dims(),
                l1.dims()
            )
        }
        let x = f32_data(s1, l1, "x")?;
        let dy = f32_data(s2, l2, "dy")?;
        let dx = input_grad(isa(), &d, self, x, dy);
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

// ---------------------------------------------------------------------------------------------
// Kernels on contiguous slices
// ---------------------------------------------------------------------------------------------

/// `[mean; C] ++ [biased var; C]` of `x`, accumulated in f64 around the channel's first value.
fn channel_stats(isa: Isa, d: &Dims, x: &[f32]) -> Vec<f64> {
    let n = d.n() as f64;
    let per_channel: Vec<(f64, f64)> = (0..d.c)
        .into_par_iter()
        .map(|c| {
            let shift = x[c * d.hw];
            let mut acc = Sums2::new();
            for off in d.planes(c) {
                stats_plane(isa, &mut acc, &x[off..][..d.hw], shift);
            }
            let (s1, s2) = acc.total();
            let m = s1 / n;
            (f64::from(shift) + m, (s2 / n - m * m).max(0.0))
        })
        .collect();
    let (mean, var): (Vec<f64>, Vec<f64>) = per_channel.into_iter().unzip();
    [mean, var].concat()
}

/// `y = leaky((x - mean) · scale + shift)` (see [`Affine`] for `x - mean`).
fn forward(isa: Isa, d: &Dims, aff: &Affine, x: &[f32]) -> Vec<f32> {
    // Every element is written by its plane (no zero fill first).
    filled(x.len(), |y| {
        y.par_chunks_mut(d.hw)
            .zip(x.par_chunks(d.hw))
            .enumerate()
            .for_each(|(i, (yp, xp))| {
                // Plain locals (not closure captures) so that LLVM keeps them in registers and
                // vectorises the loop.
                forward_plane(isa, yp, xp, aff.at(i % d.c), aff.slope);
            });
    })
}

crate::simd::multiversion! {
    /// Adds a plane's `Σ (x - shift)` and `Σ (x - shift)²` to `acc`.
    fn stats_plane(acc: &mut Sums2, plane: &[f32], shift: f32) {
        acc.add(plane, plane, move |v, _| {
            let t = v - shift;
            (t, t * t)
        });
    }
}

crate::simd::multiversion! {
    /// One plane of [`forward`].
    fn forward_plane(yp: &mut [MaybeUninit<f32>], xp: &[f32], channel: (f32, f32, f32, f32), slope: f32) {
        // Plain locals (not captures) so that LLVM keeps them in registers and vectorises.
        let (m, ml, s, t) = channel;
        for (yv, &xv) in yp.iter_mut().zip(xp) {
            yv.write(leaky(((xv - m) - ml) * s + t, slope));
        }
    }
}

crate::simd::multiversion! {
    /// Adds a plane's `Σ dp` and `Σ dp · (x - mean)` to `acc` (see [`grad_sums`]).
    fn grad_sums_plane(acc: &mut Sums2, xp: &[f32], gp: &[f32], channel: (f32, f32, f32, f32), slope: f32) {
        let (m, ml, s, t) = channel;
        acc.add(xp, gp, move |xv, g| {
            let xm = (xv - m) - ml;
            let dp = leaky_grad(xm * s + t, g, slope);
            (dp, dp * xm)
        });
    }
}

crate::simd::multiversion! {
    /// One plane of [`input_grad`]: `dx = scale · dp + kx · (x - mean) + k0`.
    fn input_grad_plane(dxp: &mut [MaybeUninit<f32>], xp: &[f32], gp: &[f32], channel: (f32, f32, f32, f32), k: (f32, f32), slope: f32) {
        let (m, ml, s, t) = channel;
        let (k0, kx) = k;
        for ((o, &xv), &g) in dxp.iter_mut().zip(xp).zip(gp) {
            let xm = (xv - m) - ml;
            o.write(s * leaky_grad(xm * s + t, g, slope) + kx * xm + k0);
        }
    }
}

/// `[Σ dp; C] ++ [Σ dp · (x - mean); C]`.
fn grad_sums(isa: Isa, d: &Dims, aff: &Affine, x: &[f32], dy: &[f32]) -> Vec<f64> {
    let per_channel: Vec<(f64, f64)> = (0..d.c)
        .into_par_iter()
        .map(|c| {
            let mut acc = Sums2::new();
            for off in d.planes(c) {
                grad_sums_plane(
                    isa,
                    &mut acc,
                    &x[off..][..d.hw],
                    &dy[off..][..d.hw],
                    aff.at(c),
                    aff.slope,
                );
            }
            acc.total()
        })
        .collect();
    let (s0, s1): (Vec<f64>, Vec<f64>) = per_channel.into_iter().unzip();
    [s0, s1].concat()
}

/// `dx = scale · dp + kx · (x - mean) + k0`.
fn input_grad(isa: Isa, d: &Dims, op: &InputGrad<'_>, x: &[f32], dy: &[f32]) -> Vec<f32> {
    // Every element is written by its plane (no zero fill first).
    filled(x.len(), |dx| {
        dx.par_chunks_mut(d.hw)
            .zip(x.par_chunks(d.hw).zip(dy.par_chunks(d.hw)))
            .enumerate()
            .for_each(|(i, (dxp, (xp, gp)))| {
                let c = i % d.c;
                input_grad_plane(
                    isa,
                    dxp,
                    xp,
                    gp,
                    op.aff.at(c),
                    (op.k0[c], op.kx[c]),
                    op.aff.slope,
                );
            });
    })
}

// ---------------------------------------------------------------------------------------------
// Tests
// ---------------------------------------------------------------------------------------------

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};
    use candle_nn::{batch_norm, BatchNorm, BatchNormConfig, ModuleT, VarBuilder, VarMap};

    const EPS: f64 = 1e-5;
    const MOMENTUM: f64 = 0.1;
    const CFG: BatchNormConfig = BatchNormConfig {
        eps: EPS,
        remove_mean: true,
        affine: true,
        momentum: MOMENTUM,
    };

    /// A candle-nn `BatchNorm` with random affine parameters and running statistics, plus an
    /// input `x` and a random loss weighting `r` (loss = Σ y · r).
    struct Setup {
        x: Var,
        gamma: Var,
        beta: Var,
        bn: BatchNorm,
        r: Tensor,
        _vm: VarMap,
    }

    /// Seeded normal samples (splitmix64 and Box-Muller): the same data in every run, so
    /// that no run can draw an element onto the LeakyReLU's kink, where the two sides'
    /// rounding may pick different slopes.
    fn seeded(shape: impl Into<candle_core::Shape>, seed: u64, mean: f32, std: f32) -> Tensor {
        let shape = shape.into();
        let mut state = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ 0xD1B5_4A32_D192_ED03;
        let mut uniform = move || {
            state = state.wrapping_add(0x9E37_79B9_7F4A_7C15);
            let mut z = state;
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            ((z ^ (z >> 31)) >> 11) as f64 / (1u64 << 53) as f64
        };
        let values: Vec<f32> = (0..shape.elem_count())
            .map(|_| {
                let (u, v) = (uniform().max(1e-300), uniform());
                let n = (-2.0 * u.ln()).sqrt() * (std::f64::consts::TAU * v).cos();
                mean + std * n as f32
            })
            .collect();
        Tensor::from_vec(values, shape, &Device::Cpu).unwrap()
    }

    fn setup(shape: (usize, usize, usize, usize)) -> Setup {
        let dev = Device::Cpu;
        let c = shape.1;
        let seed = (shape.0 * 1_000_003 + shape.1 * 1009 + shape.2 * 31 + shape.3) as u64;
        let mut vm = VarMap::new();
        let vb = VarBuilder::from_varmap(&vm, DType::F32, &dev);
        let bn = batch_norm(c, CFG, vb.pp("bn")).unwrap();
        vm.set_one("bn.weight", seeded(c, seed, 1.0, 0.5)).unwrap();
        vm.set_one("bn.bias", seeded(c, seed + 1, 0.0, 0.5))
            .unwrap();
        vm.set_one("bn.running_mean", seeded(c, seed + 2, 0.0, 1.0))
            .unwrap();
        let rv = seeded(c, seed + 3, 0.0, 1.0)
            .abs()
            .unwrap()
            .affine(0.5, 0.5)
            .unwrap();
        vm.set_one("bn.running_var", rv).unwrap();
        let var = |name: &str| vm.data().lock().unwrap().get(name).unwrap().clone();
        let (gamma, beta) = (var("bn.weight"), var("bn.bias"));
        // Per-channel offsets and scales so that the statistics are non-trivial.
        let off = seeded((1, c, 1, 1), seed + 4, 0.0, 2.0);
        let scale = (seeded((1, c, 1, 1), seed + 5, 0.0, 1.0).abs().unwrap() + 0.5).unwrap();
        let x = seeded(shape, seed + 6, 0.0, 1.0)
            .broadcast_mul(&scale)
            .unwrap()
            .broadcast_add(&off)
            .unwrap();
        let x = Var::from_tensor(&x).unwrap();
        let r = seeded(shape, seed + 7, 0.0, 1.0);
        Setup {
            x,
            gamma,
            beta,
            bn,
            r,
            _vm: vm,
        }
    }

    fn leaky_ref(z: &Tensor, slope: f64) -> Tensor {
        if slope == 1.0 {
            z.clone()
        } else {
            z.maximum(&(z * slope).unwrap()).unwrap()
        }
    }

    /// Elementwise `|a - r| <= 1e-4 · (|r| + rms(r))`; returns the largest error / rms(r).
    fn assert_close(a: &Tensor, r: &Tensor, what: &str) -> f32 {
        assert_eq!(a.dims(), r.dims(), "{what} shape");
        let a = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let r = r.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let rms = (r.iter().map(|v| v * v).sum::<f32>() / r.len() as f32).sqrt();
        let rms = rms.max(1e-6);
        let mut worst = 0f32;
        for (i, (x, y)) in a.iter().zip(&r).enumerate() {
            let err = (x - y).abs();
            assert!(err <= 1e-4 * (y.abs() + rms), "{what} [{i}]: {x} vs {y}");
            worst = worst.max(err / rms);
        }
        worst
    }

    fn grads_of(y: &Tensor, s: &Setup) -> [Option<Tensor>; 3] {
        let g = (y * &s.r).unwrap().sum_all().unwrap().backward().unwrap();
        [&s.x, &s.gamma, &s.beta].map(|v| g.get(v).cloned())
    }

    fn check_train(shape: (usize, usize, usize, usize), slope: f64) {
        let s = setup(shape);
        let (rm0, rv0) = (
            s.bn.running_mean().copy().unwrap(),
            s.bn.running_var().copy().unwrap(),
        );
        let (y, mean, var) = batch_norm_leaky_train(&s.x, &s.gamma, &s.beta, EPS, slope).unwrap();
        let y_ref = leaky_ref(&s.bn.forward_t(&s.x, true).unwrap(), slope);
        let mut worst = vec![("y", assert_close(&y, &y_ref, "forward"))];

        // Running statistics: candle-nn updated its own in place during `forward_t`.
        let rm = ((rm0 * (1.0 - MOMENTUM)).unwrap() + (mean * MOMENTUM).unwrap()).unwrap();
        let rv = ((rv0 * (1.0 - MOMENTUM)).unwrap() + (var * MOMENTUM).unwrap()).unwrap();
        worst.push((
            "running_mean",
            assert_close(&rm, s.bn.running_mean(), "running mean"),
        ));
        worst.push((
            "running_var",
            assert_close(&rv, s.bn.running_var(), "running var"),
        ));

        let ours = grads_of(&y, &s);
        let reference = grads_of(&y_ref, &s);
        for ((a, r), name) in ours.iter().zip(&reference).zip(["dx", "dgamma", "dbeta"]) {
            let (a, r) = (a.as_ref().unwrap(), r.as_ref().unwrap());
            worst.push((name, assert_close(a, r, name)));
        }
        println!("train {shape:?} slope {slope}: max err / rms {worst:?}");
    }

    fn check_eval(shape: (usize, usize, usize, usize), slope: f64) {
        let s = setup(shape);
        let (rm, rv) = (s.bn.running_mean(), s.bn.running_var());
        let y = batch_norm_leaky_eval(&s.x, &s.gamma, &s.beta, rm, rv, EPS, slope).unwrap();
        let y_ref = leaky_ref(&s.bn.forward_t(&s.x, false).unwrap(), slope);
        let mut worst = vec![("y", assert_close(&y, &y_ref, "eval forward"))];
        let ours = grads_of(&y, &s);
        let reference = grads_of(&y_ref, &s);
        for ((a, r), name) in ours.iter().zip(&reference).zip(["dx", "dgamma", "dbeta"]) {
            let (a, r) = (a.as_ref().unwrap(), r.as_ref().unwrap());
            worst.push((name, assert_close(a, r, name)));
        }
        println!("eval {shape:?} slope {slope}: max err / rms {worst:?}");
    }

    const SHAPES: [(usize, usize, usize, usize); 4] =
        [(4, 16, 64, 64), (3, 64, 16, 16), (2, 3, 5, 7), (1, 2, 1, 3)];

    /// The AVX-512, AVX2 and baseline builds of the four slice kernels (as far as this CPU
    /// runs them) agree on the same inputs: plane sizes that are not multiples of any vector
    /// width, a negative slope, a large mean.
    #[test]
    fn simd_paths_agree() {
        let d = Dims {
            b: 3,
            c: 5,
            hw: 37 * 11,
        };
        let x: Vec<f32> = seeded(d.b * d.c * d.hw, 11, 0.0, 2.0)
            .to_vec1::<f32>()
            .unwrap()
            .into_iter()
            .map(|v| v + 300.0)
            .collect();
        let dy = seeded(x.len(), 12, 0.0, 1.0).to_vec1::<f32>().unwrap();
        let stats = channel_stats(Isa::Scalar, &d, &x);
        let invstd: Vec<f64> = stats[d.c..]
            .iter()
            .map(|v| 1.0 / (v + EPS).sqrt())
            .collect();
        let gamma: Vec<f32> = (0..d.c).map(|c| 0.5 + c as f32 * 0.3).collect();
        let beta: Vec<f32> = (0..d.c).map(|c| c as f32 * 0.2 - 0.4).collect();
        let aff = Affine::new(&stats[..d.c], &invstd, &gamma, &beta, 0.2);
        let k0: Vec<f32> = (0..d.c).map(|c| c as f32 * 0.01).collect();
        let kx: Vec<f32> = (0..d.c).map(|c| -(c as f32) * 0.02).collect();
        let op = InputGrad {
            aff: &aff,
            k0: &k0,
            kx: &kx,
        };
        let reference = (
            stats.clone(),
            forward(Isa::Scalar, &d, &aff, &x),
            grad_sums(Isa::Scalar, &d, &aff, &x, &dy),
            input_grad(Isa::Scalar, &d, &op, &x, &dy),
        );
        let close32 = |a: &[f32], b: &[f32], what: &str| {
            for (i, (u, v)) in a.iter().zip(b).enumerate() {
                assert!(
                    (u - v).abs() <= 1e-5 * (1.0 + v.abs()),
                    "{what}[{i}]: {u} vs {v}"
                );
            }
        };
        let close64 = |a: &[f64], b: &[f64], what: &str| {
            for (i, (u, v)) in a.iter().zip(b).enumerate() {
                assert!(
                    (u - v).abs() <= 1e-9 * (1.0 + v.abs()),
                    "{what}[{i}]: {u} vs {v}"
                );
            }
        };
        for isa in [Isa::Avx512, Isa::Avx2] {
            if !isa.supported() {
                continue;
            }
            close64(
                &channel_stats(isa, &d, &x),
                &reference.0,
                &format!("{isa:?} statistics"),
            );
            close32(
                &forward(isa, &d, &aff, &x),
                &reference.1,
                &format!("{isa:?} forward"),
            );
            close64(
                &grad_sums(isa, &d, &aff, &x, &dy),
                &reference.2,
                &format!("{isa:?} gradient sums"),
            );
            close32(
                &input_grad(isa, &d, &op, &x, &dy),
                &reference.3,
                &format!("{isa:?} input gradient"),
            );
        }
    }

    #[test]
    fn train_matches_candle_nn() {
        for shape in SHAPES {
            check_train(shape, 0.2);
        }
    }

    #[test]
    fn train_without_activation_matches_candle_nn() {
        for shape in SHAPES {
            check_train(shape, 1.0);
        }
    }

    #[test]
    fn eval_matches_candle_nn() {
        for shape in SHAPES {
            check_eval(shape, 0.2);
            check_eval(shape, 1.0);
        }
    }

    /// Statistics against an f64 reference on data with a mean far larger than its spread.
    #[test]
    fn statistics_with_large_offset() {
        let dev = Device::Cpu;
        let (b, c, hw) = (3, 4, 50);
        let x = (seeded((b, c, 5, 10), 13, 0.0, 0.01) + 1000.0).unwrap();
        let ones = Tensor::ones(c, DType::F32, &dev).unwrap();
        let zeros = Tensor::zeros(c, DType::F32, &dev).unwrap();
        let (y, mean, var) = batch_norm_leaky_train(&x, &ones, &zeros, 0.0, 1.0).unwrap();
        let xv = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (mean, var) = (
            mean.to_vec1::<f32>().unwrap(),
            var.to_vec1::<f32>().unwrap(),
        );
        let n = (b * hw) as f64;
        for ci in 0..c {
            let vals: Vec<f64> = (0..b)
                .flat_map(|bi| xv[(bi * c + ci) * hw..][..hw].iter().map(|&v| f64::from(v)))
                .collect();
            let m = vals.iter().sum::<f64>() / n;
            let v = vals.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / (n - 1.0);
            assert!(
                (f64::from(mean[ci]) - m).abs() <= 1e-7 * m.abs(),
                "mean {ci}"
            );
            assert!(
                (f64::from(var[ci]) - v).abs() <= 1e-3 * v,
                "var {ci}: {} vs {v}",
                var[ci]
            );
        }
        // Normalised output has zero mean and (biased) unit variance per channel, although
        // rounding the mean to f32 alone would shift it by up to ulp(1000) / 2 / 0.01 = 3e-3.
        let m = y
            .mean_keepdim(0)
            .unwrap()
            .mean_keepdim(2)
            .unwrap()
            .mean_keepdim(3)
            .unwrap();
        let ms = m.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        assert!(ms.iter().all(|v| v.abs() < 1e-4), "output mean {ms:?}");
        let sq = y
            .sqr()
            .unwrap()
            .mean_keepdim(0)
            .unwrap()
            .mean_keepdim(2)
            .unwrap();
        let sq = sq
            .mean_keepdim(3)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap();
        assert!(
            sq.iter().all(|v| (v - 1.0).abs() < 1e-4),
            "output var {sq:?}"
        );
    }

    /// Gradients only for the parameters that need them, non-contiguous input.
    #[test]
    fn partial_gradients_and_strided_input() {
        let s = setup((2, 5, 6, 7));
        let xt = s.x.as_tensor().transpose(2, 3).unwrap();
        assert!(!xt.is_contiguous());
        let xc = Tensor::from_vec(
            xt.flatten_all().unwrap().to_vec1::<f32>().unwrap(),
            xt.dims(),
            &Device::Cpu,
        )
        .unwrap();
        let (y, _, _) = batch_norm_leaky_train(&xc, &s.gamma, &s.beta, EPS, 0.2).unwrap();
        let y_ref = leaky_ref(&s.bn.forward_t(&xc, true).unwrap(), 0.2);
        assert_close(&y, &y_ref, "forward (x without grad)");
        let r = seeded(y.dims(), 14, 0.0, 1.0);
        let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_ref = (&y_ref * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert!(g.get(&xc).is_none());
        for (v, name) in [(&s.gamma, "dgamma"), (&s.beta, "dbeta")] {
            assert_close(g.get(v).unwrap(), g_ref.get(v).unwrap(), name);
        }

        // Strided x that needs a gradient: the gradient flows back through the copy.
        let (y, _, _) = batch_norm_leaky_train(&xt, &s.gamma, &s.beta, EPS, 0.2).unwrap();
        let y_ref = leaky_ref(&s.bn.forward_t(&xt, true).unwrap(), 0.2);
        assert_close(&y, &y_ref, "strided forward");
        let r = seeded(y.dims(), 14, 0.0, 1.0);
        let g = (&y * &r).unwrap().sum_all().unwrap().backward().unwrap();
        let g_ref = (&y_ref * &r)
            .unwrap()
            .sum_all()
            .unwrap()
            .backward()
            .unwrap();
        assert_close(g.get(&s.x).unwrap(), g_ref.get(&s.x).unwrap(), "strided dx");

        // Eval mode with only x needing a gradient.
        let gamma = s.gamma.as_detached_tensor();
        let beta = s.beta.as_detached_tensor();
        let (rm, rv) = (s.bn.running_mean(), s.bn.running_var());
        let y = batch_norm_leaky_eval(&s.x, &gamma, &beta, rm, rv, EPS, 0.2).unwrap();
        let g = y.sum_all().unwrap().backward().unwrap();
        assert!(g.get(&s.gamma).is_none() && g.get(&s.beta).is_none());
        assert_eq!(g.get(&s.x).unwrap().dims(), s.x.dims());
    }

    #[test]
    fn errors_instead_of_panics() {
        let dev = Device::Cpu;
        let x = Tensor::zeros((2, 3, 4, 4), DType::F32, &dev).unwrap();
        let p3 = Tensor::ones(3, DType::F32, &dev).unwrap();
        let p4 = Tensor::ones(4, DType::F32, &dev).unwrap();
        let train = |x: &Tensor, g: &Tensor, b: &Tensor, eps: f64, slope: f64| {
            batch_norm_leaky_train(x, g, b, eps, slope).is_err()
        };
        assert!(!train(&x, &p3, &p3, EPS, 0.2), "valid call");
        assert!(train(&x, &p4, &p3, EPS, 0.2), "gamma shape");
        assert!(train(&x, &p3, &p4, EPS, 0.2), "beta shape");
        assert!(train(&x, &p3, &p3, -1.0, 0.2), "negative eps");
        assert!(train(&x, &p3, &p3, EPS, f64::NAN), "nan slope");
        let x64 = x.to_dtype(DType::F64).unwrap();
        assert!(train(&x64, &p3, &p3, EPS, 0.2), "f64 x");
        let p3_64 = p3.to_dtype(DType::F64).unwrap();
        assert!(train(&x, &p3_64, &p3, EPS, 0.2), "f64 gamma");
        let x3 = Tensor::zeros((3, 4, 4), DType::F32, &dev).unwrap();
        assert!(train(&x3, &p3, &p3, EPS, 0.2), "rank 3");
        let x0 = Tensor::zeros((0, 3, 4, 4), DType::F32, &dev).unwrap();
        assert!(train(&x0, &p3, &p3, EPS, 0.2), "empty batch");
        let x1 = Tensor::zeros((1, 3, 1, 1), DType::F32, &dev).unwrap();
        assert!(train(&x1, &p3, &p3, EPS, 0.2), "one value per channel");
        let eval =
            |m: &Tensor, v: &Tensor| batch_norm_leaky_eval(&x, &p3, &p3, m, v, EPS, 0.2).is_err();
        assert!(!eval(&p3, &p3), "valid eval call");
        assert!(eval(&p4, &p3), "mean shape");
        assert!(eval(&p3, &p4), "var shape");
        assert!(eval(&p3_64, &p3), "f64 mean");
        // One value per channel is fine in evaluation mode.
        assert!(batch_norm_leaky_eval(&x1, &p3, &p3, &p3, &p3, EPS, 0.2).is_ok());
    }
}
