//! vcdn: the Visual Causal Discovery Network (V-CDN, NeurIPS 2020) rebuilt end to end.
//!
//! Layers, imports pointing down only (see `ARCHITECTURE.md`; a test enforces it):
//! - [`cli`]: one file per subcommand: parse arguments, call the library, print;
//! - [`viz`]: Rerun recordings, blueprints and paper-style figures of what the layers below
//!   produce;
//! - [`bench`](mod@bench): throughput measurements;
//! - [`inspect`]: the pipeline: a video to keypoints, the refined graph, rollouts, edits,
//!   counterfactuals and the re-simulated truth;
//! - [`eval`]: measures against ground truth;
//! - [`train`]: optimiser, resumable training runs;
//! - [`model`]: perception, inference, dynamics, checkpoints, keypoint tracks (on the CPU
//!   kernels of the `vcdn-kernels` crate);
//! - [`sim`]: the Multi-Body and Fabric worlds, renderers, dataset generation;
//! - [`data`]: episodes, relations, edits, keypoint matching, dataset folders, videos;
//! - [`stats`], [`io`], [`error`], [`interrupt`]: statistics, atomic output, the error
//!   type, Ctrl-C.

#![warn(missing_docs)]

pub mod bench;
pub mod cli;
pub mod data;
pub mod error;
pub mod eval;
pub mod inspect;
pub mod interrupt;
pub mod io;
pub mod model;
pub mod sim;
pub mod stats;
pub mod train;
pub mod viz;

pub use error::{Error, Result};
