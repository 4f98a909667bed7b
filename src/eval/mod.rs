//! Evaluation against ground truth, from pixels or from true keypoints: keypoint error
//! ([`keypoints`]) and causal discovery ([`discovery`]: edge accuracy as frames are observed,
//! the hidden confounder's correlation, rollout error against the no-inference baseline) and
//! the calibration of its edge probabilities ([`calibration`]).

pub mod calibration;
pub mod counterfactual;
pub mod discovery;
pub mod keypoints;
