//! Dataset generation: simulate, render and write many episodes in parallel, in the
//! reference's dataset layout (`OUT/N/fig_T.png`, `OUT/N.json`), plus `OUT/manifest.json`.
//!
//! Every episode has its own random stream, derived from the dataset seed and the episode
//! index, so the output is byte-identical whatever the number of threads. The folder is
//! assembled under a temporary name beside `OUT` and renamed into place at the end, so a
//! failure (or Ctrl-C) never leaves a half-written dataset under the requested name.

use std::path::{Path, PathBuf};

use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::cloth::{self, ClothConfig};
use super::cloth_render::render_cloth;
use super::multibody::{self, MultiBodyConfig};
use super::render::{self, View};
use crate::data::episode::Episode;
use crate::error::{Error, Result};
use crate::io::{encode_png, write_file, StagingDir};

/// What to generate.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct GenerateOptions {
    /// The world every episode is drawn from.
    pub config: MultiBodyConfig,
    /// Episodes to generate (at least 1).
    pub episodes: usize,
    /// Dataset seed; episode `N` is simulated with [`episode_seed`]`(seed, N)`.
    pub seed: u64,
    /// Frame size in pixels (square).
    pub size: u32,
    /// Fraction of episodes written to `valid/` (the rest to `train/`); 0 writes a flat folder.
    pub valid_fraction: f64,
}

/// What was generated, written as `manifest.json` (`O`: the environment's options).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest<O = GenerateOptions> {
    /// The program that wrote the dataset, `vcdn VERSION`.
    pub generator: String,
    /// The world: `ball` (Multi-Body) or `cloth` (Fabric).
    pub env: String,
    /// The options it was generated with, which regenerate it byte for byte.
    pub options: O,
    /// Episode indices per split folder (`"."` for a flat dataset).
    pub splits: Vec<(String, Vec<usize>)>,
    /// Frames over all episodes.
    pub num_frames_total: usize,
}

/// The random seed of episode `index` of a dataset with seed `seed` (SplitMix64 mixing, so
/// neighbouring seeds and indices give unrelated streams).
pub fn episode_seed(seed: u64, index: usize) -> u64 {
    let mut z = seed
        ^ (index as u64)
            .wrapping_mul(0x9E37_79B9_7F4A_7C15)
            .wrapping_add(0x632B_E59B_D9B4_E019);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// Renders every frame of `episode` into `dir` as `fig_T.png` (the folder must exist).
pub fn write_frames(episode: &Episode, dir: &Path, view: View) -> Result<()> {
    for t in 0..episode.num_frames() {
        let img = render::render_frame(&episode.positions(t), episode.radius, view);
        write_file(&dir.join(format!("fig_{t}.png")), &encode_png(&img))?;
    }
    Ok(())
}

/// Writes episode `index` (JSON and frames) into `dir`.
pub fn write_episode(episode: &Episode, dir: &Path, index: usize, view: View) -> Result<()> {
    let frames = dir.join(index.to_string());
    std::fs::create_dir_all(&frames).map_err(|e| Error::io(&frames, e))?;
    write_frames(episode, &frames, view)?;
    write_file(&dir.join(format!("{index}.json")), &episode.to_json())
}

impl GenerateOptions {
    /// Checks the options.
    pub fn validate(&self) -> Result<()> {
        self.config.validate()?;
        validate_common(self.episodes, self.size, self.valid_fraction)
    }

    /// Split folder and index of every episode: the last `valid_fraction` go to `valid/`.
    pub fn splits(&self) -> Vec<(String, Vec<usize>)> {
        split_indices(self.episodes, self.valid_fraction)
    }
}

/// Split folder and index of each of `episodes` episodes: the last `valid_fraction` go to
/// `valid/`, the rest to `train/`; 0 keeps them all in one flat folder (`"."`).
pub fn split_indices(episodes: usize, valid_fraction: f64) -> Vec<(String, Vec<usize>)> {
    if valid_fraction == 0.0 {
        return vec![(".".into(), (0..episodes).collect())];
    }
    let num_valid = ((episodes as f64 * valid_fraction).round() as usize).clamp(1, episodes);
    let num_train = episodes - num_valid;
    vec![
        ("train".into(), (0..num_train).collect()),
        ("valid".into(), (num_train..episodes).collect()),
    ]
}

/// The most episodes one dataset may hold.
pub const MAX_EPISODES: usize = 1_000_000;

/// Checks what every environment's generation needs.
fn validate_common(episodes: usize, size: u32, valid_fraction: f64) -> Result<()> {
    if episodes == 0 {
        return Err(Error::invalid("at least 1 episode is needed, got 0"));
    }
    if !crate::data::video::FRAME_SIDES.contains(&size) {
        return Err(Error::invalid(format!(
            "frame size must be {} to {} pixels, got {size}",
            crate::data::video::FRAME_SIDES.start(),
            crate::data::video::FRAME_SIDES.end()
        )));
    }
    if episodes > MAX_EPISODES {
        return Err(Error::invalid(format!(
            "at most {MAX_EPISODES} episodes, got {episodes}"
        )));
    }
    if !(0.0..1.0).contains(&valid_fraction) {
        return Err(Error::invalid(format!(
            "validation fraction must be in [0, 1), got {valid_fraction}"
        )));
    }
    Ok(())
}

/// Runs `write(dir, index)` for every episode of `splits` in parallel inside a staging
/// folder for `out`, writes `manifest` beside them and moves the folder into place.
fn generate_episodes<O: Serialize>(
    out: &Path,
    overwrite: bool,
    manifest: &Manifest<O>,
    on_episode: &(dyn Fn() + Sync),
    write: &(dyn Fn(&Path, usize) -> Result<()> + Sync),
) -> Result<()> {
    let staging = StagingDir::new(out, overwrite)?;
    let root = staging.path();
    let jobs: Vec<(PathBuf, usize)> = manifest
        .splits
        .iter()
        .flat_map(|(name, ids)| ids.iter().map(move |&i| (root.join(name), i)))
        .collect();
    for (name, _) in &manifest.splits {
        let dir = root.join(name);
        std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    }
    jobs.par_iter().try_for_each(|(dir, index)| -> Result<()> {
        crate::interrupt::check()?;
        write(dir, *index)?;
        on_episode();
        Ok(())
    })?;
    let json = serde_json::to_vec_pretty(manifest).expect("manifest serialisation");
    write_file(&root.join("manifest.json"), &json)?;
    staging.commit()
}

/// Generates the dataset into `out`. `on_episode` is called after each finished episode
/// (from worker threads), e.g. to advance a progress bar. With `overwrite`, an existing
/// `out` is replaced once the new one is complete; otherwise it must be absent or empty.
pub fn generate(
    out: &Path,
    opts: &GenerateOptions,
    overwrite: bool,
    on_episode: &(dyn Fn() + Sync),
) -> Result<Manifest> {
    opts.validate()?;
    let view = View::new(opts.size);
    let manifest = Manifest {
        generator: format!("vcdn {}", env!("CARGO_PKG_VERSION")),
        env: "ball".into(),
        options: opts.clone(),
        splits: opts.splits(),
        num_frames_total: opts.episodes * opts.config.num_frames,
    };
    generate_episodes(out, overwrite, &manifest, on_episode, &|dir, index| {
        let episode = multibody::simulate(&opts.config, episode_seed(opts.seed, index))?;
        write_episode(&episode, dir, index, view)
    })?;
    Ok(manifest)
}

/// What to generate in the Fabric world.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClothGenerateOptions {
    /// The Fabric world every episode is drawn from.
    pub config: ClothConfig,
    /// Episodes to generate (at least 1).
    pub episodes: usize,
    /// Dataset seed; episode `N` is simulated with [`episode_seed`]`(seed, N)`.
    pub seed: u64,
    /// Frame size in pixels (square).
    pub size: u32,
    /// Fraction of episodes written to `valid/` (the rest to `train/`); 0 writes a flat folder.
    pub valid_fraction: f64,
}

/// Generates a Fabric dataset into `out`: `N/fig_T.png` frames and `N.json` (particle
/// positions, control actions, garment and stiffness), as [`generate`] does for Multi-Body.
pub fn generate_cloth(
    out: &Path,
    opts: &ClothGenerateOptions,
    overwrite: bool,
    on_episode: &(dyn Fn() + Sync),
) -> Result<Manifest<ClothGenerateOptions>> {
    opts.config.validate()?;
    validate_common(opts.episodes, opts.size, opts.valid_fraction)?;
    let manifest = Manifest {
        generator: format!("vcdn {}", env!("CARGO_PKG_VERSION")),
        env: "cloth".into(),
        options: opts.clone(),
        splits: split_indices(opts.episodes, opts.valid_fraction),
        num_frames_total: opts.episodes * opts.config.num_frames,
    };
    generate_episodes(out, overwrite, &manifest, on_episode, &|dir, index| {
        let episode = cloth::simulate(&opts.config, episode_seed(opts.seed, index))?;
        let frames = dir.join(index.to_string());
        std::fs::create_dir_all(&frames).map_err(|e| Error::io(&frames, e))?;
        for t in 0..episode.num_frames() {
            let img = render_cloth(&episode, t, opts.size);
            write_file(&frames.join(format!("fig_{t}.png")), &encode_png(&img))?;
        }
        write_file(&dir.join(format!("{index}.json")), &episode.to_json())
    })?;
    Ok(manifest)
}
