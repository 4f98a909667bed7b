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
//! ```
//!
//! Timelines: `frame` (sequence, the frame index) and `sim_time` (duration, `frame * dt`).

/// Sequence timeline: the frame index.
pub const TIMELINE_FRAME: &str = "frame";
/// Duration timeline: simulated seconds, `frame * dt`.
pub const TIMELINE_SIM_TIME: &str = "sim_time";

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

/// Entity of ball `b`'s speed series.
pub fn speed(b: usize) -> String {
    format!("{SPEED}/ball_{b}")
}
