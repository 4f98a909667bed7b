//! Graphs drawn two ways: over the frame (coils and bars between keypoints, see
//! [`log_graph_overlay`]) and as Rerun graph views on a fixed circle layout shared by the
//! inferred and the true graph ([`log_graph_view`]).

use rerun::RecordingStream;

use super::style;
use crate::data::relation::{self, RelationKind};
use crate::error::{Error, Result};
use crate::inspect::Inspection;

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

/// Draws `graph` between the points `px`: one strip set per kind, coils for springs, width
/// and opacity by confidence. The details (pair, kind, parameter, confidence) are labels
/// that views do not draw (they would cover the balls); selecting a relation shows them.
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
            .map(|p| style::with_confidence(style::relation_rgba(kind), p.confidence))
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
                .with_labels(labels)
                .with_show_labels(false),
        )
        .map_err(rr)?;
    }
    Ok(())
}

/// The full description of a pair: `4-1 spring rest 44 (97%)`.
pub fn pair_label(p: &DrawnPair) -> String {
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

/// Radius (graph-view units) of the circle up to six keypoints of a graph view sit on: with
/// the viewer's fixed-size labels (about 12 units high), nodes this far apart keep their
/// labels clear of each other at the default pane size. More keypoints get a wider circle.
pub const GRAPH_RADIUS: f32 = 150.0;

/// Beyond this many relations a graph view joins keypoints directly, without a labelled
/// node per relation (a cloth's 45 springs would cover the view with labels).
pub const MAX_RELATION_NODES: usize = 10;

/// Radius of the circle of `n` keypoints.
pub fn graph_radius(n: usize) -> f32 {
    GRAPH_RADIUS * (n as f32 / 6.0).max(1.0)
}

/// Graph-view positions of `n` keypoints: evenly on a circle, keypoint 0 at the top and the
/// others clockwise, the same in every graph view so that graphs can be compared by eye.
pub fn graph_layout(n: usize) -> Vec<[f32; 2]> {
    let r = graph_radius(n);
    (0..n)
        .map(|k| {
            let a = std::f32::consts::TAU * k as f32 / n.max(1) as f32;
            [r * a.sin(), -r * a.cos()]
        })
        .collect()
}

/// Half the width and height (graph-view units) of the box a relation node's label takes,
/// with room to spare: "spring 100%" at the viewer's label size.
const LABEL_HALF: [f32; 2] = [42.0, 14.0];

/// Where a relation node goes on the chord between its keypoints `a` and `b`: the midpoint,
/// or the point nearest to it along the chord whose label box clears those of the nodes
/// already placed (crossing chords meet near their midpoints); failing that, the point
/// with the most clearance.
fn relation_node_position(a: [f32; 2], b: [f32; 2], placed: &[[f32; 2]]) -> [f32; 2] {
    let at = |f: f32| [a[0] + f * (b[0] - a[0]), a[1] + f * (b[1] - a[1])];
    // Clearance in label boxes: at least 1 along one axis means the boxes do not overlap.
    let clearance = |p: [f32; 2]| {
        placed
            .iter()
            .map(|q| {
                ((p[0] - q[0]).abs() / (2.0 * LABEL_HALF[0]))
                    .max((p[1] - q[1]).abs() / (2.0 * LABEL_HALF[1]))
            })
            .fold(f32::INFINITY, f32::min)
    };
    let candidates = [0.5f32, 0.42, 0.58, 0.34, 0.66, 0.26, 0.74];
    candidates
        .into_iter()
        .map(at)
        .find(|p| clearance(*p) >= 1.0)
        .unwrap_or_else(|| {
            candidates
                .into_iter()
                .map(at)
                .max_by(|p, q| clearance(*p).total_cmp(&clearance(*q)))
                .expect("candidates")
        })
}

/// Logs a graph view of `graph` at `path`: one node per keypoint (or ball) on
/// [`graph_layout`], labelled by its id and coloured by `node_colors`, and one small node per relation joined to its two
/// keypoints (Rerun's graph edges carry no colour or label, so the relation nodes do),
/// coloured by kind, sized and made opaque by confidence, labelled with the kind and, with
/// `confidence`, the probability. Past [`MAX_RELATION_NODES`] relations, edges join the
/// keypoints directly (the table holds the details).
pub fn log_graph_view(
    rec: &RecordingStream,
    path: &str,
    graph: &[DrawnPair],
    node_colors: &[[u8; 4]],
    confidence: bool,
) -> Result<()> {
    let n = node_colors.len();
    let layout = graph_layout(n);
    let mut ids: Vec<String> = (0..n).map(|k| format!("node {k}")).collect();
    let mut pos = layout.clone();
    let mut colors: Vec<[u8; 4]> = node_colors.to_vec();
    let mut labels: Vec<String> = (0..n).map(|k| k.to_string()).collect();
    let mut radii = vec![9.0f32; n];
    let mut edges = Vec::new();
    // Keypoint labels are smaller than relation labels; counting them as relation-sized
    // keeps relation labels off them too.
    let mut placed: Vec<[f32; 2]> = layout.clone();
    let related: Vec<&DrawnPair> = graph
        .iter()
        .filter(|p| p.kind != RelationKind::None)
        .collect();
    let dense = related.len() > MAX_RELATION_NODES;
    for p in related {
        if dense {
            edges.push((ids[p.i].clone(), ids[p.j].clone()));
            continue;
        }
        let id = format!("{} {}-{}", p.kind, p.i, p.j);
        let at = relation_node_position(layout[p.i], layout[p.j], &placed);
        placed.push(at);
        pos.push(at);
        colors.push(style::with_confidence(
            style::relation_rgba(p.kind),
            p.confidence,
        ));
        labels.push(if confidence {
            format!("{} {:.0}%", p.kind, 100.0 * p.confidence)
        } else {
            p.kind.to_string()
        });
        radii.push(3.0 + 4.0 * p.confidence.clamp(0.0, 1.0));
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

/// The true graph over the keypoints (through the keypoint-to-ball matching), where the
/// source has one.
pub fn true_pairs(ins: &Inspection) -> Option<Vec<DrawnPair>> {
    let truth = ins.track.truth.as_ref()?;
    // Cloth tracks carry no true graph (only their own future).
    if truth.pairs.iter().all(Option::is_none) {
        return None;
    }
    Some(
        relation::pairs(ins.nodes())
            .filter_map(|(i, j)| {
                truth.pairs[relation::pair_index(i, j)].map(|(kind, param)| DrawnPair {
                    i,
                    j,
                    kind,
                    confidence: 1.0,
                    param_world: Some(param),
                })
            })
            .collect(),
    )
}
