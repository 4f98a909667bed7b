//! Counterfactual prediction against re-simulated truth: does the dynamics module, told that
//! one relation is different, predict the world that relation would have made?
//!
//! For every episode whose scene is known (a dataset `vcdn simulate` wrote, regenerated from
//! its manifest), random single-edge edits of the inferred graph are rolled out from the
//! evaluation's history window (graph from frames `0..G`, history `G..G+H`) and scored
//! against rapier re-simulating the same scene and forces with the edit acting from the last
//! history frame on. Each edit gives a pair of balls a relation other than its true one (so
//! the world changes), at the length the edit grammar defaults to: a changed kind starts at
//! the pair's current distance. The factual rollout under the unedited graph, against the
//! recorded truth, is the yardstick: the ratio of the mean counterfactual error to the mean
//! factual error, at the last step and over all steps.

use candle_core::Device;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::discovery::{EpisodeResult, Protocol};
use rayon::prelude::*;

use crate::data::dataset::EpisodeEntry;
use crate::data::edit::Edit;
use crate::data::episode::Episode;
use crate::data::matching::normalised_truth;
use crate::data::relation::RelationKind;
use crate::error::{Error, Result};
use crate::model::checkpoint::{fnv1a, FNV_OFFSET};
use crate::model::discovery::{rollout_track, CausalModel, PairGraph, Rollout};
use crate::model::tracks::Track;
use crate::sim::generate::{episode_seed, Manifest};
use crate::sim::multibody::{resimulate_with_edits, simulate_with_scene, MultiBodyConfig, Scene};
use crate::stats::ParamCalibration;

/// One edit of one episode.
#[derive(Debug, Clone, Serialize)]
pub struct CounterfactualCase {
    /// The episode (a dataset index `N`).
    pub episode: String,
    /// The edit, in the grammar of `vcdn counterfactual --edit` (keypoint ids).
    pub edit: String,
    /// The pair's true relation before the edit.
    pub true_relation: RelationKind,
    /// Factual rollout error at the last step (MSE, normalised units).
    pub factual_final: f64,
    /// Counterfactual rollout error at the last step, against the re-simulated truth.
    pub counterfactual_final: f64,
    /// The factual rollout's error at the last step against the re-simulated truth: what a
    /// model that ignored the edit would score.
    pub ignoring_edit_final: f64,
    /// How far the edit moved the true balls at the last step: root mean square over balls of
    /// the distance between recorded and re-simulated positions (normalised units).
    pub truth_moved_final: f64,
}

/// Counterfactual against factual error over many episodes and edits.
#[derive(Debug, Clone, Serialize)]
pub struct CounterfactualReport {
    /// Episodes with a known scene and a long enough track.
    pub episodes: usize,
    /// Edits rolled out in all.
    pub cases: usize,
    /// Per step, the mean factual error (MSE over the balls' keypoints, normalised units).
    pub factual: Vec<f64>,
    /// Per step, the mean counterfactual error against the re-simulated truth.
    pub counterfactual: Vec<f64>,
    /// Per step, the mean error of the factual rollout against the re-simulated truth (a
    /// model that ignored the edit).
    pub ignoring_edit: Vec<f64>,
    /// `counterfactual / factual` at the last step.
    pub ratio_final: f64,
    /// `counterfactual / factual` of the errors averaged over all steps.
    pub ratio_mean: f64,
    /// Mean over cases of [`CounterfactualCase::truth_moved_final`].
    pub truth_moved_final: f64,
    /// Every case.
    pub per_case: Vec<CounterfactualCase>,
}

/// A simulated episode with the scene it was simulated from.
pub struct KnownWorld {
    /// The scene the episode started from.
    pub scene: Scene,
    /// The configuration it was simulated with.
    pub config: MultiBodyConfig,
    /// The episode as recorded (its states, forces and relations).
    pub episode: Episode,
}

/// The scenes of a dataset's episodes, regenerated from the `manifest.json` that
/// `vcdn simulate` wrote beside them (in `data` or, for `data` = `valid/` of a split dataset,
/// its parent): each entry's episode is simulated again from the manifest's options and
/// the episode's seed and kept when it reproduces the recorded positions. `Err` with the
/// reason when the dataset has no usable manifest (a recorded or reference dataset);
/// `None` entries for episodes that do not match it.
pub fn known_worlds(
    data: &std::path::Path,
    entries: &[EpisodeEntry],
) -> std::result::Result<Vec<Option<KnownWorld>>, String> {
    let manifest = [data.join("manifest.json"), data.join("../manifest.json")]
        .into_iter()
        .find(|p| p.is_file())
        .ok_or_else(|| {
            format!(
                "{} has no manifest.json to regenerate its scenes from",
                data.display()
            )
        })?;
    let bytes = std::fs::read(&manifest).map_err(|e| format!("{}: {e}", manifest.display()))?;
    let manifest: Manifest = serde_json::from_slice(&bytes).map_err(|_| {
        format!(
            "{} is not a Multi-Body manifest of vcdn simulate",
            manifest.display()
        )
    })?;
    if manifest.env != "ball" {
        return Err(format!(
            "{} episodes have no relations to edit",
            manifest.env
        ));
    }
    let options = manifest.options;
    Ok(entries
        .par_iter()
        .map(|entry| {
            let recorded = Episode::read(&entry.path).ok()?;
            let (scene, episode) =
                simulate_with_scene(&options.config, episode_seed(options.seed, entry.index))
                    .ok()?;
            let frames = recorded.num_frames();
            let same = episode.num_frames() >= frames
                && episode.num_balls() == recorded.num_balls()
                && (0..frames).all(|t| {
                    episode
                        .positions(t)
                        .iter()
                        .zip(recorded.positions(t))
                        .all(|(p, q)| (p[0] - q[0]).abs() < 1e-6 && (p[1] - q[1]).abs() < 1e-6)
                });
            same.then(|| KnownWorld {
                scene,
                config: options.config.clone(),
                episode: recorded,
            })
        })
        .collect())
}

/// Measures counterfactual against factual error: `edits` random single-edge edits on every
/// track with a `worlds` entry, under the graphs of `results` (the evaluation's, inferred from
/// `protocol.graph_frames` frames). `None` when no track qualifies.
#[allow(clippy::too_many_arguments)]
pub fn evaluate_counterfactuals(
    model: &CausalModel,
    names: &[RelationKind],
    calibration: &[ParamCalibration],
    tracks: &[Track],
    results: &[EpisodeResult],
    worlds: &[Option<KnownWorld>],
    protocol: &Protocol,
    edits: usize,
    seed: u64,
    device: &Device,
) -> Result<Option<CounterfactualReport>> {
    let h = model.dynamics.config.history;
    let (g0, steps) = (protocol.graph_frames, protocol.steps);
    let history_start = g0 + protocol.history - h;
    let from = g0 + protocol.history - 1;
    let mut per_case = Vec::new();
    let mut episodes = 0;
    let (mut factual_sum, mut counter_sum) = (vec![0.0; steps], vec![0.0; steps]);
    let mut ignoring_sum = vec![0.0; steps];
    for ((track, result), known) in tracks.iter().zip(results).zip(worlds) {
        let (Some(known), Some(truth)) = (known, &track.truth) else {
            continue;
        };
        if track.num_frames() < g0 + protocol.history + steps
            || known.episode.num_frames() < g0 + protocol.history + steps
            || truth.ball_to_node.len() < 2
        {
            continue;
        }
        episodes += 1;
        let base = graph_of(result, names)?;
        let factual = rollout_track(model, track, history_start, steps, &base, device)?;
        let recorded: Vec<Vec<[f64; 2]>> = (0..known.episode.num_frames())
            .map(|t| known.episode.positions(t))
            .collect();
        let factual_err = ball_errors(&factual, &recorded, &truth.ball_to_node);
        // Seeded by the episode's name, so that its edits do not depend on the others'.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ fnv1a(track.name.as_bytes(), FNV_OFFSET));
        for _ in 0..edits {
            let balls = truth.ball_to_node.len();
            let a = rng.random_range(0..balls);
            let b = (a + rng.random_range(1..balls)) % balls;
            let true_kind = known.episode.relation(a, b).kind;
            let others: Vec<RelationKind> = RelationKind::ALL
                .into_iter()
                .filter(|k| *k != true_kind && names.contains(k))
                .collect();
            if others.is_empty() {
                continue;
            }
            let kind = others[rng.random_range(0..others.len())];
            let (ka, kb) = (truth.ball_to_node[a], truth.ball_to_node[b]);
            let edit = Edit {
                i: ka.max(kb),
                j: ka.min(kb),
                kind,
                param: None,
            };
            let graph = base.edited(
                std::slice::from_ref(&edit),
                names,
                calibration,
                &track.keypoints[from],
            )?;
            let rollout = rollout_track(model, track, history_start, steps, &graph, device)?;
            let resimulated = resimulate_with_edits(
                &known.config,
                &known.scene,
                &known.episode,
                &truth.ball_to_node,
                from,
                std::slice::from_ref(&edit),
            )?;
            let counter_err = ball_errors(&rollout, &resimulated, &truth.ball_to_node);
            let ignoring_err = ball_errors(&factual, &resimulated, &truth.ball_to_node);
            for s in 0..steps {
                factual_sum[s] += factual_err[s];
                counter_sum[s] += counter_err[s];
                ignoring_sum[s] += ignoring_err[s];
            }
            let last = rollout.first_frame + steps - 1;
            let moved = (0..balls)
                .map(|ball| {
                    let p = normalised_truth(recorded[last][ball]);
                    let q = normalised_truth(resimulated[last][ball]);
                    (p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)
                })
                .sum::<f64>()
                / balls as f64;
            per_case.push(CounterfactualCase {
                episode: track.name.clone(),
                edit: edit.to_string(),
                true_relation: true_kind,
                factual_final: factual_err[steps - 1],
                counterfactual_final: counter_err[steps - 1],
                ignoring_edit_final: ignoring_err[steps - 1],
                truth_moved_final: moved.sqrt(),
            });
        }
    }
    if per_case.is_empty() {
        return Ok(None);
    }
    let n = per_case.len() as f64;
    let factual: Vec<f64> = factual_sum.iter().map(|v| v / n).collect();
    let counterfactual: Vec<f64> = counter_sum.iter().map(|v| v / n).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    Ok(Some(CounterfactualReport {
        episodes,
        cases: per_case.len(),
        ratio_final: counterfactual[steps - 1] / factual[steps - 1],
        ratio_mean: mean(&counterfactual) / mean(&factual),
        truth_moved_final: per_case.iter().map(|c| c.truth_moved_final).sum::<f64>() / n,
        factual,
        counterfactual,
        ignoring_edit: ignoring_sum.iter().map(|v| v / n).collect(),
        per_case,
    }))
}

/// The graph an evaluation scored for an episode, as the dynamics' input.
fn graph_of(result: &EpisodeResult, names: &[RelationKind]) -> Result<PairGraph> {
    let types = result
        .pairs
        .iter()
        .map(|p| {
            names.iter().position(|n| *n == p.inferred).ok_or_else(|| {
                Error::invalid(format!("relation {} is not one of the model's", p.inferred))
            })
        })
        .collect::<Result<_>>()?;
    Ok(PairGraph {
        types,
        params: result.pairs.iter().map(|p| p.param).collect(),
    })
}

/// Per step, the MSE over the balls' keypoints (both coordinates) of `rollout` against the
/// world positions `truth[frame][ball]`.
fn ball_errors(rollout: &Rollout, truth: &[Vec<[f64; 2]>], ball_to_node: &[usize]) -> Vec<f64> {
    rollout
        .means
        .iter()
        .enumerate()
        .map(|(s, row)| {
            let frame = rollout.first_frame + s;
            ball_to_node
                .iter()
                .enumerate()
                .map(|(ball, &node)| {
                    let q = normalised_truth(truth[frame][ball]);
                    let p = row[node];
                    (p[0] as f64 - q[0]).powi(2) + (p[1] as f64 - q[1]).powi(2)
                })
                .sum::<f64>()
                / (2 * ball_to_node.len()) as f64
        })
        .collect()
}

/// The report as a markdown table (steps 1, 10, 20, ... and the mean over steps).
pub fn markdown(r: &CounterfactualReport) -> String {
    let mut s = format!(
        "\ncounterfactuals: {} random single-edge edits on {} episodes (each a relation the pair does not have; truth re-simulated by rapier from the same scene and forces; the true balls moved {:.3} units RMS at the last step). Error of the factual rollout, of the counterfactual rollout against the re-simulated truth, their ratio, and of the factual rollout against the re-simulated truth (a model that ignored the edit)\n\n| step | factual | counterfactual | ratio | ignoring the edit |\n|---|---|---|---|---|\n",
        r.cases, r.episodes, r.truth_moved_final
    );
    for (i, ((f, c), g)) in r
        .factual
        .iter()
        .zip(&r.counterfactual)
        .zip(&r.ignoring_edit)
        .enumerate()
    {
        let step = i + 1;
        if step == 1 || step % 10 == 0 {
            s.push_str(&format!(
                "| {step} | {f:.5} | {c:.5} | {:.2}x | {g:.5} |\n",
                c / f
            ));
        }
    }
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    s.push_str(&format!(
        "| mean | {:.5} | {:.5} | {:.2}x | {:.5} |\n",
        mean(&r.factual),
        mean(&r.counterfactual),
        r.ratio_mean,
        mean(&r.ignoring_edit)
    ));
    s
}
