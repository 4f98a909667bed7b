//! Checkpoints: a folder holding `perception.safetensors` (reference parameter names and
//! layouts) and `config.json` (architecture, training command, data, metrics). A bare
//! `.safetensors` file also loads; its architecture then comes from its metadata
//! (`n_kp`, `nf_hidden_kp`, `inv_std`, `image_size`, as in the released reference files) or,
//! failing that, from its tensor shapes.
//!
//! Loading is strict: a missing tensor or a wrong shape is an error naming the tensor and
//! both shapes; a config that contradicts the weights is an error. Writing is atomic.
//!
//! A [`Checkpoint`] says where the files come from: a folder, a bare perception file, or the
//! shipped Ball checkpoint, which is built into the binary so that the commands whose default
//! it is work from any folder and after `cargo install`.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;
use serde::{Deserialize, Serialize};

use super::perception::{PerceptionConfig, Transporter};
use super::subpixel::Subpixel;
use crate::error::{Error, Result};
use crate::io::write_atomic;

/// File name of the perception weights inside a checkpoint folder.
pub const PERCEPTION_FILE: &str = "perception.safetensors";
/// File name of the checkpoint description.
pub const CONFIG_FILE: &str = "config.json";

/// `config.json` of a checkpoint folder; sections of later modules are kept as they are.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
pub struct CheckpointConfig {
    /// The perception section, when the checkpoint has perception weights.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub perception: Option<PerceptionSection>,
    /// Anything else (other modules' sections).
    #[serde(flatten)]
    pub other: serde_json::Map<String, serde_json::Value>,
}

/// The perception section of `config.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct PerceptionSection {
    /// The Transporter's architecture (it must agree with the weights).
    pub architecture: PerceptionConfig,
    /// Sub-pixel refinement of its keypoints into the dynamics' coordinates (fitted by
    /// `vcdn calibrate --subpixel fit`), none when absent.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub subpixel: Option<Subpixel>,
    /// Everything about how it was trained and how well it does (free-form, written by training).
    #[serde(default, flatten)]
    pub record: serde_json::Map<String, serde_json::Value>,
}

/// What loading the perception reads of `config.json`: its architecture and refinement, not
/// the training record beside them. A shipped record holds half a megabyte of metrics, and
/// [`PerceptionSection`]'s flattened record buffers all of it before it can be read: more
/// than half of loading the shipped Ball perception (8-13 ms, 3.4-4.3 ms with this view).
/// serde skips the fields this view does not name (the file is still checked to be JSON as
/// a whole).
#[derive(Debug, Deserialize)]
struct PerceptionSettings {
    architecture: PerceptionConfig,
    #[serde(default)]
    subpixel: Option<Subpixel>,
}

impl PerceptionSettings {
    /// The perception settings of `checkpoint`'s `config.json`; None without the file or
    /// without a perception section.
    fn read_from(checkpoint: &Checkpoint) -> Result<Option<Self>> {
        #[derive(Deserialize)]
        struct File {
            #[serde(default)]
            perception: Option<PerceptionSettings>,
        }
        Ok(read_config::<File>(checkpoint)?.and_then(|f| f.perception))
    }
}

/// `checkpoint`'s `config.json` read as `T` (None without the file), any malformation a
/// format error naming the file.
fn read_config<T: serde::de::DeserializeOwned>(checkpoint: &Checkpoint) -> Result<Option<T>> {
    let Some(bytes) = checkpoint.read(CONFIG_FILE)? else {
        return Ok(None);
    };
    serde_json::from_slice(&bytes).map(Some).map_err(|e| {
        Error::format(
            checkpoint.path_of(CONFIG_FILE),
            format!("malformed checkpoint config: {e}"),
        )
    })
}

/// Where a checkpoint's files are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Checkpoint {
    /// A checkpoint folder (`perception.safetensors`, `dynamics.safetensors`, ...,
    /// `config.json`).
    Folder(PathBuf),
    /// A bare perception `.safetensors` file (e.g. a released reference checkpoint).
    File(PathBuf),
    /// A checkpoint compiled into the binary.
    Builtin(&'static BuiltinCheckpoint),
}

/// The files of a checkpoint compiled into the binary.
#[derive(Debug, PartialEq, Eq)]
pub struct BuiltinCheckpoint {
    /// The repository folder it was built from.
    pub name: &'static str,
    /// `(file name, bytes)`.
    pub files: &'static [(&'static str, &'static [u8])],
}

/// The shipped Ball checkpoint (`checkpoints/ball`: perception, inference + dynamics,
/// baseline and their `config.json`), as built into this binary.
pub static SHIPPED_BALL: BuiltinCheckpoint = BuiltinCheckpoint {
    name: "checkpoints/ball",
    files: &[
        (
            CONFIG_FILE,
            include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/checkpoints/ball/config.json"
            )),
        ),
        (
            PERCEPTION_FILE,
            include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/checkpoints/ball/perception.safetensors"
            )),
        ),
        (
            "dynamics.safetensors",
            include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/checkpoints/ball/dynamics.safetensors"
            )),
        ),
        (
            "baseline.safetensors",
            include_bytes!(concat!(
                env!("CARGO_MANIFEST_DIR"),
                "/checkpoints/ball/baseline.safetensors"
            )),
        ),
    ],
};

impl Checkpoint {
    /// The shipped Ball checkpoint, built in.
    pub fn shipped_ball() -> Self {
        Checkpoint::Builtin(&SHIPPED_BALL)
    }

    /// A checkpoint folder or a perception `.safetensors` file on disk.
    pub fn open(path: &Path) -> Result<Self> {
        if path.is_dir() {
            Ok(Checkpoint::Folder(path.to_path_buf()))
        } else if path.is_file() {
            Ok(Checkpoint::File(path.to_path_buf()))
        } else {
            Err(Error::io(
                path,
                std::io::Error::new(std::io::ErrorKind::NotFound, "no such checkpoint"),
            ))
        }
    }

    /// `--checkpoint PATH` when given, otherwise the shipped Ball checkpoint.
    pub fn or_shipped(path: Option<&Path>) -> Result<Self> {
        path.map_or_else(|| Ok(Self::shipped_ball()), Self::open)
    }

    /// How to name it to a user.
    pub fn label(&self) -> String {
        match self {
            Checkpoint::Folder(p) | Checkpoint::File(p) => p.display().to_string(),
            Checkpoint::Builtin(b) => format!("{} (built in)", b.name),
        }
    }

    /// The folder on disk, for writing (training, recorded metrics); None for a file or a
    /// built-in checkpoint.
    pub fn folder(&self) -> Option<&Path> {
        match self {
            Checkpoint::Folder(p) => Some(p),
            _ => None,
        }
    }

    /// The path errors about file `name` name.
    pub fn path_of(&self, name: &str) -> PathBuf {
        match self {
            Checkpoint::Folder(p) => p.join(name),
            Checkpoint::File(p) => p.clone(),
            Checkpoint::Builtin(b) => Path::new(b.name).join(name),
        }
    }

    /// The bytes of file `name`, `None` when the checkpoint has no such file. A bare
    /// `.safetensors` file is its own `perception.safetensors`.
    pub fn read(&self, name: &str) -> Result<Option<Cow<'static, [u8]>>> {
        match self {
            Checkpoint::Folder(dir) => {
                let path = dir.join(name);
                match std::fs::read(&path) {
                    Ok(b) => Ok(Some(Cow::Owned(b))),
                    Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
                    Err(e) => Err(Error::io(&path, e)),
                }
            }
            Checkpoint::File(path) if name == PERCEPTION_FILE => std::fs::read(path)
                .map(|b| Some(Cow::Owned(b)))
                .map_err(|e| Error::io(path, e)),
            Checkpoint::File(_) => Ok(None),
            Checkpoint::Builtin(b) => Ok(b
                .files
                .iter()
                .find(|(n, _)| *n == name)
                .map(|(_, bytes)| Cow::Borrowed(*bytes))),
        }
    }
}

impl CheckpointConfig {
    /// Reads `dir/config.json` (absent: an empty config).
    pub fn read(dir: &Path) -> Result<Self> {
        Self::read_from(&Checkpoint::Folder(dir.to_path_buf()))
    }

    /// Reads the `config.json` of `checkpoint` (absent: an empty config).
    pub fn read_from(checkpoint: &Checkpoint) -> Result<Self> {
        Ok(read_config(checkpoint)?.unwrap_or_default())
    }

    /// Writes `dir/config.json` atomically.
    pub fn write(&self, dir: &Path) -> Result<()> {
        let json = serde_json::to_vec_pretty(self).expect("config serialisation");
        write_atomic(&dir.join(CONFIG_FILE), &json)
    }
}

/// Tensors and metadata of a safetensors file.
pub type Safetensors = (HashMap<String, Tensor>, HashMap<String, String>);

/// Reads all tensors and the metadata of a safetensors file, with clean errors.
pub fn read_safetensors(path: &Path) -> Result<Safetensors> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    parse_safetensors(&bytes, path)
}

/// Parses safetensors `bytes` (errors name `path`, where they came from).
pub fn parse_safetensors(bytes: &[u8], path: &Path) -> Result<Safetensors> {
    let metadata = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::format(path, format!("not a readable safetensors file: {e}")))?
        .1
        .metadata()
        .clone()
        .unwrap_or_default();
    let tensors = candle_core::safetensors::load_buffer(bytes, &Device::Cpu)
        .map_err(|e| Error::format(path, format!("not a readable safetensors file: {e}")))?;
    Ok((tensors, metadata))
}

/// Checks that every weight of `tensors` (read from `path`) is f32 and finite, naming the first
/// that is not. PyTorch's integer BatchNorm counters (`*.num_batches_tracked`) are not weights
/// and are skipped.
pub fn check_weights(tensors: &HashMap<String, Tensor>, path: &Path) -> Result<()> {
    let mut names: Vec<&String> = tensors.keys().collect();
    names.sort();
    for name in names {
        if name.ends_with("num_batches_tracked") {
            continue;
        }
        let t = &tensors[name];
        if t.dtype() != DType::F32 {
            return Err(Error::format(
                path,
                format!(
                    "tensor {name} is stored as {:?}; vcdn reads f32 weights",
                    t.dtype()
                ),
            ));
        }
        let values: Vec<f32> = t
            .flatten_all()
            .and_then(|v| v.to_vec1())
            .map_err(|e| Error::format(path, crate::error::candle_message(&e)))?;
        if let Some(bad) = values.iter().find(|v| !v.is_finite()) {
            return Err(Error::format(
                path,
                format!("tensor {name} holds a non-finite value ({bad})"),
            ));
        }
    }
    Ok(())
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
    /// The Transporter with its weights, frozen for inference (BatchNorm folded).
    pub model: Transporter,
    /// Its architecture.
    pub config: PerceptionConfig,
    /// Where it was loaded from.
    pub checkpoint: Checkpoint,
    /// FNV-1a hash of the weight file's bytes and the sub-pixel settings (keys caches of its
    /// detections).
    pub fingerprint: u64,
    /// FNV-1a hash of the weight file's bytes alone.
    weights_fingerprint: u64,
}

impl LoadedPerception {
    /// The perception with `subpixel` as its sub-pixel refinement (None: the detector's
    /// keypoints), its fingerprint changed with it.
    pub fn with_subpixel(mut self, subpixel: Option<Subpixel>) -> Self {
        self.model.subpixel = subpixel;
        self.fingerprint = detection_fingerprint(self.weights_fingerprint, subpixel.as_ref());
        self
    }
}

/// The fingerprint of detections by weights of fingerprint `weights` refined by `subpixel`.
fn detection_fingerprint(weights: u64, subpixel: Option<&Subpixel>) -> u64 {
    match subpixel {
        None => weights,
        Some(s) => fnv1a(format!("{s:?}").as_bytes(), weights),
    }
}

/// FNV-1a over `bytes`, continuing from `h` (start from [`FNV_OFFSET`]); for cache keys.
pub fn fnv1a(bytes: &[u8], mut h: u64) -> u64 {
    for &b in bytes {
        h = (h ^ b as u64).wrapping_mul(0x100_0000_01b3);
    }
    h
}

/// The FNV-1a offset basis.
pub const FNV_OFFSET: u64 = 0xcbf2_9ce4_8422_2325;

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

/// Loads the perception model of `checkpoint`.
pub fn load_perception(checkpoint: &Checkpoint, device: &Device) -> Result<LoadedPerception> {
    let weights = checkpoint.path_of(PERCEPTION_FILE);
    let bytes = checkpoint.read(PERCEPTION_FILE)?.ok_or_else(|| {
        Error::format(
            checkpoint.path_of(""),
            format!("checkpoint folder has no {PERCEPTION_FILE}"),
        )
    })?;
    let (tensors, metadata) = parse_safetensors(&bytes, &weights)?;
    check_weights(&tensors, &weights)?;
    let mut config = infer_config(&tensors, &metadata, &weights)?;
    let mut subpixel = None;
    if let Some(section) = PerceptionSettings::read_from(checkpoint)? {
        if let Some(s) = section.subpixel {
            s.validate().map_err(|m| {
                Error::format(checkpoint.path_of(CONFIG_FILE), format!("perception: {m}"))
            })?;
            subpixel = Some(s);
        }
        let a = section.architecture;
        a.validate().map_err(|m| {
            Error::format(checkpoint.path_of(CONFIG_FILE), format!("perception: {m}"))
        })?;
        if (a.num_keypoints, a.nf) != (config.num_keypoints, config.nf) {
            return Err(Error::format(
                checkpoint.path_of(CONFIG_FILE),
                format!(
                    "config says {} keypoints and nf {}, the weights have {} and {}",
                    a.num_keypoints, a.nf, config.num_keypoints, config.nf
                ),
            ));
        }
        config = a;
    }
    let tensors: HashMap<String, Tensor> = tensors
        .into_iter()
        .filter(|(name, _)| !name.ends_with("num_batches_tracked"))
        .map(|(k, t)| (k, t.to_device(device).unwrap_or(t)))
        .collect();
    let vb = VarBuilder::from_tensors(tensors, DType::F32, device);
    let mut model = Transporter::new(config, vb).map_err(|e| {
        Error::format(
            &weights,
            format!(
                "weights do not fit the model: {}",
                crate::error::candle_message(&e)
            ),
        )
    })?;
    model
        .freeze()
        .map_err(|e| Error::format(&weights, crate::error::candle_message(&e)))?;
    let weights_fingerprint = fnv1a(&bytes, FNV_OFFSET);
    Ok(LoadedPerception {
        model,
        config,
        checkpoint: checkpoint.clone(),
        fingerprint: weights_fingerprint,
        weights_fingerprint,
    }
    .with_subpixel(subpixel))
}
