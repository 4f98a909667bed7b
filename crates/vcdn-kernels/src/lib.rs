//! vcdn's CPU kernels: the operations its convolutional networks (the Transporter's feature
//! extractor, keypoint detector and refiner) run on, as differentiable candle custom ops.
//!
//! candle 0.11's own CPU convolutions are a scalar im2col and, for every backward pass and
//! every transposed convolution, a direct loop without GEMM; its BatchNorm is a dozen
//! broadcast ops. These replace them:
//!
//! - [`conv2d`], [`conv_transpose2d`]: im2col/col2im over pixel tiles plus one GEMM, forward
//!   and backward (see [`conv`] for the math and the layouts);
//! - [`conv_leaky_inference`]: a convolution with the LeakyReLU applied in place (inference);
//! - [`batch_norm_leaky_train`], [`batch_norm_leaky_eval`]: BatchNorm2d and LeakyReLU as one
//!   op (see [`norm`]).
//!
//! Every op takes and returns f32 CPU tensors in NCHW layout and gives an error (never a
//! panic) for shapes, dtypes or devices it does not support.

pub mod conv;
pub mod norm;

pub use conv::{conv2d, conv_leaky_inference, conv_transpose2d};
pub use norm::{batch_norm_leaky_eval, batch_norm_leaky_train};
