//! Logs the ground truth of an episode: frames, balls, the true graph (as an overlay and as
//! a graph), motion trails, speeds and the relation table. Entity paths: [`super::paths`].

use rerun::RecordingStream;

use super::graph::DrawnPair;
use super::paths;
use super::style;
use crate::data::episode::Episode;
use crate::data::relation::RelationKind;
use crate::error::{Error, Result};
use crate::sim::render::View;

/// How many past frames a motion trail shows.
pub const TRAIL_FRAMES: usize = 25;

fn rr(e: rerun::RecordingStreamError) -> Error {
    Error::invalid(format!("cannot log to the recording: {e}"))
}

/// Image-space point for a Rerun 2D view: Rerun puts pixel `(c, r)`'s centre at
/// `(c + 0.5, r + 0.5)`, the renderer at `(c, r)`.
pub fn image_point(view: View, p: [f64; 2]) -> [f32; 2] {
    let [c, r] = view.pixel_from_world(p);
    [c as f32 + 0.5, r as f32 + 0.5]
}

/// Logs `episode` over its `frames` (encoded PNG/JPEG bytes, one per frame, or empty to log
/// the truth alone); `view` maps world units to the frames' pixels.
pub fn log_episode(
    rec: &RecordingStream,
    episode: &Episode,
    frames: &[Vec<u8>],
    view: View,
) -> Result<()> {
    log_static(rec, episode)?;
    let n = episode.num_balls();
    let radius_px = (episode.radius * view.scale()) as f32;
    for t in 0..episode.num_frames() {
        rec.set_time_sequence(paths::TIMELINE_FRAME, t as i64);
        rec.set_duration_secs(paths::TIMELINE_SIM_TIME, t as f64 * episode.dt_secs);
        if let Some(bytes) = frames.get(t) {
            rec.log(
                paths::FRAME,
                &rerun::EncodedImage::from_file_contents(bytes.clone()),
            )
            .map_err(rr)?;
        }
        let pts: Vec<[f32; 2]> = (0..n)
            .map(|b| image_point(view, episode.position(t, b)))
            .collect();
        rec.log(
            paths::BALLS,
            &rerun::Points2D::new(pts.clone())
                .with_colors((0..n).map(style::ball_rgba))
                .with_radii(vec![radius_px * 0.35; n])
                .with_labels((0..n).map(|b| b.to_string())),
        )
        .map_err(rr)?;
        for (kind, path) in [
            (RelationKind::Spring, paths::RELATIONS_SPRING),
            (RelationKind::Rod, paths::RELATIONS_ROD),
        ] {
            let rels: Vec<_> = episode
                .relations
                .iter()
                .filter(|r| r.kind == kind)
                .collect();
            if rels.is_empty() {
                continue;
            }
            let strips: Vec<Vec<[f32; 2]>> = rels
                .iter()
                .map(|r| style::relation_polyline(kind, pts[r.i], pts[r.j], radius_px * 0.45))
                .collect();
            rec.log(
                path,
                &rerun::LineStrips2D::new(strips)
                    .with_colors(vec![style::relation_rgba(kind); rels.len()])
                    .with_radii(vec![style::relation_width(kind) * 0.5; rels.len()])
                    .with_labels(
                        rels.iter()
                            .map(|r| format!("{} {}-{} L={:.1}", kind, r.i, r.j, r.param)),
                    )
                    // The parameters are in the relation table; drawn, they cover the balls.
                    .with_show_labels(false),
            )
            .map_err(rr)?;
        }
        let start = t.saturating_sub(TRAIL_FRAMES);
        let trails: Vec<Vec<[f32; 2]>> = (0..n)
            .map(|b| {
                (start..=t)
                    .map(|s| image_point(view, episode.position(s, b)))
                    .collect()
            })
            .collect();
        rec.log(
            paths::TRAILS,
            &rerun::LineStrips2D::new(trails)
                .with_colors((0..n).map(style::ball_rgba))
                .with_radii(vec![0.25f32; n]),
        )
        .map_err(rr)?;
        for b in 0..n {
            let s = episode.states[t][b];
            rec.log(paths::speed(b), &rerun::Scalars::single(s[2].hypot(s[3])))
                .map_err(rr)?;
        }
    }
    Ok(())
}

/// Everything that does not change over time.
fn log_static(rec: &RecordingStream, episode: &Episode) -> Result<()> {
    let n = episode.num_balls();
    for b in 0..n {
        rec.log_static(
            paths::speed(b),
            &rerun::SeriesLines::new()
                .with_colors([style::ball_rgba(b)])
                .with_names([format!("ball {b}")]),
        )
        .map_err(rr)?;
    }
    log_graph(rec, paths::GRAPH_TRUE, episode)?;
    let mut table = String::from("| pair | relation | parameter |\n|---|---|---|\n");
    for r in &episode.relations {
        let param = match r.kind {
            RelationKind::None => "-".to_string(),
            RelationKind::Spring => format!("rest length {:.2}", r.param),
            RelationKind::Rod => format!("length {:.2}", r.param),
        };
        table.push_str(&format!("| {}-{} | {} | {} |\n", r.i, r.j, r.kind, param));
    }
    rec.log_static(
        paths::INFO_RELATIONS,
        &rerun::TextDocument::from_markdown(table),
    )
    .map_err(rr)?;
    rec.log_static(
        paths::INFO_EPISODE,
        &rerun::TextDocument::from_markdown(format!(
            "**{}**\n\n{} balls, {} frames, dt = {} s, radius {}",
            episode.source,
            n,
            episode.num_frames(),
            episode.dt_secs,
            episode.radius
        )),
    )
    .map_err(rr)?;
    Ok(())
}

/// Logs a relation graph as a graph view: one node per ball (in its colour) on the shared
/// circle layout, one small node per relation coloured by kind (see
/// [`super::graph::log_graph_view`]).
pub fn log_graph(rec: &RecordingStream, path: &str, episode: &Episode) -> Result<()> {
    let pairs: Vec<DrawnPair> = episode
        .relations
        .iter()
        .map(|r| DrawnPair {
            i: r.i.max(r.j),
            j: r.i.min(r.j),
            kind: r.kind,
            confidence: 1.0,
            param_world: Some(r.param),
        })
        .collect();
    let colors: Vec<[u8; 4]> = (0..episode.num_balls()).map(style::ball_rgba).collect();
    super::graph::log_graph_view(rec, path, &pairs, &colors, false)
}
