//! `vcdn simulate`: generate a Multi-Body dataset.

use std::path::PathBuf;

use anyhow::{bail, Context as _};
use clap::Args;

use super::common::{progress, ranges, RecordingArgs};
use crate::data::cloth::GarmentKind;
use crate::data::episode::Episode;
use crate::sim::cloth::ClothConfig;
use crate::sim::forces::Actuated;
use crate::sim::generate::{self, ClothGenerateOptions, GenerateOptions};
use crate::sim::multibody::MultiBodyConfig;
use crate::sim::render::View;
use crate::viz;

/// Arguments of `vcdn simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Environment to simulate: ball (Multi-Body) or cloth (Fabric: shirts, pants, towels).
    #[arg(long, default_value = "ball")]
    pub env: String,
    /// Number of episodes.
    #[arg(long, default_value_t = 1, value_parser = ranges::count(1, crate::sim::generate::MAX_EPISODES as u64))]
    pub episodes: usize,
    /// Frames per episode (default: 500 for ball, 300 for cloth, as the reference).
    #[arg(long, value_parser = ranges::count(1, crate::sim::multibody::MAX_FRAMES as u64))]
    pub frames: Option<usize>,
    /// Balls per episode.
    #[arg(long, default_value_t = 5, value_parser = ranges::count(2, crate::sim::multibody::MAX_BALLS as u64))]
    pub balls: usize,
    /// Dataset seed; the same arguments and seed give byte-identical files.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Frame size in pixels (square; default 110 for ball, the reference's, and 64 for
    /// cloth, the model's input).
    #[arg(long, value_parser = ranges::frame_size())]
    pub size: Option<u32>,
    /// Cloth: garments to draw from, comma-separated.
    #[arg(
        long,
        value_enum,
        value_delimiter = ',',
        default_value = "shirt,pants,towel"
    )]
    pub garments: Vec<GarmentKind>,
    /// Cloth: a new control point is dragged every this many frames.
    #[arg(long, default_value_t = 5, value_parser = ranges::count(1, 1000))]
    pub drag_every: usize,
    /// Output folder (must be absent or empty, unless --overwrite).
    #[arg(long)]
    pub out: PathBuf,
    /// Replace an existing output folder once the new one is complete.
    #[arg(long)]
    pub overwrite: bool,
    /// Probabilities of none, spring and rod for each pair, comma-separated; they sum to 1.
    #[arg(
        long,
        value_name = "NONE,SPRING,ROD",
        default_value = "0.333333333333,0.333333333333,0.333333333334"
    )]
    pub relation_probs: String,
    /// Spring stiffness.
    #[arg(long, default_value_t = 20.0, value_parser = ranges::positive(1e4))]
    pub stiffness: f64,
    /// Range of spring rest lengths, comma-separated (world units).
    #[arg(long, value_name = "MIN,MAX", default_value = "10,120")]
    pub rest_range: String,
    /// A rod keeps its pair within its initial distance +- this slack (world units).
    #[arg(long, default_value_t = 5.0, value_parser = ranges::number(0.0, crate::data::relation::MAX_LENGTH))]
    pub rod_slack: f64,
    /// Which balls receive the random force: first (ball 0, as the reference's released data), all, none.
    #[arg(long, value_enum, default_value_t = Actuated::First)]
    pub actuated: Actuated,
    /// Turn the soft boundary off.
    #[arg(long)]
    pub no_boundary: bool,
    /// Fraction of episodes held out into OUT/valid (the rest into OUT/train); 0 writes a flat folder.
    #[arg(long, default_value_t = 0.0, value_parser = ranges::number(0.0, 0.99))]
    pub valid_fraction: f64,
    /// Worker threads (default: all cores).
    #[arg(long, value_parser = ranges::count(1, 1024))]
    pub threads: Option<usize>,
    /// Which episode a recording (--save/--spawn/--connect) shows.
    #[arg(long, default_value_t = 0, value_parser = ranges::count(0, crate::sim::generate::MAX_EPISODES as u64))]
    pub record_episode: usize,
    /// Where to send a Rerun recording of episode --record-episode (Multi-Body only; none by
    /// default).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// Parses `"a,b,..."` into exactly `N` numbers.
pub fn parse_list<const N: usize>(text: &str, what: &str) -> anyhow::Result<[f64; N]> {
    let values: Vec<f64> = text
        .split(',')
        .map(|s| s.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("{what}: '{text}' is not a comma-separated list of numbers"))?;
    values
        .try_into()
        .map_err(|v: Vec<f64>| anyhow::anyhow!("{what}: expected {N} numbers, got {}", v.len()))
}

impl SimulateArgs {
    /// The Fabric generation options these arguments describe.
    pub fn cloth_options(&self) -> anyhow::Result<ClothGenerateOptions> {
        let config = ClothConfig {
            num_frames: self.frames.unwrap_or(300),
            garments: self.garments.clone(),
            drag_every: self.drag_every,
            ..Default::default()
        };
        Ok(ClothGenerateOptions {
            config,
            episodes: self.episodes,
            seed: self.seed,
            size: self.size.unwrap_or(64),
            valid_fraction: self.valid_fraction,
        })
    }

    /// The Multi-Body generation options these arguments describe.
    pub fn options(&self) -> anyhow::Result<GenerateOptions> {
        if self.env != "ball" {
            bail!(
                "unknown environment '{}' (available: ball, cloth)",
                self.env
            );
        }
        let mut config = MultiBodyConfig {
            num_balls: self.balls,
            num_frames: self.frames.unwrap_or(500),
            relation_probs: parse_list::<3>(&self.relation_probs, "--relation-probs")?,
            spring_stiffness: self.stiffness,
            spring_rest_range: parse_list::<2>(&self.rest_range, "--rest-range")?,
            rod_slack: self.rod_slack,
            ..Default::default()
        };
        config.forces.actuated = self.actuated;
        config.boundary.enabled = !self.no_boundary;
        Ok(GenerateOptions {
            config,
            episodes: self.episodes,
            seed: self.seed,
            size: self.size.unwrap_or(110),
            valid_fraction: self.valid_fraction,
        })
    }
}

/// Runs `generate(on_episode)` on `--threads` workers with a progress bar, and reports the
/// throughput.
fn generate_in_pool<O>(
    args: &SimulateArgs,
    episodes: usize,
    what: &str,
    generate: impl FnOnce(&(dyn Fn() + Sync)) -> crate::error::Result<generate::Manifest<O>> + Send,
) -> anyhow::Result<generate::Manifest<O>>
where
    O: Send,
{
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(args.threads.unwrap_or(0))
        .build()
        .context("cannot start worker threads")?;
    let bar = progress(episodes as u64, "episodes");
    let started = std::time::Instant::now();
    let manifest = pool.install(|| generate(&|| bar.inc(1)))?;
    bar.finish_and_clear();
    let secs = started.elapsed().as_secs_f64();
    eprintln!(
        "wrote {episodes} {what} ({} frames, {:.0} frames/s) to {}",
        manifest.num_frames_total,
        manifest.num_frames_total as f64 / secs.max(1e-9),
        args.out.display()
    );
    Ok(manifest)
}

/// Runs `vcdn simulate --env cloth`.
fn run_cloth(args: &SimulateArgs) -> anyhow::Result<()> {
    let opts = args.cloth_options()?;
    if args.recording.sink(None).is_some() {
        bail!("--save/--spawn/--connect record Multi-Body episodes; for cloth, open the frames with `vcdn keypoints` or `vcdn rollout --video`");
    }
    generate_in_pool(args, opts.episodes, "cloth episodes", |tick| {
        generate::generate_cloth(&args.out, &opts, args.overwrite, tick)
    })?;
    Ok(())
}

/// Runs `vcdn simulate`.
pub fn run(args: SimulateArgs) -> anyhow::Result<()> {
    if args.env == "cloth" {
        return run_cloth(&args);
    }
    let opts = args.options()?;
    opts.validate()?;
    if args.record_episode >= opts.episodes {
        bail!(
            "--record-episode {} is out of range (0..{})",
            args.record_episode,
            opts.episodes
        );
    }
    let sink = args.recording.sink(None);
    let manifest = generate_in_pool(&args, opts.episodes, "episodes", |tick| {
        generate::generate(&args.out, &opts, args.overwrite, tick)
    })?;
    if let Some(sink) = sink {
        let (split, _) = manifest
            .splits
            .iter()
            .find(|(_, ids)| ids.contains(&args.record_episode))
            .context("recorded episode missing from the manifest")?;
        let dir = args.out.join(split);
        let episode_path = dir.join(format!("{}.json", args.record_episode));
        let episode = Episode::read(&episode_path)?;
        let frames = crate::data::video::read_frame_files(
            &dir.join(args.record_episode.to_string()),
            episode.num_frames(),
        )?;
        let recording = viz::recording::Recording::open(
            &sink,
            &format!(
                "simulate seed {} episode {}",
                opts.seed, args.record_episode
            ),
            viz::blueprint::ground_truth(),
        )?;
        viz::episode::log_episode(&recording.rec, &episode, &frames, View::new(opts.size))?;
        recording.finish()?;
        if let crate::viz::recording::Sink::Save(path) = &sink {
            eprintln!(
                "wrote recording {} (open it with `rerun {}`)",
                path.display(),
                path.display()
            );
        }
    }
    Ok(())
}
