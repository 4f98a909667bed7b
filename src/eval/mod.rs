//! Evaluation against ground truth: keypoint-to-object matching and metrics.

pub mod keypoints;
