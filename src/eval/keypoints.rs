//! Keypoints against ground truth: the matching lives in [`crate::data::matching`] (keypoint
//! tracks align to balls with it too).

pub use crate::data::matching::{match_keypoints, normalised_truth, KeypointMatch};
