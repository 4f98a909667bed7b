//! Logs an inferred graph and its rollouts: the frames with keypoints and the inferred graph
//! drawn over them, graph views of the inferred (and true) graph, predicted and true future
//! trajectories with the predicted uncertainty, per-keypoint errors, and the edge-type
//! probabilities as the observation grows. Entity paths: [`super::paths`].

use rerun::RecordingStream;

use super::episode::image_point;
use super::paths;
use super::style;
use crate::data::relation::{self, RelationKind};
use crate::error::{Error, Result};
use crate::model::features::ACCELERATION_SCALE;
use crate::model::perception::PixelMap;
use crate::sim::render::View;

fn rr(e: rerun::RecordingStreamError) -> Error {
    Error::invalid(format!("cannot log to the recording: {e}"))
}

/// One pair of an inferred (or edited) graph, ready to draw.
#[derive(Debug, Clone)]
pub struct DrawnPair {
    /// The pair's larger keypoint index.
    pub i: usize,
    /// The pair's smaller keypoint index.
    pub j: usize,
    /// The relation drawn.
    pub kind: RelationKind,
    /// Probability of `kind` (1 for an edit).
    pub confidence: f32,
    /// Parameter in world units, when known.
    pub param_world: Option<f64>,
}

/// One predicted future (factual or counterfactual) with its truth.
pub struct Branch<'a> {
    /// Entity root name (`factual`, `counterfactual`, ...).
    pub name: &'a str,
    /// The graph it was rolled out under (empty for the baseline).
    pub graph: &'a [DrawnPair],
    /// Frame index of the first predicted frame.
    pub first_frame: usize,
    /// `[step][node]` predicted keypoints (normalised).
    pub means: &'a [Vec<[f32; 2]>],
    /// `[step][node]` Cholesky factors (log l11, log l22, l21).
    pub cholesky: &'a [Vec<[f32; 3]>],
    /// `[step][node]` true positions of the nodes (normalised), where known.
    pub truth: Option<&'a [Vec<[f32; 2]>]>,
}

/// Logs the frames (encoded PNGs) with keypoints and the inferred graph over them.
pub fn log_observation(
    rec: &RecordingStream,
    frames_png: &[Vec<u8>],
    keypoints: &[Vec<[f32; 2]>],
    graph: &[DrawnPair],
    map: PixelMap,
    dt_secs: f64,
) -> Result<()> {
    let trail = super::episode::TRAIL_FRAMES;
    for (t, png) in frames_png.iter().enumerate() {
        crate::interrupt::check()?;
        rec.set_time_sequence(paths::TIMELINE_FRAME, t as i64);
        rec.set_duration_secs(paths::TIMELINE_SIM_TIME, t as f64 * dt_secs);
        rec.log(
            paths::FRAME,
            &rerun::EncodedImage::from_file_contents(png.clone()),
        )
        .map_err(rr)?;
        let Some(kp) = keypoints.get(t) else { continue };
        let history: Vec<Vec<[f32; 2]>> = keypoints[t.saturating_sub(trail)..=t]
            .iter()
            .map(|f| f.iter().map(|p| map.keypoint(*p)).collect())
            .collect();
        super::perception::log_keypoints(rec, &history, 1.5)?;
        let px: Vec<[f32; 2]> = kp.iter().map(|p| map.keypoint(*p)).collect();
        log_graph_overlay(rec, paths::INFERRED_OVERLAY, graph, &px)?;
    }
    Ok(())
}

/// Draws `graph` between the points `px`: one strip set per kind, coils for springs, width
/// and opacity by confidence, labels with the parameter.
pub fn log_graph_overlay(
    rec: &RecordingStream,
    root: &str,
    graph: &[DrawnPair],
    px: &[[f32; 2]],
) -> Result<()> {
    for kind in [RelationKind::Spring, RelationKind::Rod] {
        let pairs: Vec<&DrawnPair> = graph.iter().filter(|p| p.kind == kind).collect();
        let strips: Vec<Vec<[f32; 2]>> = pairs
            .iter()
            .map(|p| style::relation_polyline(kind, px[p.i], px[p.j], 1.2))
            .collect();
        let colors: Vec<[u8; 4]> = pairs
            .iter()
            .map(|p| {
                let mut c = style::relation_rgba(kind);
                c[3] = (60.0 + 195.0 * p.confidence.clamp(0.0, 1.0)) as u8;
                c
            })
            .collect();
        let radii: Vec<f32> = pairs
            .iter()
            .map(|p| style::relation_width(kind) * (0.3 + 0.4 * p.confidence))
            .collect();
        let labels: Vec<String> = pairs.iter().map(|p| pair_label(p)).collect();
        rec.log(
            format!("{root}/{kind}"),
            &rerun::LineStrips2D::new(strips)
                .with_colors(colors)
                .with_radii(radii)
                .with_labels(labels),
        )
        .map_err(rr)?;
    }
    Ok(())
}

fn pair_label(p: &DrawnPair) -> String {
    let param = match (p.kind, p.param_world) {
        (RelationKind::Spring, Some(v)) => format!(" rest {v:.0}"),
        (RelationKind::Rod, Some(v)) => format!(" length {v:.0}"),
        _ => String::new(),
    };
    format!(
        "{}-{} {}{param} ({:.0}%)",
        p.i,
        p.j,
        p.kind,
        100.0 * p.confidence
    )
}

/// Logs a graph view of `graph` at `path`: one node per keypoint at `positions` (pixels),
/// one small node per relation joined to its two keypoints (Rerun's graph edges carry no
/// colour or label, so the relation nodes do).
pub fn log_graph_view(
    rec: &RecordingStream,
    path: &str,
    graph: &[DrawnPair],
    positions: &[[f32; 2]],
) -> Result<()> {
    let n = positions.len();
    let mut ids: Vec<String> = (0..n).map(|k| format!("kp {k}")).collect();
    let mut pos = positions.to_vec();
    let mut colors: Vec<[u8; 4]> = (0..n).map(style::keypoint_rgba).collect();
    let mut labels = ids.clone();
    let mut radii = vec![6.0f32; n];
    let mut edges = Vec::new();
    for p in graph.iter().filter(|p| p.kind != RelationKind::None) {
        let id = format!("{} {}-{}", p.kind, p.i, p.j);
        let (a, b) = (positions[p.i], positions[p.j]);
        pos.push([(a[0] + b[0]) / 2.0, (a[1] + b[1]) / 2.0]);
        let mut c = style::relation_rgba(p.kind);
        c[3] = (60.0 + 195.0 * p.confidence.clamp(0.0, 1.0)) as u8;
        colors.push(c);
        labels.push(pair_label(p));
        radii.push(3.0);
        edges.push((ids[p.i].clone(), id.clone()));
        edges.push((id.clone(), ids[p.j].clone()));
        ids.push(id);
    }
    rec.log_static(
        path,
        &rerun::GraphNodes::new(ids)
            .with_positions(pos)
            .with_colors(colors)
            .with_labels(labels)
            .with_radii(radii),
    )
    .map_err(rr)?;
    rec.log_static(path, &rerun::GraphEdges::new(edges).with_undirected_edges())
        .map_err(rr)
}

/// Logs one branch: predicted and true trajectories over the frames, the 1-sigma ellipse of
/// each prediction, and per-keypoint errors (MSE in normalised units) as time series.
pub fn log_branch(
    rec: &RecordingStream,
    branch: &Branch,
    map: PixelMap,
    dt_secs: f64,
) -> Result<()> {
    let root = format!("{}/{}", paths::ROLLOUT, branch.name);
    let n = branch.means.first().map_or(0, Vec::len);
    for k in 0..n {
        rec.log_static(
            paths::rollout_error(branch.name, k),
            &rerun::SeriesLines::new()
                .with_colors([style::keypoint_rgba(k)])
                .with_names([format!("{} kp {k}", branch.name)]),
        )
        .map_err(rr)?;
    }
    for (s, means) in branch.means.iter().enumerate() {
        let t = branch.first_frame + s;
        rec.set_time_sequence(paths::TIMELINE_FRAME, t as i64);
        rec.set_duration_secs(paths::TIMELINE_SIM_TIME, t as f64 * dt_secs);
        let paths_px: Vec<Vec<[f32; 2]>> = (0..n)
            .map(|k| {
                branch.means[..=s]
                    .iter()
                    .map(|m| map.keypoint(m[k]))
                    .collect()
            })
            .collect();
        rec.log(
            format!("{root}/predicted"),
            &rerun::LineStrips2D::new(paths_px)
                .with_colors((0..n).map(style::keypoint_rgba))
                .with_radii(vec![0.5f32; n]),
        )
        .map_err(rr)?;
        let now: Vec<[f32; 2]> = means.iter().map(|p| map.keypoint(*p)).collect();
        rec.log(
            format!("{root}/predicted/now"),
            &rerun::Points2D::new(now.clone())
                .with_colors((0..n).map(style::keypoint_rgba))
                .with_radii(vec![1.8f32; n])
                .with_labels((0..n).map(|k| format!("{} kp {k}", branch.name))),
        )
        .map_err(rr)?;
        log_graph_overlay(rec, &format!("{root}/graph"), branch.graph, &now)?;
        let ellipses: Vec<Vec<[f32; 2]>> = (0..n)
            .map(|k| ellipse(means[k], branch.cholesky[s][k], map))
            .collect();
        rec.log(
            format!("{root}/uncertainty"),
            &rerun::LineStrips2D::new(ellipses)
                .with_colors((0..n).map(|k| {
                    let mut c = style::keypoint_rgba(k);
                    c[3] = 140;
                    c
                }))
                .with_radii(vec![0.25f32; n]),
        )
        .map_err(rr)?;
        if let Some(truth) = branch.truth {
            if let Some(row) = truth.get(s) {
                let true_px: Vec<Vec<[f32; 2]>> = (0..n)
                    .map(|k| truth[..=s].iter().map(|m| map.keypoint(m[k])).collect())
                    .collect();
                rec.log(
                    format!("{root}/truth"),
                    &rerun::LineStrips2D::new(true_px)
                        .with_colors(vec![[255u8, 255, 255, 200]; n])
                        .with_radii(vec![0.35f32; n]),
                )
                .map_err(rr)?;
                let mut total = 0.0;
                for k in 0..n {
                    let e = ((means[k][0] - row[k][0]).powi(2) + (means[k][1] - row[k][1]).powi(2))
                        as f64
                        / 2.0;
                    total += e;
                    rec.log(
                        paths::rollout_error(branch.name, k),
                        &rerun::Scalars::single(e),
                    )
                    .map_err(rr)?;
                }
                rec.log(
                    paths::rollout_error_mean(branch.name),
                    &rerun::Scalars::single(total / n.max(1) as f64),
                )
                .map_err(rr)?;
            }
        }
    }
    Ok(())
}

/// The 1-sigma ellipse of a prediction in pixels (32 points, closed).
fn ellipse(mean: [f32; 2], chol: [f32; 3], map: PixelMap) -> Vec<[f32; 2]> {
    let s = ACCELERATION_SCALE as f32;
    let (l11, l22, l21) = (chol[0].exp() / s, chol[1].exp() / s, chol[2] / s);
    (0..=32)
        .map(|i| {
            let a = i as f32 / 32.0 * std::f32::consts::TAU;
            let (c, sn) = (a.cos(), a.sin());
            map.keypoint([mean[0] + l11 * c, mean[1] + l21 * c + l22 * sn])
        })
        .collect()
}

/// Logs the probability of each relation name per pair (`plots/edge_probability/I-J/NAME`)
/// at frame `t`: the posterior from the observed frames up to `t`.
pub fn log_edge_probabilities(
    rec: &RecordingStream,
    t: usize,
    nodes: usize,
    probs: &[Vec<(RelationKind, f32)>],
) -> Result<()> {
    rec.set_time_sequence(paths::TIMELINE_FRAME, t as i64);
    for ((i, j), row) in relation::pairs(nodes).zip(probs) {
        for (kind, q) in row {
            rec.log(
                paths::edge_probability(i, j, *kind),
                &rerun::Scalars::single(*q as f64),
            )
            .map_err(rr)?;
        }
    }
    Ok(())
}

/// Static series styles of the edge probabilities (relation colours).
pub fn log_edge_probability_styles(rec: &RecordingStream, nodes: usize) -> Result<()> {
    for (i, j) in relation::pairs(nodes) {
        for kind in RelationKind::ALL {
            rec.log_static(
                paths::edge_probability(i, j, kind),
                &rerun::SeriesLines::new()
                    .with_colors([style::relation_rgba(kind)])
                    .with_names([format!("{i}-{j} {kind}")]),
            )
            .map_err(rr)?;
        }
    }
    Ok(())
}

/// Marks the phases of the timeline: observed window, history, rollout.
pub fn log_phases(
    rec: &RecordingStream,
    observed: std::ops::Range<usize>,
    history: std::ops::Range<usize>,
    rollout: std::ops::Range<usize>,
) -> Result<()> {
    for (start, text) in [
        (
            observed.start,
            format!(
                "**observed** frames {}..{}: the graph is inferred from these",
                observed.start, observed.end
            ),
        ),
        (
            history.start,
            format!(
                "**history** frames {}..{}: the dynamics' input",
                history.start, history.end
            ),
        ),
        (
            rollout.start,
            format!(
                "**rollout** frames {}..{}: predicted",
                rollout.start, rollout.end
            ),
        ),
    ] {
        rec.set_time_sequence(paths::TIMELINE_FRAME, start as i64);
        rec.log(paths::INFO_PHASE, &rerun::TextDocument::from_markdown(text))
            .map_err(rr)?;
    }
    Ok(())
}

/// Pixel positions of world points (simulated truth).
pub fn world_pixels(view: View, pts: &[[f64; 2]]) -> Vec<[f32; 2]> {
    pts.iter().map(|p| image_point(view, *p)).collect()
}
