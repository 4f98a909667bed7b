//! An inspected episode in Rerun: what [`crate::inspect::Inspection`] found (frames,
//! keypoints, the inferred graph, the true graph, the belief as frames arrive) and each of its
//! branches (predicted versus true futures).

use rerun::RecordingStream;

use super::rollout::{self as vr, DrawnPair};
use super::{episode, paths};
use crate::data::relation::RelationKind;
use crate::error::Result;
use crate::inspect::graph::NamedPair;
use crate::inspect::{Branch, Inspection};
use crate::io::encode_png;

impl From<&NamedPair> for DrawnPair {
    fn from(p: &NamedPair) -> Self {
        DrawnPair {
            i: p.i,
            j: p.j,
            kind: p.relation,
            confidence: p.confidence(),
            param_world: p.param_world,
        }
    }
}

/// Named pairs to draw.
pub fn drawn(pairs: &[NamedPair]) -> Vec<DrawnPair> {
    pairs.iter().map(DrawnPair::from).collect()
}

/// Points of the belief timeline: 40 when graphs come straight from the inference module,
/// 10 when each is refined (a refinement costs about 0.2 s, the inference module 10 ms).
fn belief_points(ins: &Inspection) -> usize {
    if ins.models.causal.model.config.refine.is_some() {
        10
    } else {
        40
    }
}

/// Logs the frames, keypoints, the inferred graph (over the frames and as a graph view), the
/// true graph, the phases of the timeline and the edge probabilities as frames arrive.
pub fn log_observation(rec: &RecordingStream, ins: &Inspection) -> Result<()> {
    let dt = ins.source.dt_secs();
    let pngs: Vec<Vec<u8>> = ins.source.frames.iter().map(encode_png).collect();
    let pairs = drawn(&ins.inferred_pairs());
    vr::log_observation(rec, &pngs, &ins.track.keypoints, &pairs, ins.map, dt)?;
    let first: Vec<[f32; 2]> = ins.track.keypoints[ins.observe.start]
        .iter()
        .map(|p| ins.map.keypoint(*p))
        .collect();
    vr::log_graph_view(rec, paths::GRAPH_INFERRED, &pairs, &first)?;
    if let Some((ep, view)) = ins.source.ball_truth() {
        episode::log_graph(rec, paths::GRAPH_TRUE, ep, view)?;
    }
    vr::log_phases(
        rec,
        ins.observe.clone(),
        ins.history.clone(),
        ins.history.end..ins.history.end + ins.steps,
    )?;
    vr::log_edge_probability_styles(rec, ins.nodes())?;
    let need = ins.models.causal.model.min_observed_frames();
    let stride = (ins.observe.len() / belief_points(ins)).max(1);
    for end in (ins.observe.start + need..=ins.observe.end).step_by(stride) {
        let probs: Vec<Vec<(RelationKind, f32)>> = ins
            .belief_after(end - ins.observe.start)?
            .into_iter()
            .map(|p| p.probabilities)
            .collect();
        vr::log_edge_probabilities(rec, end - 1, ins.nodes(), &probs)?;
    }
    Ok(())
}

/// Logs `branch` of `ins`: its predicted and true trajectories, uncertainty and errors.
pub fn log_branch(rec: &RecordingStream, ins: &Inspection, branch: &Branch) -> Result<()> {
    let graph = drawn(&branch.graph);
    vr::log_branch(
        rec,
        &vr::Branch {
            name: &branch.name,
            graph: &graph,
            first_frame: branch.first_frame,
            means: &branch.rollout.means,
            cholesky: &branch.rollout.cholesky,
            truth: branch.truth.as_deref(),
        },
        ins.map,
        ins.source.dt_secs(),
    )
}
