//! Frames of a dataset held in memory at model resolution, as bytes (`[3, S, S]` per frame,
//! channel-major), so that tens of thousands fit and batches are assembled without decoding.

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use crate::data::dataset::EpisodeEntry;
use crate::data::video;
use crate::error::{Error, Result};
use crate::model::perception::{model_bytes, normalise_byte};

/// Frames of several episodes.
pub struct FrameBank {
    /// Side of every frame in pixels (the model input size `S`).
    pub size: usize,
    /// `frames[k]` holds `3 * size * size` bytes.
    pub frames: Vec<Vec<u8>>,
    /// `(first frame, number of frames)` of each episode.
    pub episodes: Vec<(usize, usize)>,
}

impl FrameBank {
    /// Loads up to `max_frames` frames (evenly spaced) of every episode's frame folder.
    pub fn load(entries: &[EpisodeEntry], size: usize, max_frames: Option<usize>) -> Result<Self> {
        let counts: Vec<usize> = entries
            .iter()
            .map(|e| video::frame_files(&e.frames).map(|f| f.len()))
            .collect::<Result<_>>()?;
        let total: usize = counts
            .iter()
            .map(|&n| max_frames.map_or(n, |m| m.min(n)))
            .sum();
        crate::io::check_memory(
            total as f64 * (3 * size * size) as f64,
            &format!("keeping {total} frames of {size}x{size} in memory"),
        )?;
        let per_episode: Vec<Vec<Vec<u8>>> = entries
            .par_iter()
            .map(|e| -> Result<Vec<Vec<u8>>> {
                let files = video::frame_files(&e.frames)?;
                if files.is_empty() {
                    return Err(Error::format(&e.frames, "episode has no frames"));
                }
                let picked: Vec<&std::path::PathBuf> = match max_frames {
                    Some(m) if m < files.len() => {
                        (0..m).map(|k| &files[k * files.len() / m]).collect()
                    }
                    _ => files.iter().collect(),
                };
                picked
                    .into_iter()
                    .map(|f| Ok(model_bytes(&video::load_image(f)?, size)))
                    .collect()
            })
            .collect::<Result<_>>()?;
        Ok(Self::from_episodes(per_episode, size))
    }

    fn from_episodes(per_episode: Vec<Vec<Vec<u8>>>, size: usize) -> Self {
        let mut frames = Vec::new();
        let mut episodes = Vec::new();
        for ep in per_episode {
            episodes.push((frames.len(), ep.len()));
            frames.extend(ep);
        }
        FrameBank {
            size,
            frames,
            episodes,
        }
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether there are no frames.
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// Model input `[B, 3, S, S]` in [-1, 1] for frame indices `ids`.
    pub fn batch(&self, ids: &[usize], device: &Device) -> candle_core::Result<Tensor> {
        let n = 3 * self.size * self.size;
        let mut data = Vec::with_capacity(ids.len() * n);
        for &i in ids {
            data.extend(self.frames[i].iter().copied().map(normalise_byte));
        }
        Tensor::from_vec(data, (ids.len(), 3, self.size, self.size), device)
    }
}
