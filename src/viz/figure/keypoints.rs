//! The keypoint panel (the reference's perception figure): one column per chosen frame, rows
//! of input frames, keypoints overlaid, heatmaps and reconstructions; animated, one column
//! that runs through the frames.

use image::{Rgb, RgbImage, RgbaImage};
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::panel::{self, ImagePanel, Rect};
use super::{DrawResult, Figure, Scale};

/// What the panel shows of one frame.
#[derive(Debug, Clone)]
pub struct KeypointColumn {
    /// Index of the frame in the video.
    pub frame_index: usize,
    /// The input frame.
    pub frame: RgbImage,
    /// Keypoints in frame pixels.
    pub keypoints: Vec<[f32; 2]>,
    /// Heatmaps over the dimmed frame (frame size).
    pub heatmaps: RgbImage,
    /// Reconstruction of this frame from the reference frame (model size).
    pub reconstruction: RgbImage,
}

/// The keypoint figure.
#[derive(Debug, Clone)]
pub struct KeypointFigure {
    /// Title above the figure.
    pub title: String,
    /// Columns of the still figure.
    pub columns: Vec<KeypointColumn>,
    /// Frames of the animation (one column each).
    pub animation: Vec<KeypointColumn>,
    /// Keypoints per frame (one colour each in the legend).
    pub num_keypoints: usize,
    /// Frame the reconstructions start from.
    pub reference_frame: usize,
    /// Side of one cell (logical pixels).
    pub cell: f64,
}

const ROWS: [&str; 4] = ["input", "keypoints", "heatmaps", "reconstruction"];
const LEFT: f64 = 96.0;
const TOP: f64 = 44.0;
const GAP: f64 = 8.0;
const BOTTOM: f64 = 10.0;

/// Heatmaps (RGBA, opacity = strength) over the frame at 35% brightness, so that where each
/// heatmap sits in the scene stays readable.
pub fn heatmaps_over(frame: &RgbImage, heat: &RgbaImage) -> RgbImage {
    let heat = if heat.dimensions() == frame.dimensions() {
        heat.clone()
    } else {
        image::imageops::resize(
            heat,
            frame.width(),
            frame.height(),
            image::imageops::FilterType::Triangle,
        )
    };
    RgbImage::from_fn(frame.width(), frame.height(), |x, y| {
        let f = frame.get_pixel(x, y).0;
        let h = heat.get_pixel(x, y).0;
        let a = h[3] as f32 / 255.0;
        Rgb(std::array::from_fn(|c| {
            (h[c] as f32 * a + f[c] as f32 * 0.35 * (1.0 - a)).round() as u8
        }))
    })
}

impl KeypointFigure {
    fn columns_shown(&self, frame: Option<usize>) -> Vec<&KeypointColumn> {
        match frame {
            None => self.columns.iter().collect(),
            Some(k) => self.animation.get(k).into_iter().collect(),
        }
    }

    fn size_for(&self, columns: usize) -> (u32, u32) {
        let w = (LEFT + columns as f64 * (self.cell + GAP) + GAP).max(300.0);
        let rows = panel::legend_rows(12.0, w - 8.0, &panel::keypoint_entries(self.num_keypoints));
        let h =
            TOP + ROWS.len() as f64 * (self.cell + GAP) + BOTTOM + panel::LEGEND_ROW * rows as f64;
        (w.ceil() as u32, h.ceil() as u32)
    }
}

impl Figure for KeypointFigure {
    fn size(&self) -> (u32, u32) {
        self.size_for(self.columns.len())
    }

    fn animation_size(&self) -> (u32, u32) {
        self.size_for(1)
    }

    fn animation_frames(&self) -> usize {
        self.animation.len()
    }

    fn draw<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        frame: Option<usize>,
    ) -> DrawResult<DB> {
        let cols = self.columns_shown(frame);
        panel::text_at(
            area,
            s,
            &self.title,
            (LEFT, 6.0),
            13.0,
            Pos::new(HPos::Left, VPos::Top),
        )?;
        for (r, name) in ROWS.iter().enumerate() {
            let y = TOP + r as f64 * (self.cell + GAP) + self.cell / 2.0;
            let label = if *name == "reconstruction" {
                format!("from frame {}", self.reference_frame)
            } else {
                String::new()
            };
            panel::text_at(
                area,
                s,
                name,
                (LEFT - 8.0, y - if label.is_empty() { 0.0 } else { 7.0 }),
                11.0,
                Pos::new(HPos::Right, VPos::Center),
            )?;
            if !label.is_empty() {
                panel::text_at(
                    area,
                    s,
                    &label,
                    (LEFT - 8.0, y + 7.0),
                    9.0,
                    Pos::new(HPos::Right, VPos::Center),
                )?;
            }
        }
        for (c, col) in cols.iter().enumerate() {
            let x = LEFT + GAP / 2.0 + c as f64 * (self.cell + GAP);
            let cell = |r: usize, img: &RgbImage| ImagePanel {
                rect: Rect {
                    x,
                    y: TOP + r as f64 * (self.cell + GAP),
                    w: self.cell,
                    h: self.cell,
                },
                frame_w: img.width(),
                frame_h: img.height(),
            };
            let input = cell(0, &col.frame);
            input.image(area, s, &col.frame)?;
            input.title(area, s, &format!("frame {}", col.frame_index))?;
            let overlay = cell(1, &col.frame);
            overlay.image(area, s, &col.frame)?;
            overlay.keypoints(area, s, &col.keypoints, 4.0)?;
            cell(2, &col.heatmaps).image(area, s, &col.heatmaps)?;
            cell(3, &col.reconstruction).image(area, s, &col.reconstruction)?;
        }
        let y = TOP + ROWS.len() as f64 * (self.cell + GAP) + 4.0;
        let (w, _) = if frame.is_some() {
            self.animation_size()
        } else {
            self.size()
        };
        panel::legend(
            area,
            s,
            (12.0, y),
            w as f64 - 8.0,
            &panel::keypoint_entries(self.num_keypoints),
        )
    }
}
