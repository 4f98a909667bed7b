//! Does a wrong relation change the motion? For every pair that `vcdn eval` got wrong from the
//! true positions, the episode is simulated again by rapier from the same scene and forces,
//! every other relation as it was and that pair's relation replaced by the inferred one (kind
//! and length), and the balls' displacement from the recorded motion is printed: RMS and
//! largest over the observed frames (world units). A wrong pair that barely moves the balls is
//! one no method could get right from these frames; one that moves them far is the model's
//! error. For scale, the median RMS displacement of the recorded relations with ball 0 started
//! `NUDGE` world units to the right is printed last (how much the motion amplifies a tiny
//! difference).
//!
//! ```sh
//! vcdn eval --checkpoint checkpoints/ball-multi --data data/ball_b8_88 --frames 100 \
//!     --counterfactuals 0 --json eval.json
//! cargo run --release --example pair_influence -- data/ball_b8_88 eval.json 100 0.1
//! ```
//!
//! DATA must be a dataset of `vcdn simulate` (its manifest regenerates the scenes), and
//! EVAL.json its `vcdn eval --json` report, as the main data or one `--extrapolate` set: the
//! pairs read are those of the true positions (keypoint `k` is ball `k` there).

use anyhow::{anyhow, bail, Context};
use glam::DVec2;
use serde_json::Value;
use vcdn::data::dataset::list_episodes;
use vcdn::data::episode::Episode;
use vcdn::data::relation::{pair_index, Relation, RelationKind};
use vcdn::eval::counterfactual::{known_worlds, KnownWorld};
use vcdn::sim::multibody::{resimulate_edited, MultiBodyConfig, Scene};
use vcdn::stats::quartiles;

/// Keypoint units to world units (the dynamics' coordinates are world / 80).
const WORLD_PER_KEYPOINT: f64 = 80.0;

/// Steps of each scored window (the shipped refinement's rollout).
const WINDOW: usize = 5;

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let [data, report, frames, nudge] = args.as_slice() else {
        bail!("usage: pair_influence DATA EVAL.json FRAMES NUDGE");
    };
    let data = std::path::Path::new(data);
    let frames: usize = frames.parse().context("FRAMES: a frame count")?;
    let nudge: f64 = nudge.parse().context("NUDGE: world units")?;
    let report: Value = serde_json::from_slice(
        &std::fs::read(report).with_context(|| format!("reading {report}"))?,
    )
    .with_context(|| format!("{report} is not JSON"))?;
    let episodes = true_position_episodes(&report, data)?;
    let entries = list_episodes(data)?;
    let worlds = known_worlds(data, &entries).map_err(|e| anyhow!(e))?;

    println!("episode i j truth inferred rms_displacement max_displacement window_displacement");
    let mut nudged = Vec::new();
    for result in episodes {
        let index = episode_index(&result["episode"])?;
        let Some(Some(world)) = entries
            .iter()
            .position(|e| e.index == index)
            .map(|k| &worlds[k])
        else {
            continue;
        };
        let mut scene = world.scene.clone();
        let Some(first) = scene.positions.first_mut() else {
            continue;
        };
        first.x += nudge;
        nudged.push(displacement(world, &scene, &world.episode.relations, frames)?.0);
        let windows = Windows::new(world, frames)?;
        for pair in result["pairs"].as_array().into_iter().flatten() {
            let field = |k: &str| pair[k].as_str().ok_or_else(|| anyhow!("a pair has no {k}"));
            let (truth, inferred) = (field("truth")?, field("inferred")?);
            if truth == inferred {
                continue;
            }
            let node = |k: &str| {
                pair[k]
                    .as_u64()
                    .map(|v| v as usize)
                    .ok_or_else(|| anyhow!("a pair has no {k}"))
            };
            let (i, j) = (node("i")?, node("j")?);
            let kind = RelationKind::from_name(inferred)?;
            let mut relations = world.episode.relations.clone();
            let Some(slot) = (i > j)
                .then(|| relations.get_mut(pair_index(i, j)))
                .flatten()
            else {
                bail!("episode {index} has no pair {i}-{j}");
            };
            *slot = Relation {
                i,
                j,
                kind,
                param: match kind {
                    RelationKind::None => 0.0,
                    _ => pair["param"].as_f64().unwrap_or(0.0) * WORLD_PER_KEYPOINT,
                },
            };
            let (rms, max) = displacement(world, &world.scene, &relations, frames)?;
            let local = windows.displacement(world, &relations)?;
            println!("{index} {i} {j} {truth} {inferred} {rms:.3} {max:.3} {local:.4}");
        }
    }
    if !nudged.is_empty() {
        let median = quartiles(&nudged)[1];
        println!(
            "# ball 0 started {nudge} world units over, recorded relations: median RMS displacement {median:.3} over {} episodes",
            nudged.len()
        );
    }
    Ok(())
}

/// The per-episode results of the true positions in `report` for `data`: its main report or
/// the `--extrapolate` set of that folder.
fn true_position_episodes<'a>(
    report: &'a Value,
    data: &std::path::Path,
) -> anyhow::Result<&'a Vec<Value>> {
    let name = data
        .file_name()
        .and_then(|n| n.to_str())
        .ok_or_else(|| anyhow!("{} has no folder name", data.display()))?;
    // An extrapolation set's `report` is of the true positions (`from_pixels` beside it);
    // the main report is of whatever `keypoints` says.
    let section = match report["extrapolation"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|e| e["data"].as_str().is_some_and(|d| d.ends_with(name)))
    {
        Some(set) => &set["report"],
        None if report["keypoints"].as_str() == Some("ground truth")
            && report["data"].as_str().is_some_and(|d| d.ends_with(name)) =>
        {
            &report["report"]
        }
        None => bail!("the report has no results of {name} from the true positions"),
    };
    section["per_episode"]
        .as_array()
        .ok_or_else(|| anyhow!("the report of {name} has no per-episode results"))
}

fn episode_index(v: &Value) -> anyhow::Result<usize> {
    v.as_u64()
        .map(|i| i as usize)
        .or_else(|| v.as_str().and_then(|s| s.parse().ok()))
        .ok_or_else(|| anyhow!("an episode without an index"))
}

/// The refinement's scored windows over the first `frames` frames of `world`'s episode: from
/// the recorded state at every second frame, [`WINDOW`] steps simulated with the recorded
/// forces, once under the recorded relations (the reference each edit is compared with).
struct Windows {
    config: MultiBodyConfig,
    starts: Vec<usize>,
    recorded: Vec<Episode>,
}

impl Windows {
    fn new(world: &KnownWorld, frames: usize) -> anyhow::Result<Self> {
        let mut config = world.config.clone();
        config.num_frames = WINDOW + 1;
        let last = frames
            .min(world.episode.num_frames())
            .saturating_sub(WINDOW);
        let starts: Vec<usize> = (1..last).step_by(2).collect();
        let recorded = starts
            .iter()
            .map(|&t| Self::simulate(&config, world, t, &world.episode.relations))
            .collect::<anyhow::Result<_>>()?;
        Ok(Windows {
            config,
            starts,
            recorded,
        })
    }

    /// The window from frame `t` under `relations`.
    fn simulate(
        config: &MultiBodyConfig,
        world: &KnownWorld,
        t: usize,
        relations: &[Relation],
    ) -> anyhow::Result<Episode> {
        let state = &world.episode.states[t];
        let scene = Scene {
            positions: state.iter().map(|s| DVec2::new(s[0], s[1])).collect(),
            impulses: state
                .iter()
                .map(|s| DVec2::new(s[2], s[3]) * config.mass)
                .collect(),
            relations: relations.to_vec(),
        };
        let forces = world.episode.actions[t - 1..].to_vec();
        Ok(resimulate_edited(config, &scene, &forces, 0, relations)?)
    }

    /// What the windows could see of `relations` against the recorded ones: the RMS distance
    /// of the balls at the windows' ends (world units).
    fn displacement(&self, world: &KnownWorld, relations: &[Relation]) -> anyhow::Result<f64> {
        let mut distances = Vec::new();
        for (&t, recorded) in self.starts.iter().zip(&self.recorded) {
            let edited = Self::simulate(&self.config, world, t, relations)?;
            distances.extend(ball_distances(&edited, recorded, WINDOW..WINDOW + 1));
        }
        Ok(rms(&distances))
    }
}

/// RMS and largest distance (world units) over `frames` frames between the balls of
/// `world`'s recorded episode and those of `scene` simulated under `relations`.
fn displacement(
    world: &KnownWorld,
    scene: &Scene,
    relations: &[Relation],
    frames: usize,
) -> anyhow::Result<(f64, f64)> {
    let mut config = world.config.clone();
    config.num_frames = frames.min(world.episode.num_frames());
    let again = resimulate_edited(&config, scene, &world.episode.actions, 0, relations)?;
    let distances = ball_distances(&again, &world.episode, 0..config.num_frames);
    Ok((
        rms(&distances),
        distances.iter().copied().fold(0.0, f64::max),
    ))
}

/// The distance of every ball of `a` from the same ball of `b`, frame by frame over `frames`.
fn ball_distances(a: &Episode, b: &Episode, frames: std::ops::Range<usize>) -> Vec<f64> {
    frames
        .flat_map(|t| {
            a.positions(t)
                .into_iter()
                .zip(b.positions(t))
                .map(|(p, q)| (p[0] - q[0]).hypot(p[1] - q[1]))
        })
        .collect()
}

fn rms(v: &[f64]) -> f64 {
    (v.iter().map(|d| d * d).sum::<f64>() / v.len().max(1) as f64).sqrt()
}
