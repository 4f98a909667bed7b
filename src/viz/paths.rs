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
