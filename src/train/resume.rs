//! Resuming a run: weights back into the training var map and Adam's moments back into the
//! optimizer, strictly (every tensor present with its shape, both files from the same step).
//!
//! A checkpoint is two files, each replaced atomically, so a run killed between the two
//! renames would leave them from different steps. [`save_pair`] therefore writes the new
//! optimizer state beside the old one first (`*.next`), then the weights, then renames it into
//! place; [`restore`] takes the `.next` state when it, not the old one, matches the weights.

use std::path::Path;

use candle_nn::VarMap;

use super::adam::Adam;
use crate::error::{Error, Result};
use crate::model::checkpoint::read_safetensors;

/// The seconds of training a run's record says were spent so far (0 for a fresh record).
pub fn recorded_train_secs(record: &serde_json::Map<String, serde_json::Value>) -> f64 {
    record
        .get("summary")
        .and_then(|s| s.get("train_secs"))
        .and_then(|v| v.as_f64())
        .unwrap_or(0.0)
}

/// Checks that a resumed run's new planned total lies beyond its current step.
pub fn check_steps_beyond(steps: usize, step: usize) -> Result<()> {
    if steps <= step {
        return Err(Error::usage(format!(
            "--steps {steps} is not beyond the run's current step {step}: give a total above it"
        )));
    }
    Ok(())
}

/// Loads `weights` into `varmap` and `optimizer` into `adam`; returns the step they are from.
pub fn restore(
    varmap: &VarMap,
    adam: &mut Adam,
    weights: &Path,
    optimizer: &Path,
) -> Result<usize> {
    restore_extended(varmap, adam, weights, optimizer, &|_| false)
}

/// [`restore`] into a model that may have grown: the variables for which `added` is true
/// and that the files lack keep their initial values and a zero optimizer state; any other
/// missing variable is an error.
pub fn restore_extended(
    varmap: &VarMap,
    adam: &mut Adam,
    weights: &Path,
    optimizer: &Path,
    added: &dyn Fn(&str) -> bool,
) -> Result<usize> {
    let (tensors, meta) = read_safetensors(weights)?;
    {
        let data = varmap.data().lock().expect("var map lock");
        for (name, var) in data.iter() {
            if added(name) && !tensors.contains_key(name) {
                continue;
            }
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
    let read_state = |path: &Path| -> Result<(_, usize)> {
        let (state, opt_meta) = read_safetensors(path)?;
        let step: usize = opt_meta
            .get("step")
            .and_then(|s| s.parse().ok())
            .ok_or_else(|| Error::format(path, "no step count"))?;
        Ok((state, step))
    };
    let weights_step = meta.get("step").map(String::as_str);
    let (mut state, mut step) = read_state(optimizer)?;
    let next = pending(optimizer);
    if weights_step != Some(step.to_string().as_str()) && next.exists() {
        // Killed after the weights were replaced and before the optimizer state was.
        let (s, n) = read_state(&next)?;
        if weights_step == Some(n.to_string().as_str()) {
            std::fs::rename(&next, optimizer).map_err(|e| Error::io(optimizer, e))?;
            (state, step) = (s, n);
        }
    }
    if weights_step != Some(step.to_string().as_str()) {
        return Err(Error::format(
            weights,
            format!(
                "weights and optimizer state are from different steps ({:?} vs {step})",
                meta.get("step")
            ),
        ));
    }
    adam.load_state(&state, step, added)
        .map_err(|m| Error::format(optimizer, m))?;
    Ok(step)
}

/// Where [`save_pair`] stages the optimizer state of `optimizer`.
pub fn pending(optimizer: &Path) -> std::path::PathBuf {
    let mut name = optimizer.as_os_str().to_owned();
    name.push(".next");
    name.into()
}

/// Replaces a checkpoint's weights and optimizer state so that a kill at any moment leaves
/// a pair [`restore`] can load (see the module doc).
pub fn save_pair(
    weights: &Path,
    weight_bytes: &[u8],
    optimizer: &Path,
    optimizer_bytes: &[u8],
) -> Result<()> {
    let next = pending(optimizer);
    crate::io::write_atomic(&next, optimizer_bytes)?;
    crate::io::write_atomic(weights, weight_bytes)?;
    std::fs::rename(&next, optimizer).map_err(|e| Error::io(optimizer, e))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::checkpoint::safetensors_bytes;
    use candle_core::{DType, Device, Tensor};
    use std::collections::HashMap;

    /// Weights and an Adam state at `step` as file contents.
    fn files(varmap: &VarMap, adam: &Adam, step: usize) -> (Vec<u8>, Vec<u8>) {
        let meta = HashMap::from([("step".to_string(), step.to_string())]);
        let weights: HashMap<String, Tensor> = varmap
            .data()
            .lock()
            .unwrap()
            .iter()
            .map(|(k, v)| (k.clone(), (v.as_tensor() + step as f64).unwrap()))
            .collect();
        (
            safetensors_bytes(&weights, meta.clone()).unwrap(),
            safetensors_bytes(&adam.state(), meta).unwrap(),
        )
    }

    /// Every moment a save can be killed at leaves a pair that restores, at the old step or
    /// the new one; a pair from different steps with nothing staged is refused.
    #[test]
    fn a_save_killed_between_its_files_still_restores() {
        let dir = tempfile::tempdir().unwrap();
        let (w, o) = (
            dir.path().join("w.safetensors"),
            dir.path().join("o.safetensors"),
        );
        let varmap = VarMap::new();
        varmap
            .get(
                (2, 3),
                "layer.weight",
                candle_nn::Init::Const(0.5),
                DType::F32,
                &Device::Cpu,
            )
            .unwrap();
        let named = || -> Vec<(String, candle_core::Var)> {
            let data = varmap.data().lock().unwrap();
            data.iter().map(|(k, v)| (k.clone(), v.clone())).collect()
        };
        let adam = Adam::new(named(), Default::default()).unwrap();
        let (w3, o3) = files(&varmap, &adam, 3);
        let (w4, o4) = files(&varmap, &adam, 4);
        let restored = |varmap: &VarMap| {
            let mut fresh = Adam::new(named(), Default::default()).unwrap();
            restore(varmap, &mut fresh, &w, &o)
        };
        save_pair(&w, &w3, &o, &o3).unwrap();
        assert_eq!(restored(&varmap).unwrap(), 3);
        // Killed after staging the optimizer state: the old pair.
        crate::io::write_atomic(&pending(&o), &o4).unwrap();
        assert_eq!(restored(&varmap).unwrap(), 3);
        // Killed after replacing the weights: the staged state, moved into place.
        crate::io::write_atomic(&w, &w4).unwrap();
        assert_eq!(restored(&varmap).unwrap(), 4);
        assert!(!pending(&o).exists());
        // From different steps, nothing staged: an error that says so.
        crate::io::write_atomic(&o, &o3).unwrap();
        let err = restored(&varmap).unwrap_err().to_string();
        assert!(err.contains("different steps"), "{err}");
    }
}
