//! Frames of a dataset held in memory at model resolution, as bytes (`[3, S, S]` per frame,
//! channel-major), so that tens of thousands fit and batches are assembled without decoding.

use candle_core::{Device, Tensor};
use rayon::prelude::*;

use image::RgbImage;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::codec::{degrade, Degradation};
use crate::data::dataset::EpisodeEntry;
use crate::data::video::{self, Video};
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
    /// Loads up to `max_frames` frames (evenly spaced) of every episode's frames (a frame
    /// folder or a video file). With `codec_seed`, every episode enters twice: as it is and as
    /// a lossy-video copy (see [`super::codec`]), each frame degraded at its own resolution by
    /// a draw from the seed and the episode's index, so half of the training pairs look like
    /// compressed recordings.
    pub fn load(
        entries: &[EpisodeEntry],
        size: usize,
        max_frames: Option<usize>,
        codec_seed: Option<u64>,
    ) -> Result<Self> {
        let counts: Vec<usize> = entries
            .iter()
            .map(|e| frame_count(&e.frames))
            .collect::<Result<_>>()?;
        let copies = if codec_seed.is_some() { 2 } else { 1 };
        let total: usize = counts
            .iter()
            .map(|&n| max_frames.map_or(n, |m| m.min(n)) * copies)
            .sum();
        crate::io::check_memory(
            total as f64 * (3 * size * size) as f64,
            &format!("keeping {total} frames of {size}x{size} in memory"),
        )?;
        let per_episode: Vec<Vec<Vec<Vec<u8>>>> = entries
            .par_iter()
            .map(|e| -> Result<Vec<Vec<Vec<u8>>>> {
                let frames = episode_frames(&e.frames, max_frames)?;
                let mut out = vec![frames.iter().map(|f| model_bytes(f, size)).collect()];
                if let Some(seed) = codec_seed {
                    let mut rng = ChaCha8Rng::seed_from_u64(
                        seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ e.index as u64,
                    );
                    out.push(
                        frames
                            .iter()
                            .map(|f| model_bytes(&degrade(f, Degradation::draw(&mut rng)), size))
                            .collect(),
                    );
                }
                Ok(out)
            })
            .collect::<Result<_>>()?;
        // Clean episodes first, then their degraded copies.
        let (mut clean, mut degraded) = (Vec::new(), Vec::new());
        for ep in per_episode {
            let mut copies = ep.into_iter();
            clean.extend(copies.next());
            degraded.extend(copies.next());
        }
        clean.extend(degraded);
        Ok(Self::from_episodes(clean, size))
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

/// Number of frames of an episode's frame folder or video file.
fn frame_count(frames: &std::path::Path) -> Result<usize> {
    if frames.is_dir() {
        video::frame_files(frames).map(|f| f.len())
    } else {
        Video::open(frames).map(|v| v.len())
    }
}

/// Up to `max` frames (evenly spaced) of an episode's frame folder or video file.
fn episode_frames(frames: &std::path::Path, max: Option<usize>) -> Result<Vec<RgbImage>> {
    let pick = |n: usize| -> Vec<usize> {
        match max {
            Some(m) if m < n => (0..m).map(|k| k * n / m).collect(),
            _ => (0..n).collect(),
        }
    };
    if frames.is_dir() {
        let files = video::frame_files(frames)?;
        if files.is_empty() {
            return Err(Error::format(frames, "episode has no frames"));
        }
        pick(files.len())
            .into_iter()
            .map(|k| video::load_image(&files[k]))
            .collect()
    } else {
        let mut video = Video::open(frames)?;
        let picked = pick(video.len());
        Ok(picked
            .into_iter()
            .map(|k| std::mem::take(&mut video.frames[k]))
            .collect())
    }
}
