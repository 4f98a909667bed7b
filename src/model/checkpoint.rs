//! Checkpoints: a folder holding `perception.safetensors` (reference parameter names and
//! layouts) and `config.json` (architecture, training command, data, metrics). A bare
//! `.safetensors` file also loads; its architecture then comes from its metadata
//! (`n_kp`, `nf_hidden_kp`, `inv_std`, `image_size`, as in the released reference files) or,
//! failing that, from its tensor shapes.
//!
//! Loading is strict: a missing tensor or a wrong shape is an error naming the tensor and
//! both shapes; a config that contradicts the weights is an error. Writing is atomic.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::perception::{PerceptionConfig, Transporter};
use crate::error::{Error, Result};

/// File name of the perception weights inside a checkpoint folder.
pub const PERCEPTION_FILE: &str = "perception.safetensors";
/// File name of the checkpoint description.
pub const CONFIG_FILE: &str = "config.json";

/// `config.json` of a checkpoint folder; sections of later modules are kept as they are.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CheckpointConfig {
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perception: Option<PerceptionSection>,
    /// Anything else (other modules' sections).
    #[serde(flatten)]
    pub other: serde_json::Map<String, serde_json::Value>,
}

/// The perception section of `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PerceptionSection {
    pub architecture: PerceptionConfig,
    /// Everything about how it was trained and how well it does (free-form, written by training).
    #[serde(default, flatten)]
    pub record: serde_json::Map<String, serde_json::Value>,
}

impl CheckpointConfig {
    /// Reads `dir/config.json` (absent: an empty config).
    pub fn read(dir: &Path) -> Result<Self> {
        let path = dir.join(CONFIG_FILE);
        if !path.exists() {
            return Ok(Self::default());
        }
        let bytes = std::fs::read(&path).map_err(|e| Error::io(&path, e))?;
        serde_json::from_slice(&bytes)
            .map_err(|e| Error::format(&path, format!("malformed checkpoint config: {e}")))
    }

    /// Writes `dir/config.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let json = serde_json::to_vec_pretty(self).expect("config serialisation");
        write_atomic(&dir.join(CONFIG_FILE), &json)
    }
}

/// Writes `bytes` to `path` through a temporary file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = temp_sibling(path);
    std::fs::write(&tmp, bytes).map_err(|e| Error::io(&tmp, e))?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

fn temp_sibling(path: &Path) -> PathBuf {
    let name = path
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    path.with_file_name(format!(".{name}.partial-{}", std::process::id()))
}

/// Where the perception weights of `path` (a checkpoint folder or a `.safetensors` file) are.
pub fn perception_weights_path(path: &Path) -> Result<PathBuf> {
    if path.is_dir() {
        let file = path.join(PERCEPTION_FILE);
        if !file.is_file() {
            return Err(Error::format(
                path,
                format!("checkpoint folder has no {PERCEPTION_FILE}"),
            ));
        }
        Ok(file)
    } else if path.is_file() {
        Ok(path.to_path_buf())
    } else {
        Err(Error::io(
            path,
            std::io::Error::new(std::io::ErrorKind::NotFound, "no such checkpoint"),
        ))
    }
}

/// Reads all tensors and the metadata of a safetensors file, with clean errors.
pub fn read_safetensors(path: &Path) -> Result<(HashMap<String, Tensor>, HashMap<String, String>)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let metadata = safetensors::SafeTensors::read_metadata(&bytes)
        .map_err(|e| Error::format(path, format!("not a readable safetensors file: {e}")))?
        .1
        .metadata()
        .clone()
        .unwrap_or_default();
    let tensors = candle_core::safetensors::load_buffer(&bytes, &Device::Cpu)
        .map_err(|e| Error::format(path, format!("not a readable safetensors file: {e}")))?;
    Ok((tensors, metadata))
}

fn dim(tensors: &HashMap<String, Tensor>, path: &Path, name: &str, axis: usize) -> Result<usize> {
    let t = tensors
        .get(name)
        .ok_or_else(|| Error::format(path, format!("missing tensor {name}")))?;
    t.dims()
        .get(axis)
        .copied()
        .ok_or_else(|| Error::format(path, format!("tensor {name} has shape {:?}", t.dims())))
}

/// The architecture the weights imply: shapes give `num_keypoints` and `nf`, metadata (when
/// present) `inv_std` and `image_size`; metadata that contradicts the shapes is an error.
pub fn infer_config(
    tensors: &HashMap<String, Tensor>,
    metadata: &HashMap<String, String>,
    path: &Path,
) -> Result<PerceptionConfig> {
    let num_keypoints = dim(tensors, path, "keypoint_predictor.model.15.weight", 0)?;
    let nf = dim(tensors, path, "feature_extractor.model.0.weight", 0)?;
    let number = |key: &str| -> Result<Option<f64>> {
        metadata
            .get(key)
            .map(|v| {
                v.parse::<f64>().map_err(|_| {
                    Error::format(path, format!("metadata {key} = '{v}' is not a number"))
                })
            })
            .transpose()
    };
    for (key, value) in [("n_kp", num_keypoints), ("nf_hidden_kp", nf)] {
        if let Some(m) = number(key)? {
            if m != value as f64 {
                return Err(Error::format(
                    path,
                    format!("metadata says {key} = {m}, the weights have {value}"),
                ));
            }
        }
    }
    let mut cfg = PerceptionConfig {
        num_keypoints,
        nf,
        inv_std: number("inv_std")?.unwrap_or(10.0),
        image_size: number("image_size")?.map_or(64, |v| v as usize),
    };
    if let Some(cells) = tensors
        .get("keypoint_predictor.integrater.pos_x")
        .map(|t| t.elem_count())
    {
        let side = (cells as f64).sqrt().round() as usize;
        if side * side != cells {
            return Err(Error::format(
                path,
                format!("integrater.pos_x has {cells} cells, not a square map"),
            ));
        }
        if metadata.get("image_size").is_none() {
            cfg.image_size = side * 4;
        } else if side * 4 != cfg.image_size {
            return Err(Error::format(
                path,
                format!(
                    "integrater.pos_x is {side}x{side}, image_size {} needs {}",
                    cfg.image_size,
                    cfg.image_size / 4
                ),
            ));
        }
    }
    cfg.validate().map_err(|m| Error::format(path, m))?;
    Ok(cfg)
}

/// A loaded perception model.
pub struct LoadedPerception {
    pub model: Transporter,
    pub config: PerceptionConfig,
    pub weights: PathBuf,
}

/// Safetensors bytes of `tensors` (sorted by name) with `metadata`.
pub fn safetensors_bytes(
    tensors: &HashMap<String, Tensor>,
    metadata: HashMap<String, String>,
) -> Result<Vec<u8>> {
    let mut sorted: Vec<(&String, &Tensor)> = tensors.iter().collect();
    sorted.sort_by(|a, b| a.0.cmp(b.0));
    safetensors::serialize(sorted, Some(metadata))
        .map_err(|e| Error::invalid(format!("cannot serialise tensors: {e}")))
}

/// Loads the perception model of a checkpoint folder or `.safetensors` file.
pub fn load_perception(path: &Path, device: &Device) -> Result<LoadedPerception> {
    let weights = perception_weights_path(path)?;
    let (tensors, metadata) = read_safetensors(&weights)?;
    let mut config = infer_config(&tensors, &metadata, &weights)?;
    if path.is_dir() {
        if let Some(section) = CheckpointConfig::read(path)?.perception {
            let a = section.architecture;
            if (a.num_keypoints, a.nf) != (config.num_keypoints, config.nf) {
                return Err(Error::format(
                    path.join(CONFIG_FILE),
                    format!(
                        "config says {} keypoints and nf {}, the weights have {} and {}",
                        a.num_keypoints, a.nf, config.num_keypoints, config.nf
                    ),
                ));
            }
            config = a;
        }
    }
    let tensors: HashMap<String, Tensor> = tensors
        .into_iter()
        .filter(|(_, t)| t.dtype() == DType::F32)
        .map(|(k, t)| (k, t.to_device(device).unwrap_or(t)))
        .collect();
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    let model = Transporter::new(config, vb).map_err(|e| {
        Error::format(
            &weights,
            format!(
                "weights do not fit the model: {}",
                crate::error::candle_message(&e)
            ),
        )
    })?;
    let mut model = model;
    model
        .freeze()
        .map_err(|e| Error::format(&weights, crate::error::candle_message(&e)))?;
    Ok(LoadedPerception {
        model,
        config,
        weights,
    })
}
