//! Simulation: the Multi-Body world (rapier2d), its forces, the reference-exact renderer,
//! and dataset generation. Reads and writes `data` types; never touches models or Rerun.

pub mod forces;
pub mod generate;
pub mod multibody;
pub mod render;
