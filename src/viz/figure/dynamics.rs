//! Discovery-and-prediction panels (the reference's dynamics figure) and counterfactual
//! panels. Each branch (the truth, the model, the baseline; or factual and counterfactual)
//! gets a graph cell (its graph over the keypoints at the last history frame) and one cell
//! per chosen rollout step: the frame at that time, predicted trajectories so far (solid) over
//! the true ones (dashed), the predicted keypoints and the graph at their positions.
//! Dynamics figures put branches in rows; counterfactual figures put them side by side.

use image::RgbImage;
use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use super::panel::{self, ImagePanel, Rect, Swatch};
use super::{DrawResult, Figure, Scale};
use crate::viz::graph::DrawnPair;
use crate::viz::style;

/// One branch of the figure.
#[derive(Debug, Clone)]
pub struct FigureBranch {
    /// Label of the row (or column): `truth`, `V-CDN`, `baseline`, `factual`, `counterfactual`.
    pub label: String,
    /// The branch's graph.
    pub graph: Vec<DrawnPair>,
    /// Whether to label relations with their probability (inferred graphs).
    pub show_confidence: bool,
    /// Pairs to highlight (edited edges).
    pub marked: Vec<(usize, usize)>,
    /// Predicted keypoints per rollout step, frame pixels (empty: the truth branch).
    pub predicted: Vec<Vec<[f32; 2]>>,
    /// True keypoints per rollout step, frame pixels, where known.
    pub truth: Option<Vec<Vec<[f32; 2]>>>,
    /// The frame behind each rollout step (the true future, or a re-simulation of it).
    pub frames: Vec<RgbImage>,
    /// Mean squared error per step (normalised units), where truth is known.
    pub errors: Vec<f64>,
}

/// The figure.
#[derive(Debug, Clone)]
pub struct RolloutFigure {
    /// Title above the figure (the source's name).
    pub title: String,
    /// A second, smaller title line.
    pub subtitle: String,
    /// The frame where the rollout starts (the last history frame).
    pub start_frame: RgbImage,
    /// Frame index of `start_frame` in the source.
    pub start_index: usize,
    /// Keypoints at the start frame, frame pixels.
    pub start_keypoints: Vec<[f32; 2]>,
    /// The branches, in rows (or, `side_by_side`, in columns), top (left) first.
    pub branches: Vec<FigureBranch>,
    /// Rollout steps shown in the still figure (1-based).
    pub steps: Vec<usize>,
    /// Side of one image cell, in logical pixels.
    pub cell: f64,
    /// Branches side by side (columns) instead of in rows.
    pub side_by_side: bool,
}

const TITLE_LINES: f64 = 40.0;
const GAP: f64 = 10.0;
const TITLE: f64 = 18.0;
const BOTTOM: f64 = 8.0;

impl RolloutFigure {
    fn num_steps(&self) -> usize {
        self.branches
            .iter()
            .map(|b| b.predicted.len().max(b.frames.len()))
            .max()
            .unwrap_or(0)
    }

    /// Grid position `(row, column)` of a branch's cell `c` (0: graph, then steps).
    fn place(&self, branch: usize, c: usize) -> (usize, usize) {
        if self.side_by_side {
            (c, branch)
        } else {
            (branch, c)
        }
    }

    fn grid(&self, steps_shown: usize) -> (usize, usize) {
        let cells = 1 + steps_shown;
        if self.side_by_side {
            (cells, self.branches.len())
        } else {
            (self.branches.len(), cells)
        }
    }

    /// Left margin: room for row labels when branches are rows.
    fn left(&self) -> f64 {
        if self.side_by_side {
            16.0
        } else {
            96.0
        }
    }

    /// Top of the grid: below the titles (and the column labels when side by side).
    fn top(&self) -> f64 {
        TITLE_LINES + TITLE + if self.side_by_side { 18.0 } else { 0.0 }
    }

    fn rect(&self, row: usize, col: usize) -> Rect {
        Rect {
            x: self.left() + col as f64 * (self.cell + GAP),
            y: self.top() + row as f64 * (self.cell + GAP + TITLE),
            w: self.cell,
            h: self.cell,
        }
    }

    fn panel(&self, row: usize, col: usize, frame: &RgbImage) -> ImagePanel {
        ImagePanel {
            rect: self.rect(row, col),
            frame_w: frame.width(),
            frame_h: frame.height(),
        }
    }

    fn size_for(&self, steps_shown: usize) -> (u32, u32) {
        let (rows, _) = self.grid(steps_shown);
        let w = self.width_for(steps_shown);
        let h = self.top()
            + rows as f64 * (self.cell + GAP + TITLE)
            + self.legend_height(steps_shown)
            + BOTTOM;
        (w.ceil() as u32, h.ceil() as u32)
    }

    /// The legend: keypoint colours, then relation kinds and line styles.
    fn legend_parts(&self) -> [Vec<(Swatch, String)>; 2] {
        let mut rest = panel::relation_entries();
        for (dashed, name) in [(false, "predicted"), (true, "true")] {
            rest.push((
                Swatch::Line {
                    color: [60, 60, 60, 255],
                    width: 2.0,
                    dashed,
                },
                name.into(),
            ));
        }
        if self.branches.iter().any(|b| !b.marked.is_empty()) {
            rest.push((Swatch::Band(panel::EDIT_HIGHLIGHT), "edited edge".into()));
        }
        [panel::keypoint_entries(self.start_keypoints.len()), rest]
    }

    fn width_for(&self, steps_shown: usize) -> f64 {
        let (_, cols) = self.grid(steps_shown);
        (self.left() + cols as f64 * (self.cell + GAP)).max(480.0)
    }

    fn legend_height(&self, steps_shown: usize) -> f64 {
        let w = self.width_for(steps_shown);
        self.legend_parts()
            .iter()
            .map(|e| panel::legend_rows(12.0, w - 12.0, e) as f64 * panel::LEGEND_ROW)
            .sum()
    }

    fn legend<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        y: f64,
        shown: usize,
    ) -> DrawResult<DB> {
        let w = self.width_for(shown);
        let mut y = y;
        for part in self.legend_parts() {
            panel::legend(area, s, (12.0, y), w - 12.0, &part)?;
            y += panel::legend_rows(12.0, w - 12.0, &part) as f64 * panel::LEGEND_ROW;
        }
        Ok(())
    }

    fn draw_step<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        branch: &FigureBranch,
        row: usize,
        col: usize,
        step: usize,
    ) -> DrawResult<DB> {
        let frame = branch
            .frames
            .get(step - 1)
            .or(branch.frames.last())
            .unwrap_or(&self.start_frame);
        let p = self.panel(row, col, frame);
        p.image(area, s, frame)?;
        p.title(
            area,
            s,
            &format!("t + {step} (frame {})", self.start_index + step),
        )?;
        let n = self.start_keypoints.len();
        let upto = |rows: &[Vec<[f32; 2]>], k: usize| -> Vec<[f32; 2]> {
            std::iter::once(self.start_keypoints[k])
                .chain(rows.iter().take(step).map(|r| r[k]))
                .collect()
        };
        if let Some(truth) = &branch.truth {
            for k in 0..n {
                p.path(
                    area,
                    s,
                    &upto(truth, k),
                    panel::rgba(style::keypoint_rgba(k), 0.9),
                    1.6,
                    true,
                )?;
            }
        }
        if !branch.predicted.is_empty() {
            let now: Vec<[f32; 2]> =
                branch.predicted[(step - 1).min(branch.predicted.len() - 1)].clone();
            p.graph(area, s, &branch.graph, &now, false, &branch.marked)?;
            for k in 0..n {
                p.path(
                    area,
                    s,
                    &upto(&branch.predicted, k),
                    panel::rgba(style::keypoint_rgba(k), 1.0),
                    2.0,
                    false,
                )?;
            }
            p.keypoints(area, s, &now, 3.5)?;
        } else if let Some(truth) = &branch.truth {
            let now = truth[(step - 1).min(truth.len() - 1)].clone();
            p.graph(area, s, &branch.graph, &now, false, &branch.marked)?;
            p.keypoints(area, s, &now, 3.5)?;
        }
        if let Some(e) = branch.errors.get(step - 1) {
            p.note(area, s, &format!("MSE {e:.4}"))?;
        }
        Ok(())
    }

    fn draw_all<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        steps: &[usize],
    ) -> DrawResult<DB> {
        panel::text_at(
            area,
            s,
            &self.title,
            (12.0, 6.0),
            13.0,
            Pos::new(HPos::Left, VPos::Top),
        )?;
        panel::text_at(
            area,
            s,
            &self.subtitle,
            (12.0, 24.0),
            10.0,
            Pos::new(HPos::Left, VPos::Top),
        )?;
        for (b, branch) in self.branches.iter().enumerate() {
            // Branch label: left of its row, or above its column.
            let (r0, c0) = self.place(b, 0);
            let rect = self.rect(r0, c0);
            if self.side_by_side {
                panel::text_at(
                    area,
                    s,
                    &branch.label,
                    (rect.x + rect.w / 2.0, rect.y - TITLE - 2.0),
                    12.0,
                    Pos::new(HPos::Center, VPos::Bottom),
                )?;
            } else {
                panel::text_at(
                    area,
                    s,
                    &branch.label,
                    (self.left() - 10.0, rect.y + rect.h / 2.0),
                    11.0,
                    Pos::new(HPos::Right, VPos::Center),
                )?;
            }
            let g = self.panel(r0, c0, &self.start_frame);
            g.image(area, s, &self.start_frame)?;
            g.title(area, s, &format!("graph at frame {}", self.start_index))?;
            g.graph(
                area,
                s,
                &branch.graph,
                &self.start_keypoints,
                branch.show_confidence,
                &branch.marked,
            )?;
            g.keypoints(area, s, &self.start_keypoints, 4.0)?;
            for (c, &step) in steps.iter().enumerate() {
                let (r, col) = self.place(b, c + 1);
                self.draw_step(area, s, branch, r, col, step)?;
            }
        }
        let (rows, _) = self.grid(steps.len());
        self.legend(
            area,
            s,
            self.top() + rows as f64 * (self.cell + GAP + TITLE) - 4.0,
            steps.len(),
        )
    }
}

impl Figure for RolloutFigure {
    fn size(&self) -> (u32, u32) {
        self.size_for(self.steps.len())
    }

    fn animation_size(&self) -> (u32, u32) {
        self.size_for(1)
    }

    fn animation_frames(&self) -> usize {
        self.num_steps()
    }

    fn draw<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        frame: Option<usize>,
    ) -> DrawResult<DB> {
        match frame {
            None => self.draw_all(area, s, &self.steps),
            // The graph and one step cell per branch, advancing.
            Some(k) => self.draw_all(area, s, &[k + 1]),
        }
    }
}
