//! The data layer: episodes (ground truth), relation graphs, dataset folders and video
//! sources. Knows nothing of the layers above it.

pub mod cloth;
pub mod dataset;
pub mod edit;
pub mod episode;
pub mod matching;
pub mod relation;
pub mod video;
