//! The Multi-Body renderer, matching the reference's matplotlib frames.
//!
//! White background; each ball a filled disk of radius `r` world units, drawn in
//! ball-index order at alpha 0.5 and blended over what is already drawn, colours by index
//! from [`PALETTE`]. At the reference size of 110 px, pixel centres sit at
//! `col = 0.706 x + 53.5`, `row = -0.706 y + 53.5` (view limits +-80, y up); other sizes show
//! the same view, scaled. Antialiasing uses the exact area of the disk inside each
//! pixel (integrated along 8 sub-columns), as Agg's coverage does.

use glam::{DVec2, I64Vec2};
use image::RgbImage;

/// matplotlib's royalblue, tomato, limegreen, orange, violet, chocolate, black, crimson:
/// the reference's colour for ball `b` is `PALETTE[b % 8]`.
pub const PALETTE: [[u8; 3]; 8] = [
    [65, 105, 225],
    [255, 99, 71],
    [50, 205, 50],
    [255, 165, 0],
    [238, 130, 238],
    [210, 105, 30],
    [0, 0, 0],
    [220, 20, 60],
];

/// The colour of ball `b`.
pub fn ball_color(b: usize) -> [u8; 3] {
    PALETTE[b % PALETTE.len()]
}

/// The reference frame size in pixels.
pub const REFERENCE_SIZE: u32 = 110;

/// Pixels per world unit at the reference size.
const REFERENCE_SCALE: f64 = 0.706;
/// Image-edge coordinate of the world origin at the reference size (pixel centre 53.5).
const REFERENCE_ORIGIN: f64 = 54.0;
/// Pixels per world unit at the reference size along each axis: rows grow downwards, y upwards.
const WORLD_TO_PIXEL_AXES: DVec2 = DVec2::new(REFERENCE_SCALE, -REFERENCE_SCALE);
/// matplotlib draws alpha 0.5 as the 8-bit value 128.
const BALL_ALPHA: f64 = 128.0 / 255.0;
const SUB_COLUMNS: usize = 8;

/// Maps world coordinates to the pixels of a square frame of `size` pixels.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct View {
    /// Side of the square frame in pixels.
    pub size: u32,
}

impl View {
    /// The view for frames of `size` x `size` pixels.
    pub fn new(size: u32) -> Self {
        View { size }
    }

    /// Pixels per world unit.
    pub fn scale(&self) -> f64 {
        REFERENCE_SCALE * self.size as f64 / REFERENCE_SIZE as f64
    }

    /// `[col, row]` of world point `p`, with pixel centres at integer coordinates.
    pub fn pixel_from_world(&self, p: [f64; 2]) -> [f64; 2] {
        let k = self.size as f64 / REFERENCE_SIZE as f64;
        ((WORLD_TO_PIXEL_AXES * DVec2::from(p) + REFERENCE_ORIGIN) * k - 0.5).to_array()
    }

    /// World point at pixel `[col, row]` (inverse of [`View::pixel_from_world`]).
    pub fn world_from_pixel(&self, px: [f64; 2]) -> [f64; 2] {
        let k = self.size as f64 / REFERENCE_SIZE as f64;
        (((DVec2::from(px) + 0.5) / k - REFERENCE_ORIGIN) / WORLD_TO_PIXEL_AXES).to_array()
    }
}

/// Draws one frame of balls at `positions` (world units) into a new image.
pub fn render_frame(positions: &[[f64; 2]], radius: f64, view: View) -> RgbImage {
    let mut img = RgbImage::from_pixel(view.size, view.size, image::Rgb([255, 255, 255]));
    render_into(&mut img, positions, radius, view);
    img
}

/// Draws balls over `img` (which must be `view.size` square).
pub fn render_into(img: &mut RgbImage, positions: &[[f64; 2]], radius: f64, view: View) {
    let r = radius * view.scale();
    let size = view.size as i64;
    for (b, p) in positions.iter().enumerate() {
        let centre = DVec2::from(view.pixel_from_world(*p));
        if !centre.is_finite() {
            continue;
        }
        let color = ball_color(b).map(f64::from);
        // Pixel bounds `[col, row]` of the disk, within the frame.
        let lo = (centre - r - 0.5).floor().as_i64vec2().max(I64Vec2::ZERO);
        let hi = (centre + r + 0.5)
            .ceil()
            .as_i64vec2()
            .min(I64Vec2::splat(size - 1));
        for row in lo.y..=hi.y {
            for col in lo.x..=hi.x {
                let cover = pixel_coverage(DVec2::new(col as f64, row as f64) - centre, r);
                if cover <= 0.0 {
                    continue;
                }
                let a = BALL_ALPHA * cover;
                let px = img.get_pixel_mut(col as u32, row as u32);
                for (channel, src) in px.0.iter_mut().zip(color) {
                    let dst = *channel as f64;
                    *channel = (dst + (src - dst) * a).floor().clamp(0.0, 255.0) as u8;
                }
            }
        }
    }
}

/// Area of the disk of radius `r` centred at the origin inside the unit pixel centred at
/// `offset`.
fn pixel_coverage(offset: DVec2, r: f64) -> f64 {
    let DVec2 { x: dx, y: dy } = offset;
    let axis_distance = offset.abs();
    // The pixel's farthest and nearest points from the disk's centre.
    let far = (axis_distance + 0.5).length();
    if far <= r {
        return 1.0;
    }
    let near = (axis_distance - 0.5).map(|v| v.max(0.0)).length();
    if near >= r {
        return 0.0;
    }
    let mut area = 0.0;
    for s in 0..SUB_COLUMNS {
        let x = dx - 0.5 + (s as f64 + 0.5) / SUB_COLUMNS as f64;
        let h2 = r * r - x * x;
        if h2 <= 0.0 {
            continue;
        }
        let h = h2.sqrt();
        let overlap = (dy + 0.5).min(h) - (dy - 0.5).max(-h);
        area += overlap.max(0.0);
    }
    area / SUB_COLUMNS as f64
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn view_matches_the_reference_mapping_at_110() {
        let v = View::new(110);
        let [c, r] = v.pixel_from_world([10.0, 20.0]);
        assert!((c - (0.706 * 10.0 + 53.5)).abs() < 1e-12);
        assert!((r - (-0.706 * 20.0 + 53.5)).abs() < 1e-12);
        let back = v.world_from_pixel([c, r]);
        assert!((back[0] - 10.0).abs() < 1e-9 && (back[1] - 20.0).abs() < 1e-9);
    }

    #[test]
    fn coverage_integrates_to_the_disk_area() {
        let r = 4.236;
        let mut total = 0.0;
        for row in -6..=6 {
            for col in -6..=6 {
                total += pixel_coverage(DVec2::new(col as f64 - 0.3, row as f64 + 0.2), r);
            }
        }
        let exact = std::f64::consts::PI * r * r;
        assert!((total - exact).abs() / exact < 2e-3, "{total} vs {exact}");
    }

    #[test]
    fn a_ball_interior_has_the_reference_colour() {
        let img = render_frame(&[[0.0, 0.0]], 6.0, View::new(110));
        // The reference reads royalblue at alpha 0.5 on white back as (159, 179, 239).
        assert_eq!(img.get_pixel(53, 53).0, [159, 179, 239]);
        assert_eq!(img.get_pixel(0, 0).0, [255, 255, 255]);
    }
}
