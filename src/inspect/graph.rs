//! The inferred graph in the user's terms: per keypoint pair, the probability of each named
//! relation (none, spring, rod), the most likely one, and the edge parameter as a length in
//! world units.

use serde::Serialize;

use crate::data::relation::{self, RelationKind};
use crate::error::{Error, Result};
use crate::model::discovery::InferredGraph;
use crate::model::tracks::Track;
use crate::stats::ParamCalibration;

/// One unordered keypoint pair of an inferred (or edited) graph, named.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct NamedPair {
    /// The pair's larger keypoint index.
    pub i: usize,
    /// The pair's smaller keypoint index (`j < i`).
    pub j: usize,
    /// Probability per relation name.
    pub probabilities: Vec<(RelationKind, f32)>,
    /// The relation of the pair's most likely learned type (or the one an edit set).
    pub relation: RelationKind,
    /// The model's edge parameter.
    pub param: f32,
    /// The parameter in world units (rest length of a spring, length of a rod), through the
    /// calibration fitted on the training data; None (left out of JSON) for "none" or without a
    /// calibration.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub param_world: Option<f64>,
}

impl NamedPair {
    /// The probability of the chosen relation (1 where it was set by an edit).
    pub fn confidence(&self) -> f32 {
        self.probabilities
            .iter()
            .find(|(k, _)| *k == self.relation)
            .map_or(1.0, |(_, q)| *q)
    }
}

/// The named pairs of `graph` over `nodes` keypoints: learned type `k` is `names[k]`, lengths
/// through `calibration`.
pub fn named_pairs(
    graph: &InferredGraph,
    names: &[RelationKind],
    calibration: &[ParamCalibration],
    nodes: usize,
) -> Vec<NamedPair> {
    relation::pairs(nodes)
        .enumerate()
        .map(|(p, (i, j))| {
            let mut probabilities: Vec<(RelationKind, f32)> = RelationKind::ALL
                .iter()
                .map(|&kind| {
                    let sum = names
                        .iter()
                        .zip(&graph.probs[p])
                        .filter(|(n, _)| **n == kind)
                        .map(|(_, q)| *q)
                        .sum();
                    (kind, sum)
                })
                .collect();
            probabilities.retain(|(k, q)| *q > 0.0 || names.contains(k));
            let relation = names[graph.types[p]];
            let param_world = calibration
                .iter()
                .find(|c| c.kind == relation)
                .map(|c| c.to_world(graph.params[p] as f64));
            NamedPair {
                i,
                j,
                probabilities,
                relation,
                param: graph.params[p],
                param_world,
            }
        })
        .collect()
}

/// A keypoint track must move at least this much (normalised units, largest displacement of
/// any keypoint over the window) for relations to be inferable.
pub const MIN_MOTION: f64 = 0.005;

/// Checks that the keypoints of `frames` of `track` move (`what` names them in the error).
pub fn check_motion(track: &Track, frames: std::ops::Range<usize>, what: &str) -> Result<()> {
    let window = &track.keypoints[frames];
    let Some(first) = window.first() else {
        return Err(Error::invalid(format!("{what}: no frames")));
    };
    let motion = window
        .iter()
        .flat_map(|f| {
            f.iter()
                .zip(first)
                .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)).sqrt() as f64)
        })
        .fold(0.0, f64::max);
    if motion < MIN_MOTION {
        return Err(Error::invalid(format!(
            "no detectable motion in {what}: keypoints move at most {motion:.4} (normalised units; at least {MIN_MOTION} is needed to infer relations)"
        )));
    }
    Ok(())
}
