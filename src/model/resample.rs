//! The perception's input resize: RGB8 frames to `size x size` planar bytes by the antialiased
//! bilinear (triangle) filter, equal bit for bit to `image::imageops::resize(..,
//! FilterType::Triangle)`, which the shipped checkpoints were trained on.
//!
//! Why not call `image` itself: its resize is generic over pixel types (a four-channel float
//! intermediate, a bounds-checked `get_pixel` per tap) and took 7-8% of `vcdn keypoints` on a
//! 500-frame video. The kernel ([`vcdn_kernels::resample`]) computes every output as the same
//! sum, in the same order, of the same f32 products as `image`, vectorised at the width of the
//! SIMD path (the horizontal pass in bands with zero weights, which leave the sums unchanged),
//! so the bytes are identical: tested against `image` below, on every path the CPU runs.

/// `frame` resized to `size x size` as planar bytes `[3][size][size]` (R, G, B planes) on the
/// kernels' SIMD path ([`vcdn_kernels::isa`]); a frame already of that size is only
/// rearranged. An empty frame gives zeros, as `image` does.
pub fn resize_planar(frame: &image::RgbImage, size: usize) -> Vec<u8> {
    resize_on(vcdn_kernels::isa(), frame, size)
}

fn resize_on(isa: vcdn_kernels::Isa, frame: &image::RgbImage, size: usize) -> Vec<u8> {
    let (w, h) = frame.dimensions();
    vcdn_kernels::resample::resize_planar(isa, frame.as_raw(), w as usize, h as usize, size)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};
    use vcdn_kernels::Isa;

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
            let want = reference(&frame, size);
            for isa in Isa::runnable() {
                assert_eq!(
                    resize_on(isa, &frame, size),
                    want,
                    "{isa:?} {w}x{h} -> {size}"
                );
            }
        }
    }
}
