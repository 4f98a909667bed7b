//! vcdn's CPU kernels: the operations its convolutional networks (the Transporter's feature
//! extractor, keypoint detector and refiner) run on, as differentiable candle custom ops.
//!
//! candle 0.11's own CPU convolutions are a scalar im2col and, for every backward pass and
//! every transposed convolution, a direct loop without GEMM; its BatchNorm is a dozen
//! broadcast ops. These replace them:
//!
//! - [`conv2d`], [`conv_transpose2d`]: forward and backward as direct convolutions over tap
//!   lists with register-blocked AVX-512 or AVX2 microkernels (phase planes for strided
//!   layers), and im2col/col2im plus one GEMM where no such path applies (see [`conv`] for
//!   the math and the layouts);
//! - [`conv_leaky_inference`]: a convolution with the LeakyReLU applied in place (inference);
//! - [`batch_norm_leaky_train`], [`batch_norm_leaky_eval`]: BatchNorm2d and LeakyReLU as one
//!   op (see [`norm`]);
//! - [`FusedMlp`]: a stack of linear layers with ReLU between them on plain f32 rows, for the
//!   graph networks' inference (see [`mlp`]);
//! - [`resample::resize_planar`]: the perception's antialiased input resize, bit for bit
//!   `image`'s (see [`resample`]).
//!
//! The SIMD path is chosen once at run time from the CPU's features ([`isa`]): AVX-512
//! (avx512f with AVX2 and FMA), AVX2 (with FMA), or portable scalar code; the environment
//! variable `VCDN_SIMD=avx2` (or `scalar`) caps it, so one binary built for the baseline
//! `x86-64` target runs, and can compare, every path.
//!
//! Every op takes and returns f32 CPU tensors in NCHW layout and gives an error (never a
//! panic) for shapes, dtypes or devices it does not support.

pub mod conv;
mod direct;
pub mod mlp;
pub mod norm;
pub mod peak;
pub mod resample;
pub mod simd;

pub use conv::{conv2d, conv_leaky_inference, conv_transpose2d};
pub use mlp::FusedMlp;
pub use norm::{batch_norm_leaky_eval, batch_norm_leaky_train};
pub use peak::fma_peak_gflops;
pub use simd::{isa, Isa};
