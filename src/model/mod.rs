//! The three learned modules of V-CDN. This layer sees `data` types and tensors only: it
//! never simulates and never logs.
//!
//! - [`perception`]: Transporter keypoints (feature extractor, keypoint detector, refiner).
//! - [`checkpoint`]: strict loading and atomic saving of weights plus `config.json`.
//! - [`conv`]: the convolutions the CNNs run on.
//! - [`norm`]: fused BatchNorm + LeakyReLU.

pub mod checkpoint;
pub mod conv;
pub mod norm;
pub mod perception;
