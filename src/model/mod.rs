//! The three learned modules of V-CDN. This layer sees `data` types and tensors only: it
//! never simulates and never logs.
//!
//! - [`perception`]: Transporter keypoints (feature extractor, keypoint detector, refiner).
//! - [`checkpoint`]: strict loading and atomic saving of weights plus `config.json`.
//! - [`graph`]: the interaction-network block both graph modules are built from.
//! - [`inference`]: keypoint tracks to a posterior over edge types and edge parameters.
//! - `inference_fused`: its forward pass for inference on plain arrays.
//! - [`features`]: the unit scales and per-edge geometry both graph modules see.
//! - [`dynamics`]: history + graph to the next keypoints (Gaussian), rollouts.
//! - [`dynamics_fused`]: the central-force step for inference on plain arrays (one kernel
//!   call per network).
//! - [`discovery`]: inference + dynamics (and the no-inference baseline) as one checkpoint.
//! - [`refine`]: the inferred graph settled pair by pair by the dynamics' likelihood.
//! - [`resample`]: frames resized to the perception's input (its exact triangle filter).
//! - [`tracks`]: keypoint tracks from ground truth or a perception checkpoint (cached).

pub mod checkpoint;
pub mod discovery;
pub mod dynamics;
pub mod dynamics_fused;
pub mod features;
pub mod graph;
pub mod inference;
mod inference_fused;
pub mod perception;
pub mod refine;
pub mod resample;
pub mod spares;
pub mod subpixel;
pub mod tracks;
