//! The perception's input resize: interleaved RGB8 frames to `size x size` planar bytes by the
//! antialiased bilinear (triangle) filter, equal bit for bit to `image::imageops::resize(..,
//! FilterType::Triangle)`, which vcdn's shipped checkpoints were trained on (vcdn's
//! `model::resample` tests the equality on every path the CPU runs).
//!
//! `image` resamples vertically first, into f32 rows, then horizontally, and rounds each sum to
//! the nearest byte; every output is a sum, from 0 and in tap order, of `value * weight`
//! products (a multiply and an add, never a fused multiply-add). Both passes here compute
//! exactly those sums:
//!
//! - the vertical pass adds whole rows of interleaved bytes times one weight, a loop over
//!   contiguous memory that LLVM vectorises at the width of the path ([`Isa`]);
//! - the horizontal pass is where a plain loop cannot vectorise (each output pixel starts its
//!   taps at its own column). It runs on *bands* instead: 16 consecutive output pixels
//!   and the input columns any of them reads, with a dense `[column][output]` weight matrix
//!   that holds 0 where a column is not one of an output's taps. Each column is then one
//!   broadcast times one vector of weights added to one vector of sums per channel. The
//!   zeros leave the sums unchanged bit for bit: every value and weight is at least 0, so
//!   every partial sum is at least +0, a zero-weight product is +0, and `s + 0 = s`. At the
//!   Ball's ratio (110 to 64, 1.72) a band spans about 31 columns: 93 vector multiply-adds
//!   for 16 pixels, against about 210 scalar ones one pixel at a time.
//!
//! On the Ball videos (110 x 110 to 64 x 64, one thread, AMD EPYC family 26 model 2) a frame
//! took 70 us one output pixel at a time, 18.5 us in bands with AVX-512 and 22.4 us with AVX2
//! (68 us on the scalar path).

use crate::simd::{multiversion, Isa};

/// Output pixels per band of the horizontal pass: one AVX-512 vector, two AVX2 ones.
const BAND: usize = 16;

/// The input pixels one output pixel reads along an axis, and their normalised weights.
struct AxisTaps {
    first: usize,
    weights: Vec<f32>,
}

/// `image`'s `vertical_sample` / `horizontal_sample` tap formula for a `src`-long axis
/// resampled to `dst` pixels (triangle filter of support 1, widened by the downscale factor).
fn axis_taps(src: usize, dst: usize) -> Vec<AxisTaps> {
    let ratio = src as f32 / dst as f32;
    // The support (1) widened by the downscale factor.
    let sratio = if ratio < 1.0 { 1.0 } else { ratio };
    (0..dst)
        .map(|out| {
            let centre = (out as f32 + 0.5) * ratio;
            let left = ((centre - sratio).floor() as i64).clamp(0, src as i64 - 1);
            let right = ((centre + sratio).ceil() as i64).clamp(left + 1, src as i64);
            let centre = centre - 0.5;
            let mut weights: Vec<f32> = (left..right)
                .map(|i| {
                    let x = ((i as f32 - centre) / sratio).abs();
                    if x < 1.0 {
                        1.0 - x
                    } else {
                        0.0
                    }
                })
                .collect();
            let sum: f32 = weights.iter().fold(0.0, |s, w| s + w);
            weights.iter_mut().for_each(|w| *w /= sum);
            AxisTaps {
                first: left as usize,
                weights,
            }
        })
        .collect()
}

/// One band of the horizontal pass: outputs `x0..x0 + BAND` (those below the size), reading
/// input columns `first..first + columns`, with weights `[column][BAND]` at `offset` of
/// [`Bands::weights`].
struct Band {
    x0: usize,
    first: usize,
    columns: usize,
    offset: usize,
}

/// The horizontal pass's bands and their dense weights.
struct Bands {
    bands: Vec<Band>,
    weights: Vec<f32>,
}

impl Bands {
    fn new(taps: &[AxisTaps]) -> Bands {
        let mut bands = Vec::new();
        let mut weights = Vec::new();
        for (b, group) in taps.chunks(BAND).enumerate() {
            let first = group.iter().map(|t| t.first).min().unwrap_or(0);
            let end = group
                .iter()
                .map(|t| t.first + t.weights.len())
                .max()
                .unwrap_or(first);
            let offset = weights.len();
            weights.resize(offset + (end - first) * BAND, 0.0);
            for (l, t) in group.iter().enumerate() {
                for (i, &w) in t.weights.iter().enumerate() {
                    weights[offset + (t.first + i - first) * BAND + l] = w;
                }
            }
            bands.push(Band {
                x0: b * BAND,
                first,
                columns: end - first,
                offset,
            });
        }
        Bands { bands, weights }
    }
}

/// `v.clamp(0, 255).round()` (half away from zero, as `f32::round`) as a byte, without libm:
/// for `0 <= v <= 255` the cast to `i32` truncates (one `cvttss2si`, or `vcvttps2dq` for a
/// vector of them; `f32::trunc` is a libm call on baseline x86-64), and `v - whole` is exact,
/// so comparing it with 0.5 rounds ties up. NaN gives 0, as `f32::clamp` then a cast would.
#[inline(always)]
pub fn round_byte(v: f32) -> u8 {
    // NaN fails the comparison and becomes 0.
    let v = if v >= 0.0 { v.min(255.0) } else { 0.0 };
    // SAFETY: 0 <= v <= 255 fits an i32 (the unchecked cast is one `cvttss2si`, and
    // vectorises; the checked `as` cast adds a saturating fix-up that LLVM keeps scalar).
    let whole: i32 = unsafe { v.to_int_unchecked() };
    (whole + i32::from(v - whole as f32 >= 0.5)) as u8
}

/// `rgb` (an interleaved RGB8 frame of `w x h`) resized to `size x size` as planar bytes
/// `[3][size][size]` (R, G, B planes) on the path `isa` (a path the CPU supports); a frame
/// already of that size is only rearranged. An empty frame gives zeros, as `image` does.
///
/// # Panics
/// When `rgb` is not `3 * w * h` bytes long, or `isa` is not supported by this CPU.
pub fn resize_planar(isa: Isa, rgb: &[u8], w: usize, h: usize, size: usize) -> Vec<u8> {
    assert_eq!(rgb.len(), 3 * w * h, "an RGB8 frame of {w}x{h}");
    let plane = size * size;
    let mut out = vec![0u8; 3 * plane];
    if w == 0 || h == 0 {
        return out;
    }
    if (w, h) == (size, size) {
        for (k, px) in rgb.chunks_exact(3).enumerate() {
            for (c, &v) in px.iter().enumerate() {
                out[c * plane + k] = v;
            }
        }
        return out;
    }
    let row = 3 * w;
    let mut rows = vec![0f32; size * row];
    vertical(isa, rgb, row, &axis_taps(h, size), &mut rows);
    let bands = Bands::new(&axis_taps(w, size));
    horizontal(isa, &rows, row, &bands, size, &mut out);
    out
}

multiversion! {
    /// The vertical pass: output row `y` of `w` interleaved RGB floats is the sum over its
    /// taps of the input rows times their weights (`rows` starts zeroed).
    fn vertical(rgb: &[u8], row: usize, taps: &[AxisTaps], rows: &mut [f32]) {
        for (acc, taps) in rows.chunks_exact_mut(row).zip(taps) {
            for (i, &wt) in taps.weights.iter().enumerate() {
                let line = &rgb[(taps.first + i) * row..][..row];
                for (a, &v) in acc.iter_mut().zip(line) {
                    *a += v as f32 * wt;
                }
            }
        }
    }
}

multiversion! {
    /// The horizontal pass over bands (module doc), rounded to the nearest byte as `image`
    /// does, into the planar output.
    fn horizontal(rows: &[f32], row: usize, bands: &Bands, size: usize, out: &mut [u8]) {
        let plane = size * size;
        for (y, line) in rows.chunks_exact(row).enumerate() {
            for band in &bands.bands {
                let weights = &bands.weights[band.offset..][..band.columns * BAND];
                let pixels = &line[3 * band.first..][..3 * band.columns];
                let mut acc = [[0f32; BAND]; 3];
                for (px, w) in pixels.chunks_exact(3).zip(weights.chunks_exact(BAND)) {
                    for c in 0..3 {
                        for l in 0..BAND {
                            acc[c][l] += px[c] * w[l];
                        }
                    }
                }
                let count = BAND.min(size - band.x0);
                for (c, acc) in acc.iter().enumerate() {
                    let dst = &mut out[c * plane + y * size + band.x0..][..count];
                    for (d, &a) in dst.iter_mut().zip(acc) {
                        *d = round_byte(a);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The taps one output at a time, as `image` computes them: what the bands must equal.
    fn by_taps(rgb: &[u8], w: usize, h: usize, size: usize) -> Vec<u8> {
        let row = 3 * w;
        let mut rows = vec![0f32; size * row];
        vertical(Isa::Scalar, rgb, row, &axis_taps(h, size), &mut rows);
        let plane = size * size;
        let mut out = vec![0u8; 3 * plane];
        for (y, line) in rows.chunks_exact(row).enumerate() {
            for (x, taps) in axis_taps(w, size).iter().enumerate() {
                let mut t = [0f32; 3];
                for (i, &wt) in taps.weights.iter().enumerate() {
                    for c in 0..3 {
                        t[c] += line[3 * (taps.first + i) + c] * wt;
                    }
                }
                for c in 0..3 {
                    out[c * plane + y * size + x] = round_byte(t[c]);
                }
            }
        }
        out
    }

    /// Bands equal the per-pixel taps on every supported path, for down- and upscales, sizes
    /// that are not a multiple of the band, and values up to 255 (a cheap xorshift pattern).
    #[test]
    fn bands_equal_the_taps_on_every_path() {
        let mut state = 0x9e3779b9u32;
        for (w, h, size) in [(110, 110, 64), (37, 91, 64), (33, 20, 50), (640, 480, 128)] {
            let rgb: Vec<u8> = (0..3 * w * h)
                .map(|_| {
                    state ^= state << 13;
                    state ^= state >> 17;
                    state ^= state << 5;
                    (state >> 24) as u8
                })
                .collect();
            let want = by_taps(&rgb, w, h, size);
            for isa in Isa::runnable() {
                assert_eq!(
                    resize_planar(isa, &rgb, w, h, size),
                    want,
                    "{isa:?} {w}x{h}"
                );
            }
        }
    }

    /// Ties and near-ties round as `f32::round` does.
    #[test]
    fn rounds_half_away_from_zero() {
        for v in [
            -3.0f32,
            0.0,
            0.49999997,
            0.5,
            1.5,
            2.5,
            2.4999998,
            254.5,
            254.49998,
            255.0,
            300.0,
            f32::NAN,
        ] {
            assert_eq!(round_byte(v), v.clamp(0.0, 255.0).round() as u8, "{v}");
        }
        let mut v = 0f32;
        while v <= 255.0 {
            assert_eq!(round_byte(v), v.round() as u8, "{v}");
            v += 0.0078125 * 0.37;
        }
    }

    #[test]
    fn band_weights_sum_to_one_per_output() {
        let bands = Bands::new(&axis_taps(110, 64));
        for band in &bands.bands {
            for l in 0..BAND.min(64 - band.x0) {
                let sum: f32 = (0..band.columns)
                    .map(|j| bands.weights[band.offset + j * BAND + l])
                    .sum();
                assert!((sum - 1.0).abs() < 1e-5, "band at {}: {sum}", band.x0);
            }
        }
    }
}
