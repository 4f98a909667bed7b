//! Logs an inferred graph and its rollouts: the frames with keypoints and the inferred graph
//! drawn over them, graph views of the inferred (and true) graph, predicted and true future
//! trajectories with the predicted uncertainty, per-keypoint errors, and the edge-type
//! probabilities as the observation grows. Entity paths: [`super::paths`].

use rerun::RecordingStream;

use super::episode::image_point;
use super::graph::DrawnPair;
use super::paths;
use super::style;
use crate::data::relation::{self, RelationKind};
use crate::error::{Error, Result};
use crate::model::perception::PixelMap;
use crate::model::tracks::Track;
use crate::sim::render::View;

fn rr(e: rerun::RecordingStreamError) -> Error {
    Error::invalid(format!("cannot log to the recording: {e}"))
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
    /// `[step][node]` covariance of the futures drawn from the model up to that step
    /// (normalised units squared): the 1-sigma ellipses.
    pub spread: &'a [Vec<[f32; 3]>],
    /// `[step][node]` true positions of the nodes (normalised), where known.
    pub truth: Option<&'a [Vec<[f32; 2]>]>,
}

/// Logs the frames (encoded PNGs) with the track's keypoints (those it lost drawn faint) and
/// the inferred graph over them. The
/// keypoints and the graph are drawn until frame `until` (the first predicted frame) and
/// cleared there, so that from then on each branch's view shows its own prediction alone.
pub fn log_observation(
    rec: &RecordingStream,
    frames_png: &[Vec<u8>],
    track: &Track,
    graph: &[DrawnPair],
    map: PixelMap,
    dt_secs: f64,
    until: usize,
) -> Result<()> {
    let trail = super::episode::TRAIL_FRAMES;
    let keypoints = &track.keypoints;
    for (t, png) in frames_png.iter().enumerate() {
        crate::interrupt::check()?;
        rec.set_time_sequence(paths::TIMELINE_FRAME, t as i64);
        rec.set_duration_secs(paths::TIMELINE_SIM_TIME, t as f64 * dt_secs);
        rec.log(
            paths::FRAME,
            &rerun::EncodedImage::from_file_contents(png.clone()),
        )
        .map_err(rr)?;
        if t == until {
            for path in [
                paths::KEYPOINTS,
                paths::KEYPOINT_TRAILS,
                paths::INFERRED_OVERLAY,
            ] {
                rec.log(path, &rerun::Clear::recursive()).map_err(rr)?;
            }
        }
        if t >= until {
            continue;
        }
        let Some(kp) = keypoints.get(t) else { continue };
        let history: Vec<Vec<[f32; 2]>> = keypoints[t.saturating_sub(trail)..=t]
            .iter()
            .map(|f| f.iter().map(|p| map.keypoint(*p)).collect())
            .collect();
        let lost_now = track.lost.get(t).map_or(&[][..], Vec::as_slice);
        super::perception::log_keypoints(rec, &history, lost_now, &[], 1.5)?;
        let px: Vec<[f32; 2]> = kp.iter().map(|p| map.keypoint(*p)).collect();
        super::graph::log_graph_overlay(rec, paths::INFERRED_OVERLAY, graph, &px)?;
    }
    Ok(())
}

/// Logs one branch: predicted and true trajectories over the frames, the 1-sigma ellipse of
/// each prediction, the per-keypoint errors (MSE in normalised units) and, given the factual
/// branch's predicted means `factual`, the divergence from it, as time series in the branch's
/// colour `color`.
pub fn log_branch(
    rec: &RecordingStream,
    branch: &Branch,
    factual: Option<&[Vec<[f32; 2]>]>,
    color: [u8; 4],
    map: PixelMap,
    dt_secs: f64,
) -> Result<()> {
    let root = paths::rollout_branch(branch.name);
    let n = branch.means.first().map_or(0, Vec::len);
    for k in 0..n {
        for path in [
            paths::rollout_error(branch.name, k),
            paths::keypoint_divergence(branch.name, k),
        ] {
            rec.log_static(
                path,
                &rerun::SeriesLines::new()
                    .with_colors([style::keypoint_rgba(k)])
                    .with_names([format!("{} kp {k}", branch.name)]),
            )
            .map_err(rr)?;
        }
    }
    for path in [
        paths::rollout_error_mean(branch.name),
        paths::divergence(branch.name),
    ] {
        rec.log_static(
            path,
            &rerun::SeriesLines::new()
                .with_colors([color])
                .with_names([branch.name])
                .with_widths([2.0f32]),
        )
        .map_err(rr)?;
    }
    let ids: Vec<String> = (0..n).map(|k| k.to_string()).collect();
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
                .with_radii(vec![0.6f32; n]),
        )
        .map_err(rr)?;
        let now: Vec<[f32; 2]> = means.iter().map(|p| map.keypoint(*p)).collect();
        rec.log(
            format!("{root}/predicted/now"),
            &rerun::Points2D::new(now.clone())
                .with_colors((0..n).map(style::keypoint_rgba))
                .with_radii(vec![1.8f32; n])
                .with_labels(ids.clone()),
        )
        .map_err(rr)?;
        super::graph::log_graph_overlay(rec, &format!("{root}/graph"), branch.graph, &now)?;
        let ellipses: Vec<Vec<[f32; 2]>> = (0..n)
            .map(|k| ellipse(means[k], branch.spread[s][k], map))
            .collect();
        rec.log(
            format!("{root}/uncertainty"),
            &rerun::LineStrips2D::new(ellipses)
                .with_colors((0..n).map(|k| {
                    let mut c = style::keypoint_rgba(k);
                    c[3] = 170;
                    c
                }))
                .with_radii(vec![0.35f32; n]),
        )
        .map_err(rr)?;
        if let Some(reference) = factual.and_then(|f| f.get(s)) {
            let mut total = 0.0;
            for k in 0..n {
                let d = ((means[k][0] - reference[k][0]) as f64)
                    .hypot((means[k][1] - reference[k][1]) as f64);
                total += d;
                rec.log(
                    paths::keypoint_divergence(branch.name, k),
                    &rerun::Scalars::single(d),
                )
                .map_err(rr)?;
            }
            rec.log(
                paths::divergence(branch.name),
                &rerun::Scalars::single(total / n.max(1) as f64),
            )
            .map_err(rr)?;
        }
        if let Some(truth) = branch.truth {
            if let Some(row) = truth.get(s) {
                let true_px: Vec<Vec<[f32; 2]>> = (0..n)
                    .map(|k| truth[..=s].iter().map(|m| map.keypoint(m[k])).collect())
                    .collect();
                rec.log(
                    format!("{root}/truth"),
                    &rerun::LineStrips2D::new(true_px)
                        .with_colors(vec![style::TRUTH_RGBA; n])
                        .with_radii(vec![0.3f32; n]),
                )
                .map_err(rr)?;
                rec.log(
                    format!("{root}/truth/now"),
                    &rerun::Points2D::new(row.iter().map(|p| map.keypoint(*p)))
                        .with_colors(vec![style::TRUTH_RGBA; n])
                        .with_radii(vec![0.9f32; n]),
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

/// The 1-sigma ellipse of covariance `cov` around `mean`, in pixels (32 points, closed).
fn ellipse(mean: [f32; 2], cov: [f32; 3], map: PixelMap) -> Vec<[f32; 2]> {
    let cov = cov.map(f64::from);
    let a = cov[0].max(0.0).sqrt();
    let b = if a > 0.0 { cov[1] / a } else { 0.0 };
    let d = (cov[2] - b * b).max(0.0).sqrt();
    (0..=32)
        .map(|i| {
            let t = i as f64 / 32.0 * std::f64::consts::TAU;
            let (c, sn) = (t.cos(), t.sin());
            map.keypoint([mean[0] + (a * c) as f32, mean[1] + (b * c + d * sn) as f32])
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

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_ellipse_reaches_one_standard_deviation() {
        let map = PixelMap {
            width: 100,
            height: 100,
            map_size: 16,
            image_to_keypoint: None,
        };
        let e = ellipse([0.0, 0.0], [0.04, 0.0, 0.01], map);
        let centre = map.keypoint([0.0, 0.0]);
        let right = map.keypoint([0.2, 0.0]);
        assert!((e[0][0] - right[0]).abs() < 1e-3 && (e[0][1] - centre[1]).abs() < 1e-3);
        let top = map.keypoint([0.0, 0.1]);
        assert!((e[8][1] - top[1]).abs() < 1e-3, "{:?} vs {top:?}", e[8]);
    }
}
