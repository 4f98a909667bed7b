//! The Rerun entity tree and timelines of every vcdn recording, written down once.
//!
//! ```text
//! /world                         2D scene in image pixels (origin top-left, y down)
//! /world/frame                   the video frame (EncodedImage / Image)
//! /world/frame/balls             ground-truth ball positions (Points2D, ball colours, labels)
//! /world/frame/relations/spring  true springs drawn as coils (LineStrips2D, label = rest length)
//! /world/frame/relations/rod     true rods drawn as thick bars (LineStrips2D, label = length)
//! /world/frame/trails            recent motion of each ball (LineStrips2D)
//! /graph/true                    the true relation graph (GraphNodes + GraphEdges)
//! /plots/speed/ball_B            speed of ball B in world units per second (Scalars)
//! /info/relations                the relation table with parameters (TextDocument, static)
//! /info/episode                  where the episode came from (TextDocument, static)
//!
//! /world/frame/keypoints         detected keypoints (Points2D, one stable colour per keypoint)
//! /world/frame/keypoint_trails   recent keypoint motion (LineStrips2D)
//! /world/heatmaps                the keypoint heatmaps, coloured per keypoint (Image)
//! /reconstruction                the Transporter's reconstruction of the frame from frame 0 (Image)
//!
//! /world/frame/inferred/{spring,rod}   the inferred graph over the keypoints (LineStrips2D;
//!                                      opacity and width = confidence; details in labels
//!                                      that are hidden in views, shown on selection)
//!                                      (keypoints and the inferred graph end where the
//!                                      prediction starts: from there each view shows its branch)
//! /graph/inferred, /graph/true   both graphs over keypoint ids, on the same circle layout
//! /world/rollout/BRANCH/predicted      predicted keypoint trajectories (LineStrips2D) and
//!                                      `/now` the current prediction (Points2D)
//! /world/rollout/BRANCH/uncertainty    1-sigma ellipses of 64 futures drawn from the model
//!                                      (each step's noise fed back through the dynamics)
//! /world/rollout/BRANCH/truth          the true future trajectories (and `/now`)
//! /world/rollout/BRANCH/graph/{spring,rod}  the graph that drives the branch, over its predictions
//! /plots/error/BRANCH            mean squared error of the rollout against the truth (Scalars)
//! /plots/keypoint_error/BRANCH/kp_K    the same per keypoint
//! /plots/divergence/BRANCH       mean distance of the branch's prediction from the factual one
//! /plots/keypoint_divergence/BRANCH/kp_K  the same per keypoint
//! /plots/edge_probability/I-J/NAME     posterior of each relation as the observation grows
//! /info/phase                    observed window / history / rollout (TextDocument)
//! /info/legend                   what each colour and line style means (TextDocument, static)
//! /info/graph                    the inferred graph as a table: kind, parameter, confidence
//! /info/branches                 the branches: edits, errors, divergence (re-sent per branch)
//!                                (BRANCH: `factual`, `counterfactual`, `baseline`, `branch_N`)
//!
//! /train/loss                    training loss per step (Scalars; timeline `step`)
//! /train/valid_loss              validation loss (Scalars)
//! /train/sample/{source,target,reconstruction,heatmaps}  a fixed validation pair (Image)
//! ```
//!
//! Timelines: `frame` (sequence, the frame index) and `sim_time` (duration, `frame * dt`).

/// Sequence timeline: the frame index.
pub const TIMELINE_FRAME: &str = "frame";
/// Duration timeline: simulated seconds, `frame * dt`.
pub const TIMELINE_SIM_TIME: &str = "sim_time";
/// Sequence timeline of training runs: the optimiser step.
pub const TIMELINE_STEP: &str = "step";

/// Root of the 2D image-space scene.
pub const WORLD: &str = "world";
/// The video frame.
pub const FRAME: &str = "world/frame";
/// Ground-truth ball positions over the frame.
pub const BALLS: &str = "world/frame/balls";
/// True springs over the frame.
pub const RELATIONS_SPRING: &str = "world/frame/relations/spring";
/// True rods over the frame.
pub const RELATIONS_ROD: &str = "world/frame/relations/rod";
/// Motion trails of the balls.
pub const TRAILS: &str = "world/frame/trails";
/// The true relation graph.
pub const GRAPH_TRUE: &str = "graph/true";
/// Root of the time series.
pub const PLOTS: &str = "plots";
/// Root of the per-ball speed series.
pub const SPEED: &str = "plots/speed";
/// The relation table.
pub const INFO_RELATIONS: &str = "info/relations";
/// Episode provenance.
pub const INFO_EPISODE: &str = "info/episode";

/// Detected keypoints over the frame.
pub const KEYPOINTS: &str = "world/frame/keypoints";
/// Motion trails of the keypoints.
pub const KEYPOINT_TRAILS: &str = "world/frame/keypoint_trails";
/// Keypoint heatmaps (an image of the same size as the frame, beside it).
pub const HEATMAPS: &str = "world/heatmaps";
/// Reconstruction of the frame from frame 0 through the keypoints.
pub const RECONSTRUCTION: &str = "reconstruction";
/// Training loss.
pub const TRAIN_LOSS: &str = "train/loss";
/// Validation loss.
pub const VALID_LOSS: &str = "train/valid_loss";
/// Root of the fixed validation pair's images.
pub const TRAIN_SAMPLE: &str = "train/sample";
/// Validation negative log-likelihood of the dynamics (`step` timeline).
pub const VALID_NLL: &str = "train/valid_nll";
/// Validation edge accuracy of the inferred graph (`step` timeline).
pub const VALID_EDGE_ACCURACY: &str = "train/valid_edge_accuracy";

/// Entity of ball `b`'s speed series.
pub fn speed(b: usize) -> String {
    format!("{SPEED}/ball_{b}")
}

/// The inferred graph over the frame.
pub const INFERRED_OVERLAY: &str = "world/frame/inferred";
/// The inferred graph as a graph view.
pub const GRAPH_INFERRED: &str = "graph/inferred";
/// Root of the rollout branches (inside the 2D scene).
pub const ROLLOUT: &str = "world/rollout";
/// Which phase of the timeline a frame belongs to.
pub const INFO_PHASE: &str = "info/phase";

/// Root of rollout branch `branch`.
pub fn rollout_branch(branch: &str) -> String {
    format!("{ROLLOUT}/{branch}")
}

/// Root of the branches' mean errors against the truth.
pub const ERROR: &str = "plots/error";
/// Root of the branches' mean divergence from the factual prediction.
pub const DIVERGENCE: &str = "plots/divergence";
/// Root of the edge probabilities.
pub const EDGE_PROBABILITY: &str = "plots/edge_probability";
/// The legend of colours and line styles.
pub const INFO_LEGEND: &str = "info/legend";
/// The inferred graph as a table.
pub const INFO_GRAPH: &str = "info/graph";
/// The branches as a table.
pub const INFO_BRANCHES: &str = "info/branches";

/// Squared error of keypoint `k` in rollout branch `branch`.
pub fn rollout_error(branch: &str, k: usize) -> String {
    format!("{PLOTS}/keypoint_error/{branch}/kp_{k}")
}

/// Mean squared error over keypoints in rollout branch `branch`.
pub fn rollout_error_mean(branch: &str) -> String {
    format!("{ERROR}/{branch}")
}

/// Distance of keypoint `k`'s prediction in branch `branch` from the factual prediction.
pub fn keypoint_divergence(branch: &str, k: usize) -> String {
    format!("{PLOTS}/keypoint_divergence/{branch}/kp_{k}")
}

/// Mean over keypoints of [`keypoint_divergence`].
pub fn divergence(branch: &str) -> String {
    format!("{DIVERGENCE}/{branch}")
}

/// Posterior probability of relation `kind` for the pair `i-j`.
pub fn edge_probability(i: usize, j: usize, kind: crate::data::relation::RelationKind) -> String {
    format!("{EDGE_PROBABILITY}/{i}-{j}/{kind}")
}
