//! 2D convolutions used by the models (PyTorch layouts).
//!
//! `conv2d`: `x [B, Cin, H, W]`, `w [Cout, Cin, KH, KW]`, optional bias `[Cout]`.
//! `conv_transpose2d`: `x [B, Cin, H, W]`, `w [Cin, Cout, KH, KW]`, output
//! `(H - 1) * stride - 2 * padding + KH`.

use candle_core::{Result, Tensor};

/// Convolution with square kernel, stride and padding.
pub fn conv2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let y = x.conv2d(w, padding, stride, 1, 1)?;
    match b {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
        None => Ok(y),
    }
}

/// Transposed convolution with square kernel, stride and padding.
pub fn conv_transpose2d(
    x: &Tensor,
    w: &Tensor,
    b: Option<&Tensor>,
    stride: usize,
    padding: usize,
) -> Result<Tensor> {
    let y = x.conv_transpose2d(w, padding, 0, stride, 1)?;
    match b {
        Some(b) => y.broadcast_add(&b.reshape((1, (), 1, 1))?),
        None => Ok(y),
    }
}
