//! Resuming a run: weights back into the training var map and Adam's moments back into the
//! optimizer, strictly (every tensor present with its shape, both files from the same step).

use std::path::Path;

use candle_nn::VarMap;

use super::adam::Adam;
use crate::error::{Error, Result};
use crate::model::checkpoint::read_safetensors;

/// Loads `weights` into `varmap` and `optimizer` into `adam`; returns the step they are from.
pub fn restore(
    varmap: &VarMap,
    adam: &mut Adam,
    weights: &Path,
    optimizer: &Path,
) -> Result<usize> {
    let (tensors, meta) = read_safetensors(weights)?;
    {
        let data = varmap.data().lock().expect("var map lock");
        for (name, var) in data.iter() {
            let t = tensors
                .get(name)
                .ok_or_else(|| Error::format(weights, format!("missing tensor {name}")))?;
            if t.dims() != var.dims() {
                return Err(Error::format(
                    weights,
                    format!(
                        "tensor {name} has shape {:?}, the model needs {:?}",
                        t.dims(),
                        var.dims()
                    ),
                ));
            }
            var.set(t)
                .map_err(|e| Error::format(weights, crate::error::candle_message(&e)))?;
        }
    }
    let (state, opt_meta) = read_safetensors(optimizer)?;
    let step: usize = opt_meta
        .get("step")
        .and_then(|s| s.parse().ok())
        .ok_or_else(|| Error::format(optimizer, "no step count"))?;
    if meta.get("step").map(String::as_str) != Some(step.to_string().as_str()) {
        return Err(Error::format(
            weights,
            format!(
                "weights and optimizer state are from different steps ({:?} vs {step})",
                meta.get("step")
            ),
        ));
    }
    adam.load_state(&state, step)
        .map_err(|m| Error::format(optimizer, m))?;
    Ok(step)
}
