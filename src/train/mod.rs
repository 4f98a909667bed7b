//! Training: optimiser with saved state, in-memory frame banks, resumable training runs.
//! Reports progress through observer traits, so it never imports the viewer side.

pub mod adam;
pub mod clock;
pub mod codec;
pub mod dynamics;
pub mod frames;
pub mod perception;
pub mod resume;
