//! Inference-only multilayer perceptrons on plain f32 rows: every layer of a stack (linear,
//! then ReLU between layers) applied to a block of rows while it sits in L1, with no tensor
//! allocated between layers.
//!
//! vcdn's inference and dynamics modules are stacks of narrow layers (64 wide) applied to a
//! few thousand rows (one per keypoint or pair of a batch of windows). As candle ops, each
//! layer is a GEMM call, a broadcast bias add and a ReLU, each its own allocation and thread
//! dispatch, which cost more than the arithmetic at these sizes. Here one call runs the whole
//! stack.
//!
//! # Layout
//!
//! Layer `l` maps `x: [rows, in]` to `y = x · Wᵀ + b: [rows, out]` (row-major, `W: [out, in]`
//! as in PyTorch and candle-nn). The kernel keeps `W` transposed, `[in, out]`, so that one
//! input value times one contiguous row of `Wᵀ` updates a run of outputs: a block of
//! [`ROWS`] rows × [`LANES`] outputs is accumulated in registers over the inputs (one load of
//! `Wᵀ` per `ROWS` fused multiply-adds). Outputs beyond the last full block of [`LANES`] are
//! dot products of the input row with `W`'s rows, accumulated lane-wise and summed at the end.
//!
//! The body is compiled for AVX-512, for AVX2 + FMA and for baseline x86-64 (separate multiply
//! and add there: a software `fma` would be slower than both), chosen by [`crate::isa`].

use crate::simd::Isa;

/// Rows accumulated together: each loaded run of `Wᵀ` feeds this many rows.
pub const ROWS: usize = 4;
/// Outputs accumulated together per row (one AVX-512 register, two AVX2 registers).
pub const LANES: usize = 16;

/// One linear layer, its weight kept both ways (see the module doc).
#[derive(Debug, Clone)]
struct Layer {
    inputs: usize,
    outputs: usize,
    /// `[in, out]`.
    weight_t: Vec<f32>,
    /// `padded` = `out` rounded up to [`LANES`].
    padded: usize,
    /// `[in, padded]`: `weight_t` with zero columns, so that the SIMD paths load whole vectors.
    weight_t_padded: Vec<f32>,
    /// `[padded]`.
    bias_padded: Vec<f32>,
    /// `[out, in]`.
    weight: Vec<f32>,
    bias: Vec<f32>,
}

/// A stack of linear layers with ReLU between them (not after the last), for inference.
#[derive(Debug, Clone)]
pub struct FusedMlp {
    layers: Vec<Layer>,
    widest: usize,
}

impl FusedMlp {
    /// The stack of `layers`, each `(weight [out, in] row-major, bias [out], out, in)`. An error
    /// names the first layer whose sizes do not fit or do not chain.
    pub fn new(layers: &[(&[f32], &[f32], usize, usize)]) -> Result<Self, String> {
        if layers.is_empty() {
            return Err("an MLP needs at least one layer".into());
        }
        let mut built = Vec::with_capacity(layers.len());
        for (l, &(weight, bias, outputs, inputs)) in layers.iter().enumerate() {
            if inputs == 0 || outputs == 0 {
                return Err(format!("layer {l} of the MLP has no inputs or no outputs"));
            }
            if weight.len() != outputs * inputs || bias.len() != outputs {
                return Err(format!(
                    "layer {l} of the MLP: a {outputs}x{inputs} weight needs {} values and {outputs} biases, got {} and {}",
                    outputs * inputs,
                    weight.len(),
                    bias.len()
                ));
            }
            if let Some(prev) = built.last().map(|p: &Layer| p.outputs) {
                if prev != inputs {
                    return Err(format!(
                        "layer {l} of the MLP takes {inputs} inputs, the layer before gives {prev}"
                    ));
                }
            }
            let mut weight_t = vec![0f32; inputs * outputs];
            for o in 0..outputs {
                for i in 0..inputs {
                    weight_t[i * outputs + o] = weight[o * inputs + i];
                }
            }
            let padded = outputs.div_ceil(LANES) * LANES;
            let mut weight_t_padded = vec![0f32; inputs * padded];
            for i in 0..inputs {
                weight_t_padded[i * padded..i * padded + outputs]
                    .copy_from_slice(&weight_t[i * outputs..(i + 1) * outputs]);
            }
            let mut bias_padded = vec![0f32; padded];
            bias_padded[..outputs].copy_from_slice(bias);
            built.push(Layer {
                inputs,
                outputs,
                weight_t,
                padded,
                weight_t_padded,
                bias_padded,
                weight: weight.to_vec(),
                bias: bias.to_vec(),
            });
        }
        let widest = built
            .iter()
            .map(|l| l.inputs.max(l.outputs))
            .max()
            .unwrap_or(0);
        Ok(FusedMlp {
            layers: built,
            widest,
        })
    }

    /// Width of an input row.
    pub fn inputs(&self) -> usize {
        self.layers[0].inputs
    }

    /// Width of an output row.
    pub fn outputs(&self) -> usize {
        self.layers[self.layers.len() - 1].outputs
    }

    /// `out = mlp(x)` for `rows` rows (`x: [rows, inputs]`, `out: [rows, outputs]`), on the
    /// instruction set `isa` (normally [`crate::isa`]), in the calling thread.
    ///
    /// # Panics
    /// When the slices do not hold `rows` rows of the MLP's widths (a caller's bug, not data).
    pub fn forward(&self, isa: Isa, x: &[f32], rows: usize, out: &mut [f32]) {
        assert_eq!(x.len(), rows * self.inputs(), "MLP input rows");
        self.forward_rows(isa, x, rows, &|r| r * self.inputs(), out);
    }

    /// `out[r] = mlp(x[offsets[r]..offsets[r] + inputs])`: rows read where they lie, which may
    /// overlap (the windows of consecutive frames of a sequence, for a temporal convolution,
    /// need no copy into columns first), split over the rayon threads like
    /// [`FusedMlp::forward_parallel`].
    ///
    /// # Panics
    /// When a row reaches past `x` or `out` does not hold `offsets.len()` rows.
    pub fn forward_gather(&self, isa: Isa, x: &[f32], offsets: &[usize], out: &mut [f32]) {
        use rayon::prelude::*;
        let (i, o) = (self.inputs(), self.outputs());
        assert!(
            offsets.iter().all(|&s| s + i <= x.len()),
            "MLP rows inside the input"
        );
        let rows = offsets.len();
        let threads = rayon::current_num_threads();
        if threads < 2 || rows < 2 * PARALLEL_ROWS {
            return self.forward_rows(isa, x, rows, &|r| offsets[r], out);
        }
        let per_task = rows.div_ceil(threads).max(PARALLEL_ROWS).div_ceil(ROWS) * ROWS;
        offsets
            .par_chunks(per_task)
            .zip(out.par_chunks_mut(per_task * o))
            .for_each(|(offsets, out)| {
                self.forward_rows(isa, x, offsets.len(), &|r| offsets[r], out)
            });
    }

    /// [`FusedMlp::forward_gather`] in the calling thread (for callers that split the work
    /// over threads themselves).
    ///
    /// # Panics
    /// When a row reaches past `x` or `out` does not hold `offsets.len()` rows.
    pub fn forward_offsets(&self, isa: Isa, x: &[f32], offsets: &[usize], out: &mut [f32]) {
        let i = self.inputs();
        assert!(
            offsets.iter().all(|&s| s + i <= x.len()),
            "MLP rows inside the input"
        );
        self.forward_rows(isa, x, offsets.len(), &|r| offsets[r], out);
    }

    /// The stack on `rows` rows, row `r` of the input starting at `x[start(r)]`.
    fn forward_rows(
        &self,
        isa: Isa,
        x: &[f32],
        rows: usize,
        start: &dyn Fn(usize) -> usize,
        out: &mut [f32],
    ) {
        assert_eq!(out.len(), rows * self.outputs(), "MLP output rows");
        let last = self.layers.len() - 1;
        // Layer l > 0 reads buffer (l - 1) % 2 and writes buffer l % 2 (the last: `out`).
        let mut buffers = [
            vec![0f32; ROWS * self.widest],
            vec![0f32; ROWS * self.widest],
        ];
        // The block's input rows, copied together (they stay in L1 for the first layer).
        let inputs = self.inputs();
        let mut staged = vec![0f32; ROWS * inputs];
        for first in (0..rows).step_by(ROWS) {
            let r = ROWS.min(rows - first);
            for k in 0..r {
                let s = start(first + k);
                staged[k * inputs..(k + 1) * inputs].copy_from_slice(&x[s..s + inputs]);
            }
            let x = &staged[..r * inputs];
            let o = self.outputs();
            let out = &mut out[first * o..(first + r) * o];
            for (l, layer) in self.layers.iter().enumerate() {
                let relu = l < last;
                let [even, odd] = &mut buffers;
                let (input, output): (&[f32], &mut [f32]) = match (l == 0, l % 2 == 1) {
                    (true, _) => (x, even),
                    (false, true) => (even, odd),
                    (false, false) => (odd, even),
                };
                let input = &input[..r * layer.inputs];
                if l == last {
                    dense(isa, layer, input, r, relu, out);
                } else {
                    dense(isa, layer, input, r, relu, &mut output[..r * layer.outputs]);
                }
            }
        }
    }
}

impl FusedMlp {
    /// [`FusedMlp::forward`] with the rows split over the rayon threads when there are enough
    /// of them to pay for the hand-off (a block of [`PARALLEL_ROWS`] rows at least per task).
    pub fn forward_parallel(&self, isa: Isa, x: &[f32], rows: usize, out: &mut [f32]) {
        use rayon::prelude::*;
        let threads = rayon::current_num_threads();
        if threads < 2 || rows < 2 * PARALLEL_ROWS {
            return self.forward(isa, x, rows, out);
        }
        let per_task = rows.div_ceil(threads).max(PARALLEL_ROWS).div_ceil(ROWS) * ROWS;
        let (i, o) = (self.inputs(), self.outputs());
        x.par_chunks(per_task * i)
            .zip(out.par_chunks_mut(per_task * o))
            .for_each(|(x, out)| self.forward(isa, x, x.len() / i, out));
    }
}

/// Fewest rows per task of [`FusedMlp::forward_parallel`] (about 50 µs of work at 64 wide).
pub const PARALLEL_ROWS: usize = 256;

/// One layer on `rows <= ROWS` rows, dispatched on `isa`.
fn dense(isa: Isa, layer: &Layer, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
    assert!(isa.supported(), "{isa:?} is not supported by this CPU");
    assert!(rows <= ROWS && x.len() == rows * layer.inputs && y.len() == rows * layer.outputs);
    assert!(layer.weight_t_padded.len() == layer.inputs * layer.padded);
    assert!(layer.bias_padded.len() == layer.padded && layer.padded.is_multiple_of(LANES));
    match isa {
        // SAFETY: the CPU supports the features (checked above), and the slices hold what the
        // kernels read and write (`rows` rows of `x` and `y`, the padded weights and bias).
        #[cfg(target_arch = "x86_64")]
        Isa::Avx512 => unsafe { x86::dense_avx512(layer, x, rows, relu, y) },
        #[cfg(target_arch = "x86_64")]
        Isa::Avx2 => unsafe { x86::dense_avx2(layer, x, rows, relu, y) },
        _ => dense_generic::<false>(layer, x, rows, relu, y),
    }
}

/// Outputs at most this wide are dot products of the input row with `W`'s rows (a vector
/// block would be mostly padding).
const DOT_OUTPUTS: usize = 2;

#[cfg(target_arch = "x86_64")]
mod x86 {
    use super::{Layer, DOT_OUTPUTS, LANES};
    use std::arch::x86_64::*;

    /// `R` rows x `C` vectors of 16 outputs from `o0`, accumulated in registers over every
    /// input; outputs past `layer.outputs` are not stored.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn block512<const R: usize, const C: usize>(
        layer: &Layer,
        x: *const f32,
        o0: usize,
        relu: bool,
        y: *mut f32,
    ) {
        let (inputs, padded, outputs) = (layer.inputs, layer.padded, layer.outputs);
        let wp = layer.weight_t_padded.as_ptr();
        let mut acc = [[_mm512_setzero_ps(); C]; R];
        for c in 0..C {
            let b = _mm512_loadu_ps(layer.bias_padded.as_ptr().add(o0 + 16 * c));
            for row in acc.iter_mut() {
                row[c] = b;
            }
        }
        for i in 0..inputs {
            let mut w = [_mm512_setzero_ps(); C];
            for (c, w) in w.iter_mut().enumerate() {
                *w = _mm512_loadu_ps(wp.add(i * padded + o0 + 16 * c));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let xb = _mm512_set1_ps(*x.add(r * inputs + i));
                for c in 0..C {
                    row[c] = _mm512_fmadd_ps(xb, w[c], row[c]);
                }
            }
        }
        let zero = _mm512_setzero_ps();
        for (r, row) in acc.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                let start = o0 + 16 * c;
                if start >= outputs {
                    continue;
                }
                let v = if relu { _mm512_max_ps(v, zero) } else { v };
                let n = (outputs - start).min(16);
                let mask: __mmask16 = if n == 16 { 0xffff } else { (1u16 << n) - 1 };
                _mm512_mask_storeu_ps(y.add(r * outputs + start), mask, v);
            }
        }
    }

    /// As [`block512`] with 8-wide AVX2 vectors.
    #[target_feature(enable = "avx2,fma")]
    #[inline]
    unsafe fn block256<const R: usize, const C: usize>(
        layer: &Layer,
        x: *const f32,
        o0: usize,
        relu: bool,
        y: *mut f32,
    ) {
        let (inputs, padded, outputs) = (layer.inputs, layer.padded, layer.outputs);
        let wp = layer.weight_t_padded.as_ptr();
        let mut acc = [[_mm256_setzero_ps(); C]; R];
        for c in 0..C {
            let b = _mm256_loadu_ps(layer.bias_padded.as_ptr().add(o0 + 8 * c));
            for row in acc.iter_mut() {
                row[c] = b;
            }
        }
        for i in 0..inputs {
            let mut w = [_mm256_setzero_ps(); C];
            for (c, w) in w.iter_mut().enumerate() {
                *w = _mm256_loadu_ps(wp.add(i * padded + o0 + 8 * c));
            }
            for (r, row) in acc.iter_mut().enumerate() {
                let xb = _mm256_set1_ps(*x.add(r * inputs + i));
                for c in 0..C {
                    row[c] = _mm256_fmadd_ps(xb, w[c], row[c]);
                }
            }
        }
        let zero = _mm256_setzero_ps();
        let lane = _mm256_setr_epi32(0, 1, 2, 3, 4, 5, 6, 7);
        for (r, row) in acc.iter().enumerate() {
            for (c, &v) in row.iter().enumerate() {
                let start = o0 + 8 * c;
                if start >= outputs {
                    continue;
                }
                let v = if relu { _mm256_max_ps(v, zero) } else { v };
                let n = (outputs - start).min(8) as i32;
                let mask = _mm256_cmpgt_epi32(_mm256_set1_epi32(n), lane);
                _mm256_maskstore_ps(y.add(r * outputs + start), mask, v);
            }
        }
    }

    /// Dot products for narrow outputs (see [`DOT_OUTPUTS`]), 16 inputs at a time.
    #[target_feature(enable = "avx512f")]
    #[inline]
    unsafe fn dots512(layer: &Layer, x: &[f32], rows: usize, relu: bool, y: &mut [f32]) {
        let (inputs, outputs) = (layer.inputs, layer.outputs);
        let full = inputs / 16 * 16;
        let tail: __mmask16 = ((1u32 << (inputs - full)) - 1) as u16;
        for o in 0..outputs {
            let w = layer.weight.as_ptr().add(o * inputs);
            for r in 0..rows {
                let xr = x.as_ptr().add(r * inputs);
                let mut acc = _mm512_setzero_ps();
                for i in (0..full).step_by(16) {
                    acc =
                        _mm512_fmadd_ps(_mm512_loadu_ps(xr.add(i)), _mm512_loadu_ps(w.add(i)), acc);
                }
                if tail != 0 {
                    acc = _mm512_fmadd_ps(
                        _mm512_maskz_loadu_ps(tail, xr.add(full)),
                        _mm512_maskz_loadu_ps(tail, w.add(full)),
                        acc,
                    );
                }
                let v = _mm512_reduce_add_ps(acc) + layer.bias[o];
                y[r * outputs + o] = if relu { v.max(0.0) } else { v };
            }
        }
    }

    /// Dispatches `R` rows over vector groups of `C` (at most `MAXC`) vectors.
    macro_rules! blocks {
        ($block:ident, $width:expr, $maxc:expr, $layer:expr, $x:expr, $rows:expr, $relu:expr, $y:expr) => {{
            let layer: &Layer = $layer;
            let chunks = layer.padded / $width;
            let mut c0 = 0;
            while c0 < chunks {
                let c = ($maxc).min(chunks - c0);
                let o0 = c0 * $width;
                let (x, y) = ($x.as_ptr(), $y.as_mut_ptr());
                match ($rows, c) {
                    (1, 1) => $block::<1, 1>(layer, x, o0, $relu, y),
                    (1, 2) => $block::<1, 2>(layer, x, o0, $relu, y),
                    (1, 3) => $block::<1, 3>(layer, x, o0, $relu, y),
                    (1, _) => $block::<1, 4>(layer, x, o0, $relu, y),
                    (2, 1) => $block::<2, 1>(layer, x, o0, $relu, y),
                    (2, 2) => $block::<2, 2>(layer, x, o0, $relu, y),
                    (2, 3) => $block::<2, 3>(layer, x, o0, $relu, y),
                    (2, _) => $block::<2, 4>(layer, x, o0, $relu, y),
                    (3, 1) => $block::<3, 1>(layer, x, o0, $relu, y),
                    (3, 2) => $block::<3, 2>(layer, x, o0, $relu, y),
                    (3, 3) => $block::<3, 3>(layer, x, o0, $relu, y),
                    (3, _) => $block::<3, 4>(layer, x, o0, $relu, y),
                    (_, 1) => $block::<4, 1>(layer, x, o0, $relu, y),
                    (_, 2) => $block::<4, 2>(layer, x, o0, $relu, y),
                    (_, 3) => $block::<4, 3>(layer, x, o0, $relu, y),
                    (_, _) => $block::<4, 4>(layer, x, o0, $relu, y),
                }
                c0 += c;
            }
        }};
    }

    /// One layer with AVX-512: 4 rows x 64 outputs in 16 registers.
    #[target_feature(enable = "avx512f,avx2,fma")]
    pub(super) unsafe fn dense_avx512(
        layer: &Layer,
        x: &[f32],
        rows: usize,
        relu: bool,
        y: &mut [f32],
    ) {
        debug_assert!((1..=super::ROWS).contains(&rows) && LANES == 16);
        if layer.outputs <= DOT_OUTPUTS {
            return dots512(layer, x, rows, relu, y);
        }
        blocks!(block512, 16, 4, layer, x, rows, relu, y);
    }

    /// One layer with AVX2: 4 rows x 16 outputs in 8 registers (16 in all).
    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn dense_avx2(
        layer: &Layer,
        x: &[f32],
        rows: usize,
        relu: bool,
        y: &mut [f32],
    ) {
        debug_assert!((1..=super::ROWS).contains(&rows));
        if layer.outputs <= DOT_OUTPUTS {
            return super::dense_generic::<true>(layer, x, rows, relu, y);
        }
        blocks!(block256, 8, 2, layer, x, rows, relu, y);
    }
}

/// `a · b + c`, fused where the instruction set has FMA.
#[inline(always)]
fn madd<const FMA: bool>(a: f32, b: f32, c: f32) -> f32 {
    if FMA {
        a.mul_add(b, c)
    } else {
        a * b + c
    }
}

#[inline(always)]
fn dense_generic<const FMA: bool>(
    layer: &Layer,
    x: &[f32],
    rows: usize,
    relu: bool,
    y: &mut [f32],
) {
    let (inputs, outputs) = (layer.inputs, layer.outputs);
    let act = |v: f32| if relu { v.max(0.0) } else { v };
    let full = outputs / LANES * LANES;
    // Register blocks: ROWS rows x LANES outputs over every input.
    let mut o0 = 0;
    while o0 < full {
        let bias: &[f32; LANES] = layer.bias[o0..o0 + LANES].try_into().expect("lanes");
        if rows == ROWS {
            let mut acc = [*bias; ROWS];
            for i in 0..inputs {
                let w: &[f32; LANES] = layer.weight_t[i * outputs + o0..i * outputs + o0 + LANES]
                    .try_into()
                    .expect("lanes");
                for (r, acc) in acc.iter_mut().enumerate() {
                    let xv = x[r * inputs + i];
                    for c in 0..LANES {
                        acc[c] = madd::<FMA>(xv, w[c], acc[c]);
                    }
                }
            }
            for (r, acc) in acc.iter().enumerate() {
                for c in 0..LANES {
                    y[r * outputs + o0 + c] = act(acc[c]);
                }
            }
        } else {
            for r in 0..rows {
                let mut acc = *bias;
                for i in 0..inputs {
                    let w = &layer.weight_t[i * outputs + o0..i * outputs + o0 + LANES];
                    let xv = x[r * inputs + i];
                    for c in 0..LANES {
                        acc[c] = madd::<FMA>(xv, w[c], acc[c]);
                    }
                }
                for c in 0..LANES {
                    y[r * outputs + o0 + c] = act(acc[c]);
                }
            }
        }
        o0 += LANES;
    }
    // The outputs left over: dot products with W's rows, lane-wise partial sums.
    for o in full..outputs {
        let w = &layer.weight[o * inputs..(o + 1) * inputs];
        for r in 0..rows {
            let xr = &x[r * inputs..(r + 1) * inputs];
            let mut lanes = [0f32; LANES];
            let chunks = inputs / LANES * LANES;
            for i0 in (0..chunks).step_by(LANES) {
                for c in 0..LANES {
                    lanes[c] = madd::<FMA>(xr[i0 + c], w[i0 + c], lanes[c]);
                }
            }
            let mut sum = layer.bias[o];
            for i in chunks..inputs {
                sum = madd::<FMA>(xr[i], w[i], sum);
            }
            sum += lanes.iter().sum::<f32>();
            y[r * outputs + o] = act(sum);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A deterministic pseudo-random sequence in [-1, 1).
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// The plain definition in f64.
    fn reference(
        layers: &[(Vec<f32>, Vec<f32>, usize, usize)],
        x: &[f32],
        rows: usize,
    ) -> Vec<f64> {
        let mut h: Vec<f64> = x.iter().map(|&v| v as f64).collect();
        for (l, (w, b, out, inp)) in layers.iter().enumerate() {
            let mut y = vec![0f64; rows * out];
            for r in 0..rows {
                for o in 0..*out {
                    let mut s = b[o] as f64;
                    for i in 0..*inp {
                        s += h[r * inp + i] * w[o * inp + i] as f64;
                    }
                    y[r * out + o] = if l + 1 < layers.len() { s.max(0.0) } else { s };
                }
            }
            h = y;
        }
        h
    }

    #[test]
    fn every_path_computes_the_stack_on_every_shape() {
        // Widths that hit full blocks, partial blocks and pure tails; row counts with and
        // without a partial row block.
        for dims in [
            vec![5, 64, 64, 1],
            vec![12, 64, 64, 5],
            vec![3, 8, 8, 2],
            vec![7, 40, 17],
        ] {
            let layers: Vec<(Vec<f32>, Vec<f32>, usize, usize)> = dims
                .windows(2)
                .enumerate()
                .map(|(l, w)| {
                    (
                        values(w[0] * w[1], l as u64 + 1),
                        values(w[1], l as u64 + 100),
                        w[1],
                        w[0],
                    )
                })
                .collect();
            let refs: Vec<(&[f32], &[f32], usize, usize)> = layers
                .iter()
                .map(|(w, b, o, i)| (w.as_slice(), b.as_slice(), *o, *i))
                .collect();
            let mlp = FusedMlp::new(&refs).unwrap();
            assert_eq!(
                (mlp.inputs(), mlp.outputs()),
                (dims[0], *dims.last().unwrap())
            );
            for rows in [1usize, 4, 7, 33] {
                let x = values(rows * dims[0], rows as u64 + 7);
                let want = reference(&layers, &x, rows);
                for isa in Isa::runnable() {
                    let mut out = vec![0f32; rows * mlp.outputs()];
                    mlp.forward(isa, &x, rows, &mut out);
                    for (k, (&g, &w)) in out.iter().zip(&want).enumerate() {
                        assert!(
                            (g as f64 - w).abs() <= 1e-4 * (1.0 + w.abs()),
                            "{dims:?}, {rows} rows, {isa:?}, output {k}: {g} vs {w}"
                        );
                    }
                }
            }
        }
    }

    #[test]
    fn the_parallel_forward_is_the_forward() {
        let dims = [9usize, 64, 64, 5];
        let layers: Vec<(Vec<f32>, Vec<f32>, usize, usize)> = dims
            .windows(2)
            .enumerate()
            .map(|(l, w)| {
                (
                    values(w[0] * w[1], l as u64),
                    values(w[1], l as u64 + 9),
                    w[1],
                    w[0],
                )
            })
            .collect();
        let refs: Vec<(&[f32], &[f32], usize, usize)> = layers
            .iter()
            .map(|(w, b, o, i)| (w.as_slice(), b.as_slice(), *o, *i))
            .collect();
        let mlp = FusedMlp::new(&refs).unwrap();
        let rows = 3 * PARALLEL_ROWS + 7;
        let x = values(rows * 9, 4);
        let (mut a, mut b) = (vec![0f32; rows * 5], vec![0f32; rows * 5]);
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(3)
            .build()
            .unwrap();
        pool.install(|| mlp.forward_parallel(crate::isa(), &x, rows, &mut a));
        mlp.forward(crate::isa(), &x, rows, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn gathered_rows_are_the_rows_copied_out() {
        let (w, b) = (values(12 * 6, 1), values(6, 2));
        let mlp = FusedMlp::new(&[(&w, &b, 6, 12)]).unwrap();
        // Overlapping windows: row r is x[3 r .. 3 r + 12].
        let x = values(3 * 700 + 12, 3);
        let offsets: Vec<usize> = (0..700).map(|r| 3 * r).collect();
        let copied: Vec<f32> = offsets
            .iter()
            .flat_map(|&s| x[s..s + 12].to_vec())
            .collect();
        let (mut a, mut b) = (vec![0f32; 700 * 6], vec![0f32; 700 * 6]);
        mlp.forward_gather(crate::isa(), &x, &offsets, &mut a);
        mlp.forward(crate::isa(), &copied, 700, &mut b);
        assert_eq!(a, b);
    }

    #[test]
    fn sizes_that_do_not_chain_are_refused() {
        let (w1, b1) = (vec![0f32; 6], vec![0f32; 3]);
        let (w2, b2) = (vec![0f32; 8], vec![0f32; 2]);
        let err = FusedMlp::new(&[(&w1, &b1, 3, 2), (&w2, &b2, 2, 4)]).unwrap_err();
        assert!(err.contains("takes 4 inputs"), "{err}");
        let err = FusedMlp::new(&[(&w1, &b1, 3, 3)]).unwrap_err();
        assert!(err.contains("needs 9 values"), "{err}");
        assert!(FusedMlp::new(&[]).is_err());
    }
}
