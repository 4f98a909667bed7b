//! vcdn: the Visual Causal Discovery Network (V-CDN, NeurIPS 2020) rebuilt end to end.
//!
//! Layers, imports pointing down only (see `ARCHITECTURE.md`):
//! - [`cli`]: one file per subcommand, wiring the layers below;
//! - [`viz`]: Rerun entity tree, recordings and blueprints (reads what lower layers produce);
//! - [`eval`]: measures against ground truth;
//! - [`train`]: optimiser, resumable training runs;
//! - [`model`]: perception, inference, dynamics, checkpoints, keypoint tracks;
//! - [`sim`]: the Multi-Body world, forces, renderer, dataset generation;
//! - [`stats`]: statistics every layer may use (label permutations, correlation, calibration);
//! - [`data`]: episodes, relations, keypoint matching, dataset folders, video sources.

pub mod cli;
pub mod data;
pub mod error;
pub mod eval;
pub mod interrupt;
pub mod model;
pub mod sim;
pub mod stats;
pub mod train;
pub mod viz;

pub use error::{Error, Result};
