//! Simulation: the Multi-Body world (rapier2d), its forces, the reference-exact renderer,
//! the Fabric world (position-based cloth) and its renderer, and dataset generation. Reads and writes `data` types; never touches models or Rerun.

pub mod cloth;
pub mod cloth_render;
pub mod forces;
pub mod generate;
pub mod multibody;
pub mod render;
