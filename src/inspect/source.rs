//! Where an inspected episode comes from: a video (a frame folder, an animated GIF, a video
//! file), or a fresh simulation. A frame folder `DIR/N` of a dataset (vcdn's or the
//! reference's) brings its episode `DIR/N.json` or `DIR/N.h5` along, so that the forces are
//! known and results can be compared with the truth; a simulation also keeps the scene it
//! started from, so that counterfactuals can be re-simulated.

use std::path::{Path, PathBuf};

use image::RgbImage;

use crate::data::cloth::{is_cloth_episode, ClothEpisode};
use crate::data::episode::Episode;
use crate::data::video::Video;
use crate::error::{Error, Result};
use crate::sim::cloth::ClothConfig;
use crate::sim::cloth_render::render_cloth;
use crate::sim::multibody::{simulate_with_scene, MultiBodyConfig, Scene};
use crate::sim::render::{render_frame, View};

/// The simulated worlds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum World {
    /// Multi-Body: balls joined by springs and rods (rapier2d); a true graph.
    #[default]
    Ball,
    /// Fabric: a garment dragged on a table; the drags are the actions, no true graph.
    Cloth,
}

/// What to inspect.
#[derive(Debug, Clone, PartialEq)]
pub enum SourceSpec {
    /// A frame folder, an animated GIF, or a video file (through ffmpeg).
    Video(PathBuf),
    /// A fresh episode of `world`.
    Simulated(SimulationSpec),
}

/// A fresh episode to simulate.
#[derive(Debug, Clone, PartialEq)]
pub struct SimulationSpec {
    /// Which world to simulate.
    pub world: World,
    /// Seed of the episode's random stream (the same seed gives the same episode).
    pub seed: u64,
    /// Balls (Multi-Body only).
    pub balls: usize,
    /// Frames to simulate.
    pub frames: usize,
    /// Frame side in pixels.
    pub size: u32,
}

impl Default for SimulationSpec {
    /// The demo's episode: 5 balls, 150 frames of 110 pixels (the reference's frame size).
    fn default() -> Self {
        SimulationSpec {
            world: World::Ball,
            seed: 0,
            balls: 5,
            frames: 150,
            size: 110,
        }
    }
}

/// A Multi-Body world as simulated here: what a counterfactual re-simulation starts from.
#[derive(Debug, Clone)]
pub struct SimulatedWorld {
    /// The initial state the episode started from (positions, impulses, relations).
    pub scene: Scene,
    /// The configuration it was simulated with.
    pub config: MultiBodyConfig,
}

/// What is known to have happened in the episode.
#[derive(Debug, Clone)]
pub enum Truth {
    /// A Multi-Body episode: its states, forces and true graph; `world` when simulated here.
    Ball {
        /// The episode: ball states per frame, forces and true relations.
        episode: Episode,
        /// How world coordinates map to the frames' pixels.
        view: View,
        /// What it was simulated from, when simulated here (`None` for a recorded episode).
        world: Option<SimulatedWorld>,
    },
    /// A Fabric episode: its particles and drags (no true graph).
    Cloth(ClothEpisode),
}

/// An episode to inspect: its frames and what is known of it.
pub struct Source {
    /// How to name it to a user.
    pub name: String,
    /// Every frame, in order, RGB, all of one size.
    pub frames: Vec<RgbImage>,
    /// What is known to have happened (`None` for a plain video).
    pub truth: Option<Truth>,
}

impl Source {
    /// Opens the video or runs the simulation.
    pub fn open(spec: &SourceSpec) -> Result<Self> {
        match spec {
            SourceSpec::Video(path) => Self::video(path),
            SourceSpec::Simulated(sim) => Self::simulate(sim),
        }
    }

    /// A video; a dataset's frame folder comes with its episode.
    pub fn video(path: &Path) -> Result<Self> {
        let video = Video::open(path)?;
        let truth = if path.is_dir() {
            episode_beside(path, video.size().0)?
        } else {
            None
        };
        Ok(Source {
            name: path.display().to_string(),
            frames: video.frames,
            truth,
        })
    }

    /// A fresh episode.
    pub fn simulate(spec: &SimulationSpec) -> Result<Self> {
        let sides = crate::data::video::FRAME_SIDES;
        if !sides.contains(&spec.size) {
            return Err(Error::invalid(format!(
                "frames of {} pixels: give a size from {} to {}",
                spec.size,
                sides.start(),
                sides.end()
            )));
        }
        crate::io::check_memory(
            spec.frames as f64 * (spec.size as f64).powi(2) * 3.0,
            &format!(
                "{} frames of {}x{} pixels",
                spec.frames, spec.size, spec.size
            ),
        )?;
        match spec.world {
            World::Cloth => {
                let config = ClothConfig {
                    num_frames: spec.frames,
                    ..Default::default()
                };
                let episode = crate::sim::cloth::simulate(&config, spec.seed)?;
                let frames = (0..episode.num_frames())
                    .map(|t| render_cloth(&episode, t, spec.size))
                    .collect();
                Ok(Source {
                    name: format!(
                        "simulated cloth episode (seed {}, {:?})",
                        spec.seed, episode.garment.kind
                    )
                    .to_lowercase(),
                    frames,
                    truth: Some(Truth::Cloth(episode)),
                })
            }
            World::Ball => {
                let config = MultiBodyConfig {
                    num_balls: spec.balls,
                    num_frames: spec.frames,
                    ..Default::default()
                };
                let (scene, episode) = simulate_with_scene(&config, spec.seed)?;
                let view = View::new(spec.size);
                let frames = (0..episode.num_frames())
                    .map(|t| render_frame(&episode.positions(t), episode.radius, view))
                    .collect();
                Ok(Source {
                    name: format!(
                        "simulated Multi-Body episode (seed {}, {} balls)",
                        spec.seed, spec.balls
                    ),
                    frames,
                    truth: Some(Truth::Ball {
                        episode,
                        view,
                        world: Some(SimulatedWorld { scene, config }),
                    }),
                })
            }
        }
    }

    /// The Multi-Body ground truth, when the source has one.
    pub fn ball_truth(&self) -> Option<(&Episode, View)> {
        match &self.truth {
            Some(Truth::Ball { episode, view, .. }) => Some((episode, *view)),
            _ => None,
        }
    }

    /// Seconds per frame (the Multi-Body world's 1/50 s where unknown).
    pub fn dt_secs(&self) -> f64 {
        match &self.truth {
            Some(Truth::Ball { episode, .. }) => episode.dt_secs,
            Some(Truth::Cloth(c)) => c.dt_secs,
            None => crate::sim::multibody::MultiBodyConfig::default().dt_secs,
        }
    }
}

/// The episode whose frames `folder` holds (`DIR/N` beside `DIR/N.json` or `DIR/N.h5`), if
/// any; frames `width` pixels wide.
fn episode_beside(folder: &Path, width: u32) -> Result<Option<Truth>> {
    let (Some(parent), Some(name)) = (folder.parent(), folder.file_name()) else {
        return Ok(None);
    };
    let name = name.to_string_lossy();
    let json = parent.join(format!("{name}.json"));
    if is_cloth_episode(&json) {
        return Ok(Some(Truth::Cloth(ClothEpisode::read(&json)?)));
    }
    let h5 = parent.join(format!("{name}.h5"));
    let path = match (json.is_file(), h5.is_file()) {
        (true, _) => json,
        (false, true) => h5,
        (false, false) => return Ok(None),
    };
    let episode = Episode::read(&path)?;
    if width == 0 {
        return Err(Error::format(folder, "frames of width 0"));
    }
    Ok(Some(Truth::Ball {
        episode,
        view: View::new(width),
        world: None,
    }))
}
