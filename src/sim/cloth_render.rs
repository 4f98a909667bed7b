//! Top-down rendering of the Fabric world, in the spirit of the reference's FleX frames: a
//! checkerboard table, a soft drop shadow, and the cloth's triangles shaded by how much each
//! is compressed (wrinkles darken) with a weave texture that moves with the fabric.
//! Antialiased by 3x3 supersampling; any square size (64 for the model, 400 as the reference).

use image::{Rgb, RgbImage};

use super::cloth::{ClothEpisode, VIEW_HALF};

/// Table squares per frame side (the reference shows about three).
const TILES: f64 = 3.0;
const TILE_LIGHT: [f32; 3] = [242.0, 240.0, 242.0];
const TILE_DARK: [f32; 3] = [214.0, 214.0, 216.0];
/// Shadow offset (world units, down and right) and strength.
const SHADOW_OFFSET: [f64; 2] = [0.9, -0.9];
const SHADOW_DARKEN: f32 = 0.22;
const SUPERSAMPLE: usize = 3;

/// World point to pixel coordinates (pixel centres at `k + 0.5`).
fn to_px(p: [f64; 2], size: u32) -> [f64; 2] {
    let s = size as f64 / (2.0 * VIEW_HALF);
    [(p[0] + VIEW_HALF) * s, (VIEW_HALF - p[1]) * s]
}

/// Renders frame `t` of `episode` at `size` x `size` pixels.
pub fn render_cloth(episode: &ClothEpisode, t: usize, size: u32) -> RgbImage {
    let n = size as usize * SUPERSAMPLE;
    let pos = &episode.positions[t];
    let px: Vec<[f64; 2]> = pos
        .iter()
        .map(|p| to_px([p[0] as f64, p[1] as f64], n as u32))
        .collect();
    let shadow: Vec<[f64; 2]> = pos
        .iter()
        .map(|p| {
            to_px(
                [
                    p[0] as f64 + SHADOW_OFFSET[0],
                    p[1] as f64 + SHADOW_OFFSET[1],
                ],
                n as u32,
            )
        })
        .collect();
    // Table.
    let tile = n as f64 / TILES;
    let mut buf: Vec<[f32; 3]> = (0..n * n)
        .map(|k| {
            let (x, y) = ((k % n) as f64, (k / n) as f64);
            let parity = ((x / tile).floor() as i64 + (y / tile).floor() as i64).rem_euclid(2);
            if parity == 0 {
                TILE_LIGHT
            } else {
                TILE_DARK
            }
        })
        .collect();
    // Shadow: darken once where any triangle covers (a mask, so overlaps do not stack).
    let mut mask = vec![false; n * n];
    for tri in &episode.triangles {
        raster(&shadow, tri, n, |k, _| mask[k] = true);
    }
    for (c, &m) in buf.iter_mut().zip(&mask) {
        if m {
            for v in c.iter_mut() {
                *v *= 1.0 - SHADOW_DARKEN;
            }
        }
    }
    // Cloth.
    let base = episode.color.map(f32::from);
    let rest = &episode.rest;
    for tri in &episode.triangles {
        let area = |p: &dyn Fn(usize) -> [f64; 2]| {
            let (a, b, c) = (p(tri[0]), p(tri[1]), p(tri[2]));
            0.5 * ((b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]))
        };
        let now = area(&|i| [pos[i][0] as f64, pos[i][1] as f64]);
        let at_rest = area(&|i| rest[i]).abs().max(1e-9);
        // Compressed fabric (area below rest) is in a fold: darker; a flipped triangle is
        // fabric seen from the back: darker still.
        let ratio = (now / at_rest) as f32;
        let shade = if ratio < 0.0 {
            0.55
        } else {
            (0.72 + 0.32 * ratio.min(1.0)).min(1.04)
        };
        let uv = [rest[tri[0]], rest[tri[1]], rest[tri[2]]];
        raster(&px, tri, n, |k, w| {
            // Material coordinates of the pixel: a weave that moves with the fabric.
            let u = w[0] * uv[0][0] + w[1] * uv[1][0] + w[2] * uv[2][0];
            let v = w[0] * uv[0][1] + w[1] * uv[1][1] + w[2] * uv[2][1];
            let weave = 1.0 + 0.05 * ((u * 5.0).sin() * (v * 5.0).sin()) as f32;
            buf[k] = std::array::from_fn(|c| base[c] * shade * weave);
        });
    }
    // Downsample.
    let mut img = RgbImage::new(size, size);
    let s = SUPERSAMPLE;
    for y in 0..size as usize {
        for x in 0..size as usize {
            let mut acc = [0f32; 3];
            for dy in 0..s {
                for dx in 0..s {
                    let c = buf[(y * s + dy) * n + x * s + dx];
                    for i in 0..3 {
                        acc[i] += c[i];
                    }
                }
            }
            let m = (s * s) as f32;
            img.put_pixel(
                x as u32,
                y as u32,
                Rgb(acc.map(|v| (v / m).round().clamp(0.0, 255.0) as u8)),
            );
        }
    }
    img
}

/// Calls `f(pixel index, barycentric weights)` for every pixel centre of an `n` x `n` buffer
/// inside triangle `tri` of `pts` (pixel coordinates).
fn raster(pts: &[[f64; 2]], tri: &[usize; 3], n: usize, mut f: impl FnMut(usize, [f64; 3])) {
    let (a, b, c) = (pts[tri[0]], pts[tri[1]], pts[tri[2]]);
    let det = (b[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (b[1] - a[1]);
    if det.abs() < 1e-12 || !det.is_finite() {
        return;
    }
    let lo = |i: usize| a[i].min(b[i]).min(c[i]).floor().max(0.0) as usize;
    let hi = |i: usize| (a[i].max(b[i]).max(c[i]).ceil() as i64).clamp(0, n as i64) as usize;
    for y in lo(1)..hi(1) {
        for x in lo(0)..hi(0) {
            let p = [x as f64 + 0.5, y as f64 + 0.5];
            let w1 = ((p[0] - a[0]) * (c[1] - a[1]) - (c[0] - a[0]) * (p[1] - a[1])) / det;
            let w2 = ((b[0] - a[0]) * (p[1] - a[1]) - (p[0] - a[0]) * (b[1] - a[1])) / det;
            let w0 = 1.0 - w1 - w2;
            if w0 >= 0.0 && w1 >= 0.0 && w2 >= 0.0 {
                f(y * n + x, [w0, w1, w2]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::sim::cloth::{simulate, ClothConfig};

    #[test]
    fn frames_show_the_cloth_on_the_table_at_any_size() {
        let cfg = ClothConfig {
            num_frames: 20,
            ..Default::default()
        };
        let ep = simulate(&cfg, 2).unwrap();
        for size in [64u32, 128, 400] {
            let img = render_cloth(&ep, 0, size);
            assert_eq!(img.dimensions(), (size, size));
            // The fabric's colour appears (darker or lighter by shading), the table too.
            let base = ep.color.map(i32::from);
            let fabric = img
                .pixels()
                .filter(|p| {
                    let d: i32 = (0..3).map(|c| (p.0[c] as i32 - base[c]).abs()).sum();
                    d < 90
                })
                .count();
            let table = img
                .pixels()
                .filter(|p| p.0[0] > 200 && p.0[2] > 200)
                .count();
            let total = (size * size) as usize;
            assert!(fabric * 20 > total, "size {size}: {fabric} fabric pixels");
            assert!(table * 4 > total, "size {size}: {table} table pixels");
        }
        // The cloth moves, so frames differ.
        assert_ne!(render_cloth(&ep, 0, 64), render_cloth(&ep, 19, 64));
    }
}
