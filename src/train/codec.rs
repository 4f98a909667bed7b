//! A training augmentation that mimics lossy video compression, so that a perception trained
//! on rendered PNG frames keeps its keypoints on recorded, compressed video.
//!
//! An ordinary MP4 (H.264, `yuv420p`, default quality) differs from its PNG frames in two
//! ways that matter to a keypoint detector: colour is stored at half the resolution in each
//! direction (4:2:0 chroma subsampling smears a ball's hue across its rim and onto the
//! background), and the transform coding quantises fine detail (ringing and blocking around
//! the balls' edges, some blur where the deblocking filter smooths it). [`degrade`] applies
//! the same kinds of loss at the frame's own resolution, before it is resized to the model's
//! input: chroma averaged over 2x2 blocks and interpolated back, a JPEG round trip at a random
//! quality (8x8 DCT quantisation, the `image` crate's codec), and sometimes a slight blur.
//! On the reference demo frames, H.264 at ffmpeg's defaults gives a PSNR of 39-41 dB; this
//! pipeline gives 38-40 dB at quality 30 and 43-44 dB at 90, so the drawn range spans it.

use image::{Rgb, RgbImage};
use rand::Rng;

/// The JPEG qualities drawn from (inclusive): strong to mild compression.
pub const QUALITY_RANGE: std::ops::RangeInclusive<u8> = 25..=90;

/// The chance of a slight Gaussian blur after the JPEG round trip, and its largest sigma in
/// pixels (the deblocking filter of a low-bitrate encoder).
const BLUR_CHANCE: f64 = 0.5;
const MAX_BLUR_SIGMA: f32 = 0.8;

/// How one frame is degraded.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Degradation {
    /// JPEG quality (1..=100).
    pub quality: u8,
    /// Gaussian blur sigma in pixels (0: none).
    pub blur_sigma: f32,
}

impl Degradation {
    /// A random degradation: quality from [`QUALITY_RANGE`], blur half of the time.
    pub fn draw(rng: &mut impl Rng) -> Self {
        let blur_sigma = if rng.random_bool(BLUR_CHANCE) {
            rng.random_range(0.3..MAX_BLUR_SIGMA)
        } else {
            0.0
        };
        Degradation {
            quality: rng.random_range(QUALITY_RANGE),
            blur_sigma,
        }
    }
}

/// The frame as a lossy video codec would give it back (see the module doc).
pub fn degrade(frame: &RgbImage, how: Degradation) -> RgbImage {
    let subsampled = subsample_chroma(frame);
    let jpeg = crate::io::encode_jpeg(&subsampled, how.quality);
    // Decoding what was just encoded cannot fail; if it ever did, the chroma loss alone is
    // still a degradation worth training on.
    let mut out = match image::load_from_memory_with_format(&jpeg, image::ImageFormat::Jpeg) {
        Ok(decoded) => decoded.to_rgb8(),
        Err(_) => subsampled,
    };
    if how.blur_sigma > 0.0 {
        out = image::imageops::blur(&out, how.blur_sigma);
    }
    out
}

/// BT.601 luma and colour differences (full range), as `yuv420p` stores them.
fn to_ycbcr(p: Rgb<u8>) -> [f32; 3] {
    let [r, g, b] = p.0.map(f32::from);
    let y = 0.299 * r + 0.587 * g + 0.114 * b;
    [y, 0.564 * (b - y), 0.713 * (r - y)]
}

fn to_rgb(y: f32, cb: f32, cr: f32) -> Rgb<u8> {
    let r = y + cr / 0.713;
    let b = y + cb / 0.564;
    let g = (y - 0.299 * r - 0.114 * b) / 0.587;
    Rgb([r, g, b].map(|v| v.round().clamp(0.0, 255.0) as u8))
}

/// 4:2:0: each colour-difference plane averaged over 2x2 blocks (a last odd row or column on
/// its own), then interpolated back bilinearly between block centres; luma untouched.
pub fn subsample_chroma(frame: &RgbImage) -> RgbImage {
    let (w, h) = frame.dimensions();
    let (w, h) = (w as usize, h as usize);
    let (cw, ch) = (w.div_ceil(2), h.div_ceil(2));
    let ycc: Vec<[f32; 3]> = frame.pixels().map(|p| to_ycbcr(*p)).collect();
    // Block means of Cb and Cr.
    let mut blocks = vec![[0f32; 2]; cw * ch];
    let mut counts = vec![0f32; cw * ch];
    for y in 0..h {
        for x in 0..w {
            let k = (y / 2) * cw + x / 2;
            let c = ycc[y * w + x];
            blocks[k][0] += c[1];
            blocks[k][1] += c[2];
            counts[k] += 1.0;
        }
    }
    for (b, n) in blocks.iter_mut().zip(&counts) {
        b[0] /= n;
        b[1] /= n;
    }
    let sample = |bx: usize, by: usize| blocks[by.min(ch - 1) * cw + bx.min(cw - 1)];
    let mut out = RgbImage::new(w as u32, h as u32);
    for y in 0..h {
        // Block centres sit at 2k + 0.5 in pixel coordinates.
        let fy = ((y as f32 - 0.5) / 2.0).max(0.0);
        let (y0, ty) = (fy.floor() as usize, fy.fract());
        for x in 0..w {
            let fx = ((x as f32 - 0.5) / 2.0).max(0.0);
            let (x0, tx) = (fx.floor() as usize, fx.fract());
            let mut c = [0f32; 2];
            for (dy, wy) in [(0, 1.0 - ty), (1, ty)] {
                for (dx, wx) in [(0, 1.0 - tx), (1, tx)] {
                    let s = sample(x0 + dx, y0 + dy);
                    c[0] += wx * wy * s[0];
                    c[1] += wx * wy * s[1];
                }
            }
            out.put_pixel(x as u32, y as u32, to_rgb(ycc[y * w + x][0], c[0], c[1]));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    fn psnr(a: &RgbImage, b: &RgbImage) -> f64 {
        let mse: f64 = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(&x, &y)| (x as f64 - y as f64).powi(2))
            .sum::<f64>()
            / a.as_raw().len() as f64;
        10.0 * (255f64.powi(2) / mse).log10()
    }

    /// A grey background with a red and a blue disc, like a Ball frame.
    fn balls(w: u32, h: u32) -> RgbImage {
        RgbImage::from_fn(w, h, |x, y| {
            let d = |cx: f32, cy: f32| ((x as f32 - cx).powi(2) + (y as f32 - cy).powi(2)).sqrt();
            if d(20.0, 20.0) < 7.0 {
                Rgb([220, 40, 40])
            } else if d(40.0, 30.0) < 7.0 {
                Rgb([40, 60, 220])
            } else {
                Rgb([200, 200, 200])
            }
        })
    }

    #[test]
    fn flat_colour_survives_chroma_subsampling_and_edges_lose_hue() {
        let flat = RgbImage::from_pixel(9, 7, Rgb([10, 200, 90]));
        let out = subsample_chroma(&flat);
        assert_eq!(out.dimensions(), (9, 7));
        for p in out.pixels() {
            for (a, b) in p.0.iter().zip([10u8, 200, 90]) {
                assert!((*a as i32 - b as i32).abs() <= 1, "{p:?}");
            }
        }
        // A one-pixel red line on grey keeps its luma but spreads its redness.
        let mut line = RgbImage::from_pixel(8, 8, Rgb([128, 128, 128]));
        for y in 0..8 {
            line.put_pixel(3, y, Rgb([255, 0, 0]));
        }
        let out = subsample_chroma(&line);
        let red = |p: &Rgb<u8>| p.0[0] as i32 - p.0[1] as i32;
        assert!(
            red(out.get_pixel(3, 4)) < 255 - 40,
            "{:?}",
            out.get_pixel(3, 4)
        );
        assert!(red(out.get_pixel(2, 4)) > 20, "{:?}", out.get_pixel(2, 4));
    }

    #[test]
    fn degradation_is_lossy_within_the_range_of_a_video_codec() {
        let frame = balls(64, 48);
        let mild = degrade(
            &frame,
            Degradation {
                quality: 90,
                blur_sigma: 0.0,
            },
        );
        let strong = degrade(
            &frame,
            Degradation {
                quality: 25,
                blur_sigma: 0.8,
            },
        );
        assert_eq!(mild.dimensions(), frame.dimensions());
        let (pm, ps) = (psnr(&frame, &mild), psnr(&frame, &strong));
        assert!(pm > ps, "mild {pm} dB, strong {ps} dB");
        assert!(
            (25.0..50.0).contains(&ps) && (30.0..60.0).contains(&pm),
            "{pm} {ps}"
        );
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            let d = Degradation::draw(&mut rng);
            assert!(QUALITY_RANGE.contains(&d.quality));
            assert!(d.blur_sigma == 0.0 || (0.3..MAX_BLUR_SIGMA).contains(&d.blur_sigma));
        }
    }
}
