//! Top-down rendering of the Fabric world, in the spirit of the reference's FleX frames: a
//! checkerboard table, a soft drop shadow, and the cloth's triangles shaded by how much each
//! is compressed (wrinkles darken) with a weave texture that moves with the fabric.
//! Antialiased by 3x3 supersampling; any square size (64 for the model, 400 as the reference).

use glam::{DVec2, I64Vec2, Vec2};
use image::{Rgb, RgbImage};

use crate::data::cloth::{ClothEpisode, VIEW_HALF};

/// Table squares per frame side (the reference shows about three).
const TILES: f64 = 3.0;
const TILE_LIGHT: [f32; 3] = [242.0, 240.0, 242.0];
const TILE_DARK: [f32; 3] = [214.0, 214.0, 216.0];
/// Shadow offset (world units, down and right) and strength.
const SHADOW_OFFSET: DVec2 = DVec2::new(0.9, -0.9);
const SHADOW_DARKEN: f32 = 0.22;
const SUPERSAMPLE: usize = 3;

/// World point to pixel coordinates (pixel centres at `k + 0.5`; y up in the world, down
/// in the image).
fn to_px(p: DVec2, size: u32) -> DVec2 {
    let s = size as f64 / (2.0 * VIEW_HALF);
    DVec2::new(p.x + VIEW_HALF, VIEW_HALF - p.y) * s
}

/// Twice the signed area of triangle `abc` (positive when counter-clockwise, y up).
fn doubled_area(a: DVec2, b: DVec2, c: DVec2) -> f64 {
    (b - a).perp_dot(c - a)
}

/// Renders frame `t` of `episode` at `size` x `size` pixels.
pub fn render_cloth(episode: &ClothEpisode, t: usize, size: u32) -> RgbImage {
    let n = size as usize * SUPERSAMPLE;
    let pos: Vec<DVec2> = episode.positions[t]
        .iter()
        .map(|&p| Vec2::from(p).as_dvec2())
        .collect();
    let px: Vec<DVec2> = pos.iter().map(|&p| to_px(p, n as u32)).collect();
    let shadow: Vec<DVec2> = pos
        .iter()
        .map(|&p| to_px(p + SHADOW_OFFSET, n as u32))
        .collect();
    // Table.
    let tile = n as f64 / TILES;
    let mut buf: Vec<[f32; 3]> = (0..n * n)
        .map(|k| {
            let square = (DVec2::new((k % n) as f64, (k / n) as f64) / tile)
                .floor()
                .as_i64vec2();
            let parity = (square.x + square.y).rem_euclid(2);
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
    let rest: Vec<DVec2> = episode.rest.iter().map(|&p| DVec2::from(p)).collect();
    for tri in &episode.triangles {
        let area = |p: &[DVec2]| 0.5 * doubled_area(p[tri[0]], p[tri[1]], p[tri[2]]);
        let now = area(&pos);
        let at_rest = area(&rest).abs().max(1e-9);
        // Compressed fabric (area below rest) is in a fold: darker; a flipped triangle is
        // fabric seen from the back: darker still.
        let ratio = (now / at_rest) as f32;
        let shade = if ratio < 0.0 {
            0.55
        } else {
            (0.72 + 0.32 * ratio.min(1.0)).min(1.04)
        };
        let uv = tri.map(|i| rest[i]);
        raster(&px, tri, n, |k, w| {
            // Material coordinates of the pixel: a weave that moves with the fabric.
            let material = w[0] * uv[0] + w[1] * uv[1] + w[2] * uv[2];
            let wave = material * 5.0;
            let weave = 1.0 + 0.05 * (wave.x.sin() * wave.y.sin()) as f32;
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
fn raster(pts: &[DVec2], tri: &[usize; 3], n: usize, mut f: impl FnMut(usize, [f64; 3])) {
    let [a, b, c] = tri.map(|i| pts[i]);
    let det = doubled_area(a, b, c);
    if det.abs() < 1e-12 || !det.is_finite() {
        return;
    }
    // Pixel bounds of the triangle within the buffer. A finite `det` means finite corners,
    // where glam's min and max agree with f64's.
    let lo = a.min(b).min(c).floor().max(DVec2::ZERO).as_usizevec2();
    let hi = a
        .max(b)
        .max(c)
        .ceil()
        .as_i64vec2()
        .clamp(I64Vec2::ZERO, I64Vec2::splat(n as i64))
        .as_usizevec2();
    for y in lo.y..hi.y {
        for x in lo.x..hi.x {
            let p = DVec2::new(x as f64, y as f64) + 0.5;
            let w1 = doubled_area(a, p, c) / det;
            let w2 = doubled_area(a, b, p) / det;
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
