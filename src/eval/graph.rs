//! The causal graph against ground truth: the statistics live in [`crate::stats`] (training
//! names relations with them too).

pub use crate::stats::{abs_pearson, best_names, permutations, quartiles, ParamCalibration};
