//! The perception's input resize: RGB8 frames to `size x size` planar bytes by the antialiased
//! bilinear (triangle) filter, equal bit for bit to `image::imageops::resize(..,
//! FilterType::Triangle)`, which the shipped checkpoints were trained on.
//!
//! Why not call `image` itself: its resize is generic over pixel types (a four-channel float
//! intermediate, a bounds-checked `get_pixel` per tap) and took 7-8% of `vcdn keypoints` on a
//! 500-frame video. Here the taps of each output row and column are computed once per call
//! with `image`'s own formula, the vertical pass runs over whole rows of interleaved bytes
//! (which the compiler vectorises) and the horizontal pass writes the planar layout the
//! model reads. Every output value is the same sum, in the same order, of the same f32
//! products as `image`'s, so the bytes are identical (tested against `image` below).

/// The input pixels one output pixel reads along an axis, and their normalised weights.
struct AxisTaps {
    first: usize,
    weights: Vec<f32>,
}

/// `image`'s `vertical_sample` / `horizontal_sample` tap formula for a `src`-long axis
/// resampled to `dst` pixels (triangle filter of support 1, widened by the downscale factor).
fn axis_taps(src: u32, dst: u32) -> Vec<AxisTaps> {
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

/// `v.clamp(0, 255).round()` (half away from zero, as `f32::round`) as a byte, without libm:
/// for `0 <= v <= 255` the cast truncates (one `cvttss2si`; `f32::trunc` is a libm call on
/// baseline x86-64, 1% of `vcdn keypoints`), and `v - whole` is exact, so comparing it with
/// 0.5 rounds ties up. NaN gives 0, as the cast does.
#[inline]
fn round_byte(v: f32) -> u8 {
    let v = v.clamp(0.0, 255.0);
    let whole = v as u8;
    whole + u8::from(v - whole as f32 >= 0.5)
}

/// `frame` resized to `size x size` as planar bytes `[3][size][size]` (R, G, B planes); a
/// frame already of that size is only rearranged. An empty frame gives zeros, as `image` does.
pub fn resize_planar(frame: &image::RgbImage, size: usize) -> Vec<u8> {
    let (w, h) = frame.dimensions();
    let plane = size * size;
    let mut out = vec![0u8; 3 * plane];
    if w == 0 || h == 0 {
        return out;
    }
    let src = frame.as_raw();
    if (w as usize, h as usize) == (size, size) {
        for (k, px) in src.chunks_exact(3).enumerate() {
            for (c, &v) in px.iter().enumerate() {
                out[c * plane + k] = v;
            }
        }
        return out;
    }
    let row = 3 * w as usize;
    // Vertical pass: `size` rows of `w` interleaved RGB floats.
    let mut rows = vec![0f32; size * row];
    for (acc, taps) in rows.chunks_exact_mut(row).zip(axis_taps(h, size as u32)) {
        for (i, &wt) in taps.weights.iter().enumerate() {
            let line = &src[(taps.first + i) * row..][..row];
            for (a, &v) in acc.iter_mut().zip(line) {
                *a += v as f32 * wt;
            }
        }
    }
    // Horizontal pass, row by row (the rows stay in cache), rounded to the nearest byte as
    // `image` does.
    let columns = axis_taps(w, size as u32);
    for (y, line) in rows.chunks_exact(row).enumerate() {
        for (x, taps) in columns.iter().enumerate() {
            let from = &line[3 * taps.first..];
            let mut t = [0f32; 3];
            for (i, &wt) in taps.weights.iter().enumerate() {
                for c in 0..3 {
                    t[c] += from[3 * i + c] * wt;
                }
            }
            for c in 0..3 {
                out[c * plane + y * size + x] = round_byte(t[c]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    fn reference(frame: &image::RgbImage, size: usize) -> Vec<u8> {
        let img = image::imageops::resize(
            frame,
            size as u32,
            size as u32,
            image::imageops::FilterType::Triangle,
        );
        let plane = size * size;
        let mut out = vec![0u8; 3 * plane];
        for (k, px) in img.pixels().enumerate() {
            for (c, v) in px.0.iter().enumerate() {
                out[c * plane + k] = *v;
            }
        }
        out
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

    /// Downscales, upscales, odd and non-square sizes, noise and flat areas: the bytes equal
    /// `image`'s resize exactly.
    #[test]
    fn equals_the_image_crate_bit_for_bit() {
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for (w, h, size) in [
            (110, 110, 64),
            (64, 64, 64),
            (500, 375, 64),
            (37, 91, 64),
            (33, 20, 64),
            (1, 1, 64),
            (640, 480, 128),
            (65, 63, 64),
        ] {
            let frame = image::RgbImage::from_fn(w, h, |x, y| {
                if (x / 7 + y / 5) % 3 == 0 {
                    image::Rgb([255, 255, 255])
                } else {
                    image::Rgb([rng.random(), rng.random(), rng.random()])
                }
            });
            assert_eq!(
                resize_planar(&frame, size),
                reference(&frame, size),
                "{w}x{h} -> {size}"
            );
        }
    }
}
