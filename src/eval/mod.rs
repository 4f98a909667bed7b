//! Evaluation against ground truth: keypoint-to-object matching and metrics.

pub mod discovery;
pub mod graph;
pub mod keypoints;
