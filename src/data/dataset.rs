//! Dataset folders in the reference layout: episodes `N.json` or `N.h5` beside frame folders
//! `N/`, either flat or split into `train/` and `valid/`.

use std::path::{Path, PathBuf};

use crate::data::episode;
use crate::error::{Error, Result};

/// One episode of a dataset folder.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct EpisodeEntry {
    /// The `N` of `N.json`.
    pub index: usize,
    /// The ground-truth file (`N.json` preferred over `N.h5` when both exist).
    pub path: PathBuf,
    /// The episode's frames: the folder `N/`, or else a video file `N.mp4` (or another
    /// container of [`VIDEO_EXTENSIONS`]) beside the ground truth, as a recorded or compressed
    /// copy of a dataset holds them. May be absent for ground-truth-only datasets.
    pub frames: PathBuf,
}

/// A dataset: its training and validation episodes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Dataset {
    /// The folder as given to [`Dataset::open`].
    pub root: PathBuf,
    /// Training episodes by index: those of `train/`, or of the folder itself when it is flat.
    pub train: Vec<EpisodeEntry>,
    /// Validation episodes by index: those of `valid/` (empty for a flat folder; [`Dataset::split`]
    /// then holds some out).
    pub valid: Vec<EpisodeEntry>,
}

impl Dataset {
    /// What a checkpoint records of its training data: the folder as given, the episode
    /// counts and the simulator's manifest (which regenerates the data), when there is one.
    pub fn describe(&self, frames_per_episode: Option<usize>) -> serde_json::Value {
        let manifest = std::fs::read(self.root.join("manifest.json"))
            .ok()
            .and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok());
        serde_json::json!({
            "root": self.root.display().to_string(),
            "train_episodes": self.train.len(),
            "valid_episodes": self.valid.len(),
            "frames_per_episode": frames_per_episode,
            "manifest": manifest,
        })
    }

    /// What a checkpoint records of several pooled datasets: one dataset as
    /// [`Dataset::describe`] gives it, several as `{"frames_per_episode", "datasets": [...]}`.
    pub fn describe_all(
        datasets: &[Dataset],
        frames_per_episode: Option<usize>,
    ) -> serde_json::Value {
        let described: Vec<serde_json::Value> = datasets
            .iter()
            .map(|d| d.describe(frames_per_episode))
            .collect();
        match <[_; 1]>::try_from(described) {
            Ok([one]) => one,
            Err(many) => serde_json::json!({
                "frames_per_episode": frames_per_episode,
                "datasets": many,
            }),
        }
    }

    /// Opens `root`: with `train/` (and optionally `valid/`) subfolders, those; otherwise every
    /// episode in `root` counts as training data.
    pub fn open(root: &Path) -> Result<Self> {
        if !root.is_dir() {
            return Err(Error::format(
                root,
                "dataset folder does not exist or is not a folder",
            ));
        }
        let (train, valid) = if root.join("train").is_dir() {
            let valid_dir = root.join("valid");
            let valid = if valid_dir.is_dir() {
                list_episodes(&valid_dir)?
            } else {
                Vec::new()
            };
            (list_episodes(&root.join("train"))?, valid)
        } else {
            (list_episodes(root)?, Vec::new())
        };
        if train.is_empty() && valid.is_empty() {
            return Err(Error::format(
                root,
                "dataset folder holds no episodes (N.json or N.h5)",
            ));
        }
        Ok(Dataset {
            root: root.into(),
            train,
            valid,
        })
    }

    /// Training and validation episodes; a flat dataset holds out its last 5% (at least one
    /// episode, never all) for validation.
    pub fn split(&self) -> (Vec<EpisodeEntry>, Vec<EpisodeEntry>) {
        if !self.valid.is_empty() {
            return (self.train.clone(), self.valid.clone());
        }
        let n = self.train.len();
        let held = (n / 20).max(1).min(n.saturating_sub(1));
        let (train, valid) = self.train.split_at(n - held);
        (train.to_vec(), valid.to_vec())
    }

    /// Every episode, training first.
    pub fn all(&self) -> impl Iterator<Item = &EpisodeEntry> {
        self.train.iter().chain(&self.valid)
    }
}

/// Video files that stand in for an episode's frame folder, in order of preference.
pub const VIDEO_EXTENSIONS: [&str; 6] = ["mp4", "mkv", "webm", "mov", "avi", "gif"];

/// Where an episode's frames are: its folder `N/` when there is one, else the first video
/// file `N.EXT` of [`VIDEO_EXTENSIONS`], else the (absent) folder.
pub fn episode_frames(episode_path: &Path) -> PathBuf {
    let folder = episode::frames_dir(episode_path);
    if folder.is_dir() {
        return folder;
    }
    VIDEO_EXTENSIONS
        .iter()
        .map(|ext| episode_path.with_extension(ext))
        .find(|p| p.is_file())
        .unwrap_or(folder)
}

/// The episodes directly inside `dir`, by index.
pub fn list_episodes(dir: &Path) -> Result<Vec<EpisodeEntry>> {
    let mut found: std::collections::BTreeMap<usize, PathBuf> = Default::default();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        let ext = path.extension().and_then(|e| e.to_str());
        if !matches!(ext, Some("json" | "h5")) || !path.is_file() {
            continue;
        }
        let Some(index) = path
            .file_stem()
            .and_then(|s| s.to_str())
            .and_then(|s| s.parse::<usize>().ok())
        else {
            continue;
        };
        let slot = found.entry(index).or_insert_with(|| path.clone());
        if ext == Some("json") {
            *slot = path;
        }
    }
    Ok(found
        .into_iter()
        .map(|(index, path)| EpisodeEntry {
            index,
            frames: episode_frames(&path),
            path,
        })
        .collect())
}
