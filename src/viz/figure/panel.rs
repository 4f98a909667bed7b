//! Building blocks of the image figures: a frame shown in a rectangle, with keypoints,
//! graphs (relation by colour and line style, confidence by opacity and label) and
//! trajectories drawn over it in frame-pixel coordinates; titles and legends.

use glam::{DVec2, Vec2};
use image::RgbImage;
use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::{DrawResult, Scale};
use crate::data::relation::RelationKind;
use crate::viz::graph::DrawnPair;
use crate::viz::style;

/// A rectangle in logical pixels.
#[derive(Debug, Clone, Copy)]
pub struct Rect {
    /// Left edge, from the figure's left.
    pub x: f64,
    /// Top edge, from the figure's top (y grows downward).
    pub y: f64,
    /// Width, rightward from `x`.
    pub w: f64,
    /// Height, downward from `y`.
    pub h: f64,
}

/// Opaque plotters colour of an RGBA style colour.
pub fn rgb(c: [u8; 4]) -> RGBColor {
    RGBColor(c[0], c[1], c[2])
}

/// Plotters colour with opacity `alpha`.
pub fn rgba(c: [u8; 4], alpha: f64) -> RGBAColor {
    RGBAColor(c[0], c[1], c[2], alpha.clamp(0.0, 1.0))
}

/// Colour marking an edited edge (not used for keypoints or relations).
pub const EDIT_HIGHLIGHT: [u8; 4] = [255, 193, 7, 255];

/// A frame of `frame_w` x `frame_h` pixels shown in `rect`.
#[derive(Debug, Clone, Copy)]
pub struct ImagePanel {
    /// Where the frame is drawn (logical pixels).
    pub rect: Rect,
    /// Width of the frame in its own pixels.
    pub frame_w: u32,
    /// Height of the frame in its own pixels.
    pub frame_h: u32,
}

/// Splits a polyline into the pieces inside `[0, w] x [0, h]` (segments clipped with
/// Liang-Barsky), so that trajectories leaving the frame do not spill over other panels.
pub fn clip_polyline(pts: &[[f32; 2]], w: f32, h: f32) -> Vec<Vec<[f32; 2]>> {
    let mut pieces: Vec<Vec<[f32; 2]>> = Vec::new();
    let mut current: Vec<[f32; 2]> = Vec::new();
    for seg in pts.windows(2) {
        let (a, b) = (Vec2::from(seg[0]), Vec2::from(seg[1]));
        let d = b - a;
        let (mut t0, mut t1) = (0f32, 1f32);
        let mut visible = a.is_finite() && b.is_finite();
        for (p, q) in [(-d.x, a.x), (d.x, w - a.x), (-d.y, a.y), (d.y, h - a.y)] {
            if !visible {
                break;
            }
            if p == 0.0 {
                visible = q >= 0.0;
            } else {
                let r = q / p;
                if p < 0.0 {
                    t0 = t0.max(r);
                } else {
                    t1 = t1.min(r);
                }
                visible = t0 <= t1;
            }
        }
        if !visible {
            if current.len() > 1 {
                pieces.push(std::mem::take(&mut current));
            }
            current.clear();
            continue;
        }
        let at = |t: f32| (a + t * d).to_array();
        if current.is_empty() || t0 > 0.0 {
            if current.len() > 1 {
                pieces.push(std::mem::take(&mut current));
            }
            current = vec![at(t0)];
        }
        current.push(at(t1));
        if t1 < 1.0 {
            pieces.push(std::mem::take(&mut current));
        }
    }
    if current.len() > 1 {
        pieces.push(current);
    }
    pieces
}

impl ImagePanel {
    /// Whether a frame-pixel point lies inside the frame.
    pub fn contains(&self, p: [f32; 2]) -> bool {
        let p = Vec2::from(p);
        let frame = Vec2::new(self.frame_w as f32, self.frame_h as f32);
        p.cmpge(Vec2::ZERO).all() && p.cmple(frame).all()
    }

    /// A solid or dashed polyline in frame pixels, clipped to the panel.
    fn clipped<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        pts: &[[f32; 2]],
        style: ShapeStyle,
        dashed: bool,
    ) -> DrawResult<DB> {
        for piece in clip_polyline(pts, self.frame_w as f32, self.frame_h as f32) {
            let line: Vec<(i32, i32)> = piece.iter().map(|p| self.at(s, *p)).collect();
            if dashed {
                area.draw(&DashedPathElement::new(line, s.len(4.0), s.len(3.0), style))?;
            } else {
                area.draw(&PathElement::new(line, style))?;
            }
        }
        Ok(())
    }

    /// A note in the panel's lower left corner, on a light box.
    pub fn note<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        text: &str,
    ) -> DrawResult<DB> {
        let r = self.rect;
        let w = 6.0 + 5.6 * text.chars().count() as f64;
        area.draw(&Rectangle::new(
            [
                (s.px(r.x + 1.0), s.px(r.y + r.h - 15.0)),
                (s.px(r.x + 1.0 + w), s.px(r.y + r.h - 1.0)),
            ],
            WHITE.mix(0.8).filled(),
        ))?;
        text_at(
            area,
            s,
            text,
            (r.x + 4.0, r.y + r.h - 8.0),
            9.5,
            Pos::new(HPos::Left, VPos::Center),
        )
    }

    /// Frame pixel coordinates to device coordinates.
    pub fn at(&self, s: Scale, p: [f32; 2]) -> (i32, i32) {
        let r = self.rect;
        let frame = DVec2::new(self.frame_w as f64, self.frame_h as f64);
        let logical =
            DVec2::new(r.x, r.y) + Vec2::from(p).as_dvec2() * DVec2::new(r.w, r.h) / frame;
        (s.px(logical.x), s.px(logical.y))
    }

    /// Logical pixels per frame pixel.
    pub fn zoom(&self) -> f64 {
        self.rect.w / self.frame_w as f64
    }

    /// Draws `img` (any size) filling the rectangle: nearest-neighbour when enlarging, so
    /// that model-resolution pictures stay crisp.
    pub fn image<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        img: &RgbImage,
    ) -> DrawResult<DB> {
        let (w, h) = (s.len(self.rect.w), s.len(self.rect.h));
        let filter = if w >= img.width() {
            image::imageops::FilterType::Nearest
        } else {
            image::imageops::FilterType::Triangle
        };
        let scaled = image::imageops::resize(img, w, h, filter);
        let elem = BitMapElement::with_owned_buffer(
            (s.px(self.rect.x), s.px(self.rect.y)),
            (w, h),
            scaled.into_raw(),
        )
        .expect("buffer matches its size");
        area.draw(&elem)?;
        self.border(area, s)
    }

    /// A thin frame around the panel.
    pub fn border<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
    ) -> DrawResult<DB> {
        let r = self.rect;
        area.draw(&Rectangle::new(
            [(s.px(r.x), s.px(r.y)), (s.px(r.x + r.w), s.px(r.y + r.h))],
            ShapeStyle::from(&RGBColor(90, 90, 90)).stroke_width(s.len(0.6)),
        ))
    }

    /// A title centred above the panel.
    pub fn title<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        text: &str,
    ) -> DrawResult<DB> {
        let r = self.rect;
        text_at(
            area,
            s,
            text,
            (r.x + r.w / 2.0, r.y - 4.0),
            12.0,
            Pos::new(HPos::Center, VPos::Bottom),
        )
    }

    /// Keypoints as filled dots in their stable colours, outlined for contrast.
    pub fn keypoints<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        pts: &[[f32; 2]],
        radius: f64,
    ) -> DrawResult<DB> {
        for (k, p) in pts.iter().enumerate() {
            if !self.contains(*p) {
                continue;
            }
            let c = self.at(s, *p);
            area.draw(&Circle::new(
                c,
                s.len(radius),
                rgb(style::keypoint_rgba(k)).filled(),
            ))?;
            area.draw(&Circle::new(
                c,
                s.len(radius),
                ShapeStyle::from(&BLACK).stroke_width(s.len(0.8)),
            ))?;
        }
        Ok(())
    }

    /// A graph over the keypoints `nodes`: springs as coils, rods as thick bars, each in
    /// its relation colour with opacity growing with confidence; `show_confidence` labels
    /// each relation with its probability (when at most 12 are drawn). Pairs in `marked` get a highlight (an edited
    /// edge; a removed one is marked by a dashed highlight alone).
    pub fn graph<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        pairs: &[DrawnPair],
        nodes: &[[f32; 2]],
        show_confidence: bool,
        marked: &[(usize, usize)],
    ) -> DrawResult<DB> {
        let is_marked = |p: &DrawnPair| {
            marked
                .iter()
                .any(|&(a, b)| (a, b) == (p.i, p.j) || (b, a) == (p.i, p.j))
        };
        for p in pairs.iter().filter(|p| is_marked(p)) {
            let halo = ShapeStyle::from(&rgba(EDIT_HIGHLIGHT, 0.85)).stroke_width(s.len(7.0));
            let dashed = p.kind == RelationKind::None;
            self.clipped(area, s, &[nodes[p.i], nodes[p.j]], halo, dashed)?;
        }
        let drawn = pairs
            .iter()
            .filter(|p| p.kind != RelationKind::None)
            .count();
        for p in pairs.iter().filter(|p| p.kind != RelationKind::None) {
            // Coils 3 logical pixels wide, narrower on short edges so they stay lines.
            let (a, b) = (nodes[p.i], nodes[p.j]);
            let len = Vec2::from(a).distance(Vec2::from(b));
            let amplitude = ((3.0 / self.zoom()) as f32).min(0.08 * len);
            let line = style::relation_polyline(p.kind, a, b, amplitude);
            let alpha = 0.25 + 0.75 * p.confidence.clamp(0.0, 1.0) as f64;
            let width = if p.kind == RelationKind::Rod {
                3.5
            } else {
                1.6
            };
            let st = ShapeStyle::from(&rgba(style::relation_rgba(p.kind), alpha))
                .stroke_width(s.len(width));
            self.clipped(area, s, &line, st, false)?;
            // Percentages stay readable up to a dozen relations; beyond, opacity alone.
            if show_confidence && drawn <= 12 {
                let mid = (Vec2::from(a) + Vec2::from(b)) / 2.0;
                let (x, y) = self.at(s, mid.to_array());
                area.draw(&Text::new(
                    format!("{:.0}%", 100.0 * p.confidence),
                    (x + s.px(3.0), y - s.px(3.0)),
                    s.font(8.0).color(&rgb(style::relation_rgba(p.kind))),
                ))?;
            }
        }
        Ok(())
    }

    /// A polyline in frame pixels, clipped to the panel: solid, or dashed (the truth in
    /// every figure).
    pub fn path<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        pts: &[[f32; 2]],
        color: RGBAColor,
        width: f64,
        dashed: bool,
    ) -> DrawResult<DB> {
        let style = ShapeStyle::from(&color).stroke_width(s.len(width));
        self.clipped(area, s, pts, style, dashed)
    }
}

/// Text at a logical position with an anchor.
pub fn text_at<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    s: Scale,
    text: &str,
    at: (f64, f64),
    size: f64,
    anchor: Pos,
) -> DrawResult<DB> {
    area.draw(&Text::new(
        text.to_string(),
        (s.px(at.0), s.px(at.1)),
        s.font(size).color(&BLACK).pos(anchor),
    ))
}

/// How a legend entry is drawn.
#[derive(Debug, Clone, Copy)]
pub enum Swatch {
    /// A filled dot of this RGBA colour (a keypoint).
    Dot([u8; 4]),
    /// A short line (a trajectory or curve).
    Line {
        /// RGBA colour.
        color: [u8; 4],
        /// Line width in logical pixels.
        width: f64,
        /// Whether the line is dashed.
        dashed: bool,
    },
    /// A short edge drawn in the relation's colour and line style.
    Relation(RelationKind),
    /// A translucent bar of this RGBA colour (the edited-edge highlight).
    Band([u8; 4]),
}

/// Width of a legend entry (logical pixels).
fn entry_width(label: &str) -> f64 {
    22.0 + 6.5 * label.chars().count() as f64 + 14.0
}

/// Height of a legend row (logical pixels).
pub const LEGEND_ROW: f64 = 16.0;

/// Rows a legend of `entries` takes from `x0` when wrapped before `max_x`.
pub fn legend_rows(x0: f64, max_x: f64, entries: &[(Swatch, String)]) -> usize {
    let mut rows = 1;
    let mut x = x0;
    for (_, label) in entries {
        if x > x0 && x + entry_width(label) > max_x {
            rows += 1;
            x = x0;
        }
        x += entry_width(label);
    }
    rows
}

/// Draws legend entries in rows from `(x, y)` (logical, top left), wrapping before `max_x`
/// ([`legend_rows`] rows of [`LEGEND_ROW`]).
pub fn legend<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    s: Scale,
    at: (f64, f64),
    max_x: f64,
    entries: &[(Swatch, String)],
) -> DrawResult<DB> {
    let (mut x, mut mid) = (at.0, at.1 + 6.0);
    for (swatch, label) in entries {
        if x > at.0 && x + entry_width(label) > max_x {
            x = at.0;
            mid += LEGEND_ROW;
        }
        match *swatch {
            Swatch::Dot(c) => {
                area.draw(&Circle::new(
                    (s.px(x + 6.0), s.px(mid)),
                    s.len(4.0),
                    rgb(c).filled(),
                ))?;
            }
            Swatch::Line {
                color,
                width,
                dashed,
            } => {
                let pts = vec![(s.px(x), s.px(mid)), (s.px(x + 18.0), s.px(mid))];
                let st = ShapeStyle::from(&rgb(color)).stroke_width(s.len(width));
                if dashed {
                    area.draw(&DashedPathElement::new(pts, s.len(4.0), s.len(3.0), st))?;
                } else {
                    area.draw(&PathElement::new(pts, st))?;
                }
            }
            Swatch::Relation(kind) => {
                let line: Vec<(i32, i32)> = style::relation_polyline(
                    kind,
                    [x as f32, mid as f32],
                    [(x + 18.0) as f32, mid as f32],
                    3.0,
                )
                .into_iter()
                .map(|q| (s.px(q[0] as f64), s.px(q[1] as f64)))
                .collect();
                let width = if kind == RelationKind::Rod { 3.5 } else { 1.6 };
                area.draw(&PathElement::new(
                    line,
                    ShapeStyle::from(&rgb(style::relation_rgba(kind))).stroke_width(s.len(width)),
                ))?;
            }
            Swatch::Band(c) => {
                area.draw(&Rectangle::new(
                    [
                        (s.px(x), s.px(mid - 4.0)),
                        (s.px(x + 18.0), s.px(mid + 4.0)),
                    ],
                    rgba(c, 0.6).filled(),
                ))?;
            }
        }
        text_at(
            area,
            s,
            label,
            (x + 22.0, mid),
            10.0,
            Pos::new(HPos::Left, VPos::Center),
        )?;
        x += entry_width(label);
    }
    Ok(())
}

/// Legend entries for the keypoints `0..n`.
pub fn keypoint_entries(n: usize) -> Vec<(Swatch, String)> {
    (0..n)
        .map(|k| {
            (
                Swatch::Dot(style::keypoint_rgba(k)),
                format!("keypoint {k}"),
            )
        })
        .collect()
}

/// Legend entries for the relation kinds that can appear in a graph.
pub fn relation_entries() -> Vec<(Swatch, String)> {
    vec![
        (Swatch::Relation(RelationKind::Spring), "spring".into()),
        (Swatch::Relation(RelationKind::Rod), "rod".into()),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn polylines_are_clipped_to_the_frame() {
        // Inside: unchanged.
        let inside = clip_polyline(&[[1.0, 1.0], [5.0, 5.0], [9.0, 1.0]], 10.0, 10.0);
        assert_eq!(inside, vec![vec![[1.0, 1.0], [5.0, 5.0], [9.0, 1.0]]]);
        // Leaves and comes back: two pieces, cut at the border.
        let pieces = clip_polyline(
            &[[5.0, 5.0], [15.0, 5.0], [15.0, 8.0], [5.0, 8.0]],
            10.0,
            10.0,
        );
        assert_eq!(
            pieces,
            vec![vec![[5.0, 5.0], [10.0, 5.0]], vec![[10.0, 8.0], [5.0, 8.0]]]
        );
        // Entirely outside or not finite: nothing.
        assert!(clip_polyline(&[[20.0, 20.0], [30.0, 30.0]], 10.0, 10.0).is_empty());
        assert!(clip_polyline(&[[1.0, 1.0], [f32::NAN, 2.0]], 10.0, 10.0).is_empty());
    }
}
