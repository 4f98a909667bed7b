//! Evaluation curves from the JSON that `vcdn eval` (or `vcdn rollout`) wrote: edge accuracy
//! against observed frames (median with the quartile band), the confounder scatter (inferred
//! edge parameter against the true length, per relation kind, with |r|), the reliability
//! diagram of the edge probabilities (accuracy against confidence per bin, with the ECE), and
//! rollout error against horizon for the model and the baseline.

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use serde_json::Value;

use super::panel::rgb;
use super::{DrawResult, Figure, Scale};
use crate::data::relation::RelationKind;
use crate::error::{Error, Result};
use crate::viz::style;

/// One point of the accuracy curve.
#[derive(Debug, Clone, Copy)]
pub struct AccuracyAt {
    /// Frames observed to infer the graphs.
    pub observed: f64,
    /// First quartile of the per-episode edge accuracy (a fraction in [0, 1]).
    pub q1: f64,
    /// Median per-episode edge accuracy.
    pub median: f64,
    /// Third quartile of the per-episode edge accuracy.
    pub q3: f64,
}

/// The scatter of one relation kind.
#[derive(Debug, Clone)]
pub struct Scatter {
    /// The true relation kind (spring or rod) of the points.
    pub kind: RelationKind,
    /// `(true length in world units, inferred parameter)`.
    pub points: Vec<(f64, f64)>,
    /// |Pearson correlation| of the points, as the eval reported it (None where it gave none).
    pub abs_pearson: Option<f64>,
}

/// One bin of the reliability diagram.
#[derive(Debug, Clone, Copy)]
pub struct ReliabilityBin {
    /// The bin's confidence range.
    pub lower: f64,
    /// See `lower`.
    pub upper: f64,
    /// Pairs in it.
    pub count: usize,
    /// Their mean confidence.
    pub confidence: f64,
    /// Their accuracy.
    pub accuracy: f64,
}

/// One rollout-error curve.
#[derive(Debug, Clone)]
pub struct ErrorCurve {
    /// Legend text.
    pub label: String,
    /// Line colour, RGBA.
    pub color: [u8; 4],
    /// Whether the line is dashed (the baseline).
    pub dashed: bool,
    /// Mean squared error per rollout step (normalised keypoint units), step 1 first.
    pub errors: Vec<f64>,
}

/// What the curves figure shows; panels without data are left out.
#[derive(Debug, Clone, Default)]
pub struct CurvesFigure {
    /// Title above the panels.
    pub title: String,
    /// Edge accuracy against observed frames (one panel).
    pub accuracy: Vec<AccuracyAt>,
    /// Inferred edge parameter against the true length, per relation kind (one panel).
    pub scatter: Vec<Scatter>,
    /// Reliability of the chosen relations' probabilities (one panel), with the ECE.
    pub reliability: Vec<ReliabilityBin>,
    /// Expected calibration error of `reliability`.
    pub ece: Option<f64>,
    /// Rollout error against horizon, model and baseline or one curve per branch (one panel; step 0
    /// is the last history frame, so `errors[0]` is step 1).
    pub errors: Vec<ErrorCurve>,
    /// Size `(width, height)` of one panel in logical pixels; the panels stand side by side.
    pub panel_size: (u32, u32),
}

fn bad(what: &str) -> Error {
    Error::invalid(format!(
        "the JSON is not an output of `vcdn eval` or `vcdn rollout`: {what}"
    ))
}

fn num(v: &Value, key: &str) -> Result<f64> {
    v.get(key)
        .and_then(Value::as_f64)
        .ok_or_else(|| bad(&format!("'{key}' is missing or not a number")))
}

fn numbers(v: &Value) -> Option<Vec<f64>> {
    v.as_array()?.iter().map(Value::as_f64).collect()
}

/// Colour of the model's curves and of the baseline's.
const MODEL_RGBA: [u8; 4] = [31, 119, 180, 255];
const BASELINE_RGBA: [u8; 4] = [214, 39, 40, 255];

impl CurvesFigure {
    /// Reads an eval JSON (`report` with accuracy, per-episode parameters, rollout errors) or
    /// a rollout/counterfactual JSON (`branches` with per-step errors).
    pub fn from_json(json: &Value, title: String) -> Result<Self> {
        let mut fig = CurvesFigure {
            title,
            panel_size: (380, 320),
            ..Default::default()
        };
        if let Some(report) = json.get("report") {
            for p in report
                .get("edge_accuracy")
                .and_then(Value::as_array)
                .ok_or_else(|| bad("'report.edge_accuracy' is missing"))?
            {
                fig.accuracy.push(AccuracyAt {
                    observed: num(p, "observed_frames")?,
                    q1: num(p, "q1")?,
                    median: num(p, "median")?,
                    q3: num(p, "q3")?,
                });
            }
            if let Some(cal) = report.get("calibration") {
                for b in cal
                    .get("bins")
                    .and_then(Value::as_array)
                    .ok_or_else(|| bad("'report.calibration.bins' is missing"))?
                {
                    fig.reliability.push(ReliabilityBin {
                        lower: num(b, "lower")?,
                        upper: num(b, "upper")?,
                        count: num(b, "count")? as usize,
                        confidence: num(b, "confidence")?,
                        accuracy: num(b, "accuracy")?,
                    });
                }
                fig.ece = cal.get("ece").and_then(Value::as_f64);
            }
            let episodes = report
                .get("per_episode")
                .and_then(Value::as_array)
                .ok_or_else(|| bad("'report.per_episode' is missing"))?;
            for kind in [RelationKind::Spring, RelationKind::Rod] {
                let mut points = Vec::new();
                for ep in episodes {
                    let pairs = ep.get("pairs").and_then(Value::as_array).ok_or_else(|| {
                        bad("per-episode 'pairs' are missing (written by vcdn eval)")
                    })?;
                    for pair in pairs {
                        let is_kind =
                            pair.get("truth").and_then(Value::as_str) == Some(kind.name());
                        let true_param = pair.get("true_param").and_then(Value::as_f64);
                        let param = pair.get("param").and_then(Value::as_f64);
                        if let (true, Some(t), Some(p)) = (is_kind, true_param, param) {
                            points.push((t, p));
                        }
                    }
                }
                let r = report
                    .get("correlation")
                    .and_then(Value::as_array)
                    .and_then(|cs| {
                        cs.iter()
                            .find(|c| c.get("kind").and_then(Value::as_str) == Some(kind.name()))
                    })
                    .and_then(|c| c.get("abs_pearson").and_then(Value::as_f64));
                if !points.is_empty() {
                    fig.scatter.push(Scatter {
                        kind,
                        points,
                        abs_pearson: r,
                    });
                }
            }
            if let Some(e) = report.get("rollout_model").and_then(numbers) {
                fig.errors.push(ErrorCurve {
                    label: "V-CDN (inferred graph)".into(),
                    color: MODEL_RGBA,
                    dashed: false,
                    errors: e,
                });
            }
            if let Some(e) = report.get("rollout_baseline").and_then(numbers) {
                fig.errors.push(ErrorCurve {
                    label: "baseline (no inference)".into(),
                    color: BASELINE_RGBA,
                    dashed: true,
                    errors: e,
                });
            }
        } else if let Some(branches) = json.get("branches").and_then(Value::as_array) {
            for (i, b) in branches.iter().enumerate() {
                let name = b
                    .get("name")
                    .and_then(Value::as_str)
                    .unwrap_or("branch")
                    .to_string();
                let errors = b
                    .get("errors")
                    .and_then(numbers)
                    .ok_or_else(|| bad("a branch has no 'errors'"))?;
                if errors.is_empty() {
                    continue;
                }
                let color = match name.as_str() {
                    "factual" => MODEL_RGBA,
                    "baseline" => BASELINE_RGBA,
                    _ => style::keypoint_rgba(2 + i),
                };
                fig.errors.push(ErrorCurve {
                    dashed: name == "baseline",
                    label: name,
                    color,
                    errors,
                });
            }
        } else {
            return Err(bad("it has neither 'report' nor 'branches'"));
        }
        if fig.accuracy.is_empty() && fig.scatter.is_empty() && fig.errors.is_empty() {
            return Err(bad("it holds no curve to draw (no ground truth?)"));
        }
        fig.errors
            .retain(|c| c.errors.iter().all(|e| e.is_finite()));
        Ok(fig)
    }

    fn panels(&self) -> usize {
        [
            !self.accuracy.is_empty(),
            !self.scatter.is_empty(),
            self.reliability.iter().any(|b| b.count > 0),
            !self.errors.is_empty(),
        ]
        .iter()
        .filter(|&&b| b)
        .count()
    }

    fn accuracy_panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
    ) -> DrawResult<DB> {
        let x0 = self.accuracy.first().map_or(0.0, |p| p.observed) - 5.0;
        let x1 = self.accuracy.last().map_or(100.0, |p| p.observed) + 5.0;
        let mut chart = chart(area, s, "edge accuracy vs observed frames")
            .build_cartesian_2d(x0..x1, 0.0..1.0)?;
        chart
            .configure_mesh()
            .x_desc("observed frames")
            .y_desc("edge accuracy (fraction of pairs)")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.1}"))
            .label_style(s.font(10.0))
            .axis_desc_style(s.font(11.0))
            .light_line_style(RGBAColor(0, 0, 0, 0.0))
            .draw()?;
        let band: Vec<(f64, f64)> = self
            .accuracy
            .iter()
            .map(|p| (p.observed, p.q3))
            .chain(self.accuracy.iter().rev().map(|p| (p.observed, p.q1)))
            .collect();
        chart
            .draw_series(std::iter::once(Polygon::new(
                band,
                RGBAColor(MODEL_RGBA[0], MODEL_RGBA[1], MODEL_RGBA[2], 0.25).filled(),
            )))?
            .label("quartiles over episodes")
            .legend(move |(x, y)| {
                Rectangle::new(
                    [(x, y - 4), (x + 16, y + 4)],
                    RGBAColor(MODEL_RGBA[0], MODEL_RGBA[1], MODEL_RGBA[2], 0.25).filled(),
                )
            });
        let line = ShapeStyle::from(&rgb(MODEL_RGBA)).stroke_width(s.len(2.0));
        chart
            .draw_series(LineSeries::new(
                self.accuracy.iter().map(|p| (p.observed, p.median)),
                line,
            ))?
            .label("median")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], line));
        chart.draw_series(
            self.accuracy
                .iter()
                .map(|p| Circle::new((p.observed, p.median), s.len(3.0), line.filled())),
        )?;
        series_legend(&mut chart, s, SeriesLabelPosition::LowerRight)
    }

    /// Accuracy against mean confidence per bin (a bar per non-empty bin, from the bin's
    /// lower edge, its width the bin's), over the diagonal of perfect calibration.
    fn reliability_panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
    ) -> DrawResult<DB> {
        let caption = match self.ece {
            Some(e) => format!("reliability of the edge probabilities (ECE {e:.3})"),
            None => "reliability of the edge probabilities".to_string(),
        };
        let mut chart = chart(area, s, &caption).build_cartesian_2d(0.0..1.0, 0.0..1.0)?;
        chart
            .configure_mesh()
            .x_desc("confidence of the chosen relation")
            .y_desc("fraction chosen right")
            .x_label_formatter(&|v| format!("{v:.1}"))
            .y_label_formatter(&|v| format!("{v:.1}"))
            .label_style(s.font(10.0))
            .axis_desc_style(s.font(11.0))
            .light_line_style(RGBAColor(0, 0, 0, 0.0))
            .draw()?;
        let fill = RGBAColor(MODEL_RGBA[0], MODEL_RGBA[1], MODEL_RGBA[2], 0.55);
        chart
            .draw_series(
                self.reliability.iter().filter(|b| b.count > 0).map(|b| {
                    Rectangle::new([(b.lower, 0.0), (b.upper, b.accuracy)], fill.filled())
                }),
            )?
            .label("accuracy per bin")
            .legend(move |(x, y)| Rectangle::new([(x, y - 4), (x + 16, y + 4)], fill.filled()));
        let dot = ShapeStyle::from(&rgb(MODEL_RGBA)).filled();
        chart
            .draw_series(
                self.reliability
                    .iter()
                    .filter(|b| b.count > 0)
                    .map(|b| Circle::new((b.confidence, b.accuracy), s.len(3.0), dot)),
            )?
            .label("at the bin's mean confidence")
            .legend(move |(x, y)| Circle::new((x + 8, y), 3, dot));
        let diagonal = ShapeStyle::from(&RGBColor(120, 120, 120)).stroke_width(s.len(1.0));
        chart
            .draw_series(std::iter::once(DashedPathElement::new(
                vec![(0.0, 0.0), (1.0, 1.0)],
                s.len(4.0),
                s.len(3.0),
                diagonal,
            )))?
            .label("calibrated")
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], diagonal));
        series_legend(&mut chart, s, SeriesLabelPosition::UpperLeft)
    }

    fn scatter_panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
    ) -> DrawResult<DB> {
        let all = self.scatter.iter().flat_map(|c| c.points.iter());
        let (mut xa, mut xb, mut ya, mut yb) = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for &(x, y) in all {
            xa = xa.min(x);
            xb = xb.max(x);
            ya = ya.min(y);
            yb = yb.max(y);
        }
        let pad = |a: f64, b: f64| {
            let d = ((b - a) * 0.06).max(1e-3);
            (a - d)..(b + d)
        };
        let mut chart = chart(area, s, "hidden confounder: inferred vs true length")
            .build_cartesian_2d(pad(xa, xb), pad(ya, yb))?;
        chart
            .configure_mesh()
            .x_desc("true length (world units): spring rest length, rod length")
            .y_desc("inferred edge parameter (model units)")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_label_formatter(&|v| format!("{v:.1}"))
            .label_style(s.font(10.0))
            .axis_desc_style(s.font(11.0))
            .light_line_style(RGBAColor(0, 0, 0, 0.0))
            .draw()?;
        for c in &self.scatter {
            let color = rgb(style::relation_rgba(c.kind));
            let r = s.len(2.5);
            chart
                .draw_series(
                    c.points
                        .iter()
                        .map(|&(x, y)| Circle::new((x, y), r, color.mix(0.7).filled())),
                )?
                .label(match c.abs_pearson {
                    Some(r) => format!("{} (|r| = {r:.2}, n = {})", c.kind, c.points.len()),
                    None => format!("{} (n = {})", c.kind, c.points.len()),
                })
                .legend(move |(x, y)| Circle::new((x + 8, y), r, color.filled()));
        }
        series_legend(&mut chart, s, SeriesLabelPosition::UpperLeft)
    }

    fn error_panel<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
    ) -> DrawResult<DB> {
        let steps = self
            .errors
            .iter()
            .map(|c| c.errors.len())
            .max()
            .unwrap_or(1);
        let top = self
            .errors
            .iter()
            .flat_map(|c| c.errors.iter().copied())
            .fold(0.0f64, f64::max)
            .max(1e-6)
            * 1.08;
        let mut chart = chart(area, s, "rollout error vs horizon")
            .build_cartesian_2d(0.5..steps as f64 + 0.5, 0.0..top)?;
        chart
            .configure_mesh()
            .x_desc("rollout step (frames after the history)")
            .x_label_formatter(&|v| format!("{v:.0}"))
            .y_desc("keypoint MSE (normalised units²)")
            .label_style(s.font(10.0))
            .axis_desc_style(s.font(11.0))
            .light_line_style(RGBAColor(0, 0, 0, 0.0))
            .draw()?;
        for c in &self.errors {
            let st = ShapeStyle::from(&rgb(c.color)).stroke_width(s.len(2.0));
            let pts: Vec<(f64, f64)> = c
                .errors
                .iter()
                .enumerate()
                .map(|(i, e)| (i as f64 + 1.0, *e))
                .collect();
            let (dash, gap) = (s.len(5.0), s.len(3.0));
            if c.dashed {
                chart
                    .draw_series(std::iter::once(DashedPathElement::new(pts, dash, gap, st)))?
                    .label(c.label.clone())
                    .legend(move |(x, y)| {
                        DashedPathElement::new(vec![(x, y), (x + 16, y)], dash, gap, st)
                    });
            } else {
                chart
                    .draw_series(LineSeries::new(pts, st))?
                    .label(c.label.clone())
                    .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 16, y)], st));
            }
        }
        series_legend(&mut chart, s, SeriesLabelPosition::UpperLeft)
    }
}

fn chart<'a, 'b, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    s: Scale,
    caption: &str,
) -> ChartBuilder<'a, 'b, DB> {
    let mut b = ChartBuilder::on(area);
    b.caption(caption, s.font(12.0))
        .margin(s.len(10.0))
        .x_label_area_size(s.len(38.0))
        .y_label_area_size(s.len(54.0));
    b
}

fn series_legend<'a, DB: DrawingBackend + 'a, X: Ranged, Y: Ranged>(
    chart: &mut ChartContext<'a, DB, Cartesian2d<X, Y>>,
    s: Scale,
    at: SeriesLabelPosition,
) -> DrawResult<DB> {
    chart
        .configure_series_labels()
        .position(at)
        .label_font(s.font(10.0))
        .background_style(WHITE.mix(0.85))
        .border_style(RGBColor(180, 180, 180))
        .draw()
}

impl Figure for CurvesFigure {
    fn size(&self) -> (u32, u32) {
        let (w, h) = self.panel_size;
        (w * self.panels().max(1) as u32, h + 30)
    }

    fn draw<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        _frame: Option<usize>,
    ) -> DrawResult<DB> {
        let (title, body) = area.split_vertically(s.px(30.0));
        super::panel::text_at(
            &title,
            s,
            &self.title,
            (12.0, 8.0),
            13.0,
            plotters::style::text_anchor::Pos::new(
                plotters::style::text_anchor::HPos::Left,
                plotters::style::text_anchor::VPos::Top,
            ),
        )?;
        let cells = body.split_evenly((1, self.panels().max(1)));
        let mut next = cells.iter();
        if !self.accuracy.is_empty() {
            self.accuracy_panel(next.next().expect("one cell per panel"), s)?;
        }
        if !self.scatter.is_empty() {
            self.scatter_panel(next.next().expect("one cell per panel"), s)?;
        }
        if self.reliability.iter().any(|b| b.count > 0) {
            self.reliability_panel(next.next().expect("one cell per panel"), s)?;
        }
        if !self.errors.is_empty() {
            self.error_panel(next.next().expect("one cell per panel"), s)?;
        }
        Ok(())
    }
}
