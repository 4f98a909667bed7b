//! Where an inspection command's episode comes from: a video (frames only), or a fresh
//! simulation (frames plus the ground truth and the scene, so that counterfactuals can be
//! re-simulated).

use std::path::PathBuf;

use anyhow::bail;
use clap::Args;
use image::RgbImage;

use crate::data::cloth::{is_cloth_episode, ClothEpisode};
use crate::data::episode::Episode;
use crate::data::video::Video;
use crate::sim::cloth::ClothConfig;
use crate::sim::cloth_render::render_cloth;
use crate::sim::multibody::{simulate_with_scene, MultiBodyConfig, Scene};
use crate::sim::render::{render_frame, View};

/// `--video PATH` or `--simulate [--seed S] [--balls N] [--frames T]`.
#[derive(Debug, Clone, Args)]
pub struct SourceArgs {
    /// Video to inspect: a frame folder, an animated GIF, or a video file (through ffmpeg).
    #[arg(long, conflicts_with = "simulate")]
    pub video: Option<PathBuf>,
    /// Simulate a fresh Multi-Body episode instead (ground truth included).
    #[arg(long)]
    pub simulate: bool,
    /// Seed of the simulated episode.
    #[arg(long, default_value_t = 0, requires = "simulate")]
    pub seed: u64,
    /// Balls of the simulated episode.
    #[arg(long, default_value_t = 5, requires = "simulate")]
    pub balls: usize,
    /// Frames of the simulated episode.
    #[arg(long, default_value_t = 150, requires = "simulate")]
    pub sim_frames: usize,
    /// Frame size of the simulated episode (pixels).
    #[arg(long, default_value_t = 110, requires = "simulate")]
    pub size: u32,
    /// World of the simulated episode: ball (Multi-Body, with ground truth and
    /// re-simulated counterfactuals) or cloth (a garment dragged on a table; the drags are
    /// the actions).
    #[arg(long, default_value = "ball", value_parser = ["ball", "cloth"], requires = "simulate")]
    pub env: String,
}

/// A simulated episode's truth: what happened, the scene it started from and its world.
pub struct SimulatedTruth {
    pub episode: Episode,
    pub scene: Scene,
    pub config: MultiBodyConfig,
    pub view: View,
}

/// An episode to inspect.
pub struct Source {
    pub name: String,
    pub frames: Vec<RgbImage>,
    pub truth: Option<SimulatedTruth>,
    /// For a frame folder `DIR/N` of a vcdn cloth dataset: its episode `DIR/N.json` (the
    /// drag actions).
    pub cloth: Option<ClothEpisode>,
}

/// The cloth episode whose frames `folder` holds (`DIR/N` beside `DIR/N.json`), if any.
fn cloth_episode_of(folder: &std::path::Path) -> anyhow::Result<Option<ClothEpisode>> {
    let (Some(parent), Some(name)) = (folder.parent(), folder.file_name()) else {
        return Ok(None);
    };
    let json = parent.join(format!("{}.json", name.to_string_lossy()));
    if !is_cloth_episode(&json) {
        return Ok(None);
    }
    Ok(Some(ClothEpisode::read(&json)?))
}

impl SourceArgs {
    /// Opens the video or runs the simulation.
    pub fn open(&self) -> anyhow::Result<Source> {
        match (&self.video, self.simulate) {
            (Some(path), _) => {
                let video = Video::open(path)?;
                let cloth = if path.is_dir() {
                    cloth_episode_of(path)?
                } else {
                    None
                };
                Ok(Source {
                    name: path.display().to_string(),
                    frames: video.frames,
                    truth: None,
                    cloth,
                })
            }
            (None, true) if self.env == "cloth" => {
                let config = ClothConfig {
                    num_frames: self.sim_frames,
                    ..Default::default()
                };
                let episode = crate::sim::cloth::simulate(&config, self.seed)?;
                let frames = (0..episode.num_frames())
                    .map(|t| render_cloth(&episode, t, self.size))
                    .collect();
                Ok(Source {
                    name: format!(
                        "simulated cloth episode (seed {}, {:?})",
                        self.seed, episode.garment.kind
                    )
                    .to_lowercase(),
                    frames,
                    truth: None,
                    cloth: Some(episode),
                })
            }
            (None, true) => {
                let config = MultiBodyConfig {
                    num_balls: self.balls,
                    num_frames: self.sim_frames,
                    ..Default::default()
                };
                let (scene, episode) = simulate_with_scene(&config, self.seed)?;
                let view = View::new(self.size);
                let frames = (0..episode.num_frames())
                    .map(|t| render_frame(&episode.positions(t), episode.radius, view))
                    .collect();
                Ok(Source {
                    name: format!(
                        "simulated Multi-Body episode (seed {}, {} balls)",
                        self.seed, self.balls
                    ),
                    frames,
                    cloth: None,
                    truth: Some(SimulatedTruth {
                        episode,
                        scene,
                        config,
                        view,
                    }),
                })
            }
            (None, false) => bail!("give a source: --video PATH or --simulate"),
        }
    }
}
