//! Causal discovery against ground truth, the reference's protocol on keypoint tracks:
//! - edge accuracy over unordered pairs as a function of observed frames (from frame 0),
//!   median and quartiles over episodes, under the checkpoint's relation names;
//! - |Pearson correlation| between the inferred edge parameter and the true one, per kind;
//! - per-step keypoint error of a rollout: graph from frames `0..G`, history `G..G+H`,
//!   predictions of the next `steps` frames (`G = 100, H = 10, steps = 40` by default), for
//!   the model and for the no-inference baseline.
//!
//! Errors are mean squared errors in the normalised keypoint coordinates, over the keypoints
//! matched to balls and both coordinates, against the true ball positions.

use candle_core::{Device, Tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use serde::Serialize;

use super::calibration::{reliability, Judged, Reliability};
use crate::data::relation::{self, RelationKind};
use crate::error::{Error, Result};
use crate::model::discovery::{infer_graphs, CausalModel, InferredGraph};
use crate::model::dynamics::EdgeGraph;
use crate::model::graph::{one_hot, Topology};
use crate::model::tracks::{frames_tensor, Track};
use crate::stats::{abs_pearson, quartiles};

/// What to measure.
#[derive(Debug, Clone, Serialize)]
pub struct Protocol {
    /// Observed frame counts for the edge-accuracy curve.
    pub observed: Vec<usize>,
    /// Frames the graph is inferred from for the correlation and the rollout.
    pub graph_frames: usize,
    /// History frames of the rollout (at least the model's; a model with a shorter history
    /// reads the last of them, so every model predicts the same frames).
    pub history: usize,
    /// Rollout steps.
    pub steps: usize,
}

impl Default for Protocol {
    fn default() -> Self {
        Protocol {
            observed: (20..=100).step_by(10).collect(),
            graph_frames: 100,
            history: 10,
            steps: 40,
        }
    }
}

/// Edge accuracy at one number of observed frames.
#[derive(Debug, Clone, Serialize)]
pub struct AccuracyPoint {
    /// Frames observed (from frame 0) to infer the graphs.
    pub observed_frames: usize,
    /// Episodes scored at this count (those long enough, with at least one pair on two balls).
    pub episodes: usize,
    /// First quartile of the per-episode edge accuracy (a fraction in [0, 1]).
    pub q1: f64,
    /// Median per-episode edge accuracy.
    pub median: f64,
    /// Third quartile of the per-episode edge accuracy.
    pub q3: f64,
    /// Mean per-episode edge accuracy.
    pub mean: f64,
    /// Mean probability of the chosen relation over the scored pairs.
    pub mean_confidence: f64,
    /// Expected calibration error over the scored pairs (see [`super::calibration`]).
    pub ece: f64,
}

/// |Pearson correlation| of one relation kind.
#[derive(Debug, Clone, Serialize)]
pub struct Correlation {
    /// The true kind (spring or rod) whose pairs are correlated.
    pub kind: RelationKind,
    /// Pairs of that kind over all episodes (both keypoints on a ball).
    pub pairs: usize,
    /// |Pearson correlation| between the inferred parameter (model units) and the true one (world
    /// units) over those pairs (a kind without two distinct pairs is left out of the report).
    pub abs_pearson: f64,
}

/// One episode's edge accuracy at one number of observed frames.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeAccuracy {
    /// Frames observed (from frame 0).
    pub observed_frames: usize,
    /// Fraction of the scored pairs whose inferred relation is the true one.
    pub accuracy: f64,
}

/// One unordered keypoint pair of an episode, at `graph_frames`.
#[derive(Debug, Clone, Serialize)]
pub struct PairResult {
    /// The pair's keypoints, `i > j`.
    pub i: usize,
    /// See `i`.
    pub j: usize,
    /// The inferred relation.
    pub inferred: RelationKind,
    /// The inferred edge parameter (model units).
    pub param: f32,
    /// The probability of each learned edge type (type `k` is the evaluation's
    /// `relation_names[k]`).
    pub probabilities: Vec<f32>,
    /// The true relation, where both keypoints follow a ball.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub truth: Option<RelationKind>,
    /// The true parameter (world units: rest length or rod length; 0 for none), where known.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub true_param: Option<f64>,
}

/// Per-episode numbers.
#[derive(Debug, Clone, Serialize)]
pub struct EpisodeResult {
    /// The track's name (a dataset episode's index `N`).
    pub episode: String,
    /// Keypoint-to-ball mean squared error of the episode's matching (normalised coordinates; 0 for
    /// ground-truth keypoints).
    pub keypoint_mse: f64,
    /// Edge accuracy at each entry of `Protocol::observed` the episode is long enough for and
    /// has scored pairs at.
    pub edge_accuracy: Vec<EpisodeAccuracy>,
    /// Every pair at `graph_frames` (reference pair order).
    pub pairs: Vec<PairResult>,
    /// Final-step rollout error of the model, when the episode is long enough.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rollout_final_error: Option<f64>,
}

/// All results on one dataset.
#[derive(Debug, Clone, Serialize)]
pub struct DiscoveryReport {
    /// Episodes evaluated.
    pub episodes: usize,
    /// Keypoints per episode (the same for every track).
    pub nodes: usize,
    /// The protocol measured under.
    pub protocol: Protocol,
    /// Mean over episodes of `EpisodeResult::keypoint_mse`.
    pub keypoint_mse_mean: f64,
    /// The edge-accuracy curve: one point per entry of `Protocol::observed` at which some episode
    /// was scored.
    pub edge_accuracy: Vec<AccuracyPoint>,
    /// Parameter correlation for springs, then rods.
    pub correlation: Vec<Correlation>,
    /// Calibration of the chosen relations' probabilities at `graph_frames`, over every pair
    /// on two balls.
    pub calibration: Reliability,
    /// Mean over episodes of the per-step error, model.
    pub rollout_model: Vec<f64>,
    /// Same for the baseline, when one is given.
    #[serde(skip_serializing_if = "Option::is_none")]
    pub rollout_baseline: Option<Vec<f64>>,
    /// Episodes long enough for the rollout (`graph_frames + history + steps` frames), over which
    /// the rollout curves are averaged.
    pub rollout_episodes: usize,
    /// Every episode's numbers, in the order of the tracks.
    pub per_episode: Vec<EpisodeResult>,
}

/// Evaluates `model` (and `baseline`) on `tracks`, which must all carry ground truth.
pub fn evaluate(
    model: &CausalModel,
    names: &[RelationKind],
    baseline: Option<&CausalModel>,
    tracks: &[Track],
    protocol: &Protocol,
    device: &Device,
) -> Result<DiscoveryReport> {
    if tracks.is_empty() {
        return Err(Error::invalid("no episodes to evaluate"));
    }
    let nodes = tracks[0].num_nodes();
    if let Some(t) = tracks.iter().find(|t| t.num_nodes() != nodes) {
        return Err(Error::invalid(format!(
            "episode {} has {} keypoints, the first has {nodes}: evaluate one graph size at a time",
            t.name,
            t.num_nodes()
        )));
    }
    if tracks.iter().any(|t| t.truth.is_none()) {
        return Err(Error::invalid(
            "evaluation needs ground truth for every episode",
        ));
    }
    let min = model.min_observed_frames();
    // Every pair on two balls, with its belief and its truth.
    let judged = |g: &InferredGraph, t: &Track| -> Vec<Judged> {
        let truth = &t.truth.as_ref().expect("checked").pairs;
        truth
            .iter()
            .enumerate()
            .filter_map(|(p, x)| {
                x.map(|(k, _)| Judged::new(&g.probs[p], names, names[g.types[p]], k))
            })
            .collect()
    };
    let accuracy = |g: &crate::model::discovery::InferredGraph, t: &Track| {
        let truth = &t.truth.as_ref().expect("checked").pairs;
        let scored: Vec<bool> = truth
            .iter()
            .enumerate()
            .filter_map(|(p, x)| x.map(|(k, _)| names[g.types[p]] == k))
            .collect();
        (!scored.is_empty())
            .then(|| scored.iter().filter(|&&b| b).count() as f64 / scored.len() as f64)
    };
    let mut per_episode: Vec<EpisodeResult> = tracks
        .iter()
        .map(|t| EpisodeResult {
            episode: t.name.clone(),
            keypoint_mse: t.truth.as_ref().expect("checked").keypoint_mse,
            edge_accuracy: Vec::new(),
            pairs: Vec::new(),
            rollout_final_error: None,
        })
        .collect();
    let mut curve = Vec::new();
    for &obs in &protocol.observed {
        let idx: Vec<usize> = (0..tracks.len())
            .filter(|&i| tracks[i].num_frames() >= obs && obs >= min)
            .collect();
        let group: Vec<&Track> = idx.iter().map(|&i| &tracks[i]).collect();
        let graphs = infer_graphs(model, &group, 0, obs, device)?;
        let mut accs = Vec::new();
        let mut beliefs = Vec::new();
        for (k, &i) in idx.iter().enumerate() {
            beliefs.extend(judged(&graphs[k], &tracks[i]));
        }
        for (i, ep) in per_episode.iter_mut().enumerate() {
            let a = idx
                .iter()
                .position(|&j| j == i)
                .and_then(|k| accuracy(&graphs[k], &tracks[i]));
            if let Some(a) = a {
                accs.push(a);
                ep.edge_accuracy.push(EpisodeAccuracy {
                    observed_frames: obs,
                    accuracy: a,
                });
            }
        }
        if !accs.is_empty() {
            let [q1, median, q3] = quartiles(&accs);
            let r = reliability(&beliefs);
            curve.push(AccuracyPoint {
                observed_frames: obs,
                episodes: accs.len(),
                q1,
                median,
                q3,
                mean: accs.iter().sum::<f64>() / accs.len() as f64,
                mean_confidence: r.mean_confidence,
                ece: r.ece,
            });
        }
    }
    // The graph from the first `graph_frames` frames (or all, when shorter).
    let mut correlation = Vec::new();
    let mut graphs = Vec::with_capacity(tracks.len());
    for t in tracks {
        let len = t.num_frames().min(protocol.graph_frames);
        if len < min {
            return Err(Error::invalid(format!(
                "episode {} has {} frames; the model needs at least {min} observed frames",
                t.name,
                t.num_frames()
            )));
        }
        graphs.push(infer_graphs(model, &[t], 0, len, device)?.remove(0));
    }
    for ((ep, g), t) in per_episode.iter_mut().zip(&graphs).zip(tracks) {
        let truth = &t.truth.as_ref().expect("checked").pairs;
        ep.pairs = relation::pairs(nodes)
            .enumerate()
            .map(|(p, (i, j))| PairResult {
                i,
                j,
                inferred: names[g.types[p]],
                param: g.params[p],
                probabilities: g.probs[p].clone(),
                truth: truth[p].map(|(k, _)| k),
                true_param: truth[p].map(|(_, v)| v),
            })
            .collect();
    }
    let calibration = reliability(
        &graphs
            .iter()
            .zip(tracks)
            .flat_map(|(g, t)| judged(g, t))
            .collect::<Vec<_>>(),
    );
    for kind in [RelationKind::Spring, RelationKind::Rod] {
        let (mut x, mut y) = (Vec::new(), Vec::new());
        for (t, g) in tracks.iter().zip(&graphs) {
            for (p, truth) in t.truth.as_ref().expect("checked").pairs.iter().enumerate() {
                if let Some((k, param)) = truth {
                    if *k == kind {
                        x.push(g.params[p] as f64);
                        y.push(*param);
                    }
                }
            }
        }
        let r = abs_pearson(&x, &y);
        if r.is_finite() {
            correlation.push(Correlation {
                kind,
                pairs: x.len(),
                abs_pearson: r,
            });
        }
    }
    // Rollouts.
    // The history window is `G..G + history`; a model that needs fewer frames reads the last
    // ones of it, so every model predicts the same frames `G + history..`.
    let h = model.dynamics.config.history;
    if h > protocol.history {
        return Err(Error::invalid(format!(
            "the model's history is {h} frames, the protocol gives {}",
            protocol.history
        )));
    }
    let g0 = protocol.graph_frames;
    let h0 = g0 + protocol.history - h;
    let long: Vec<usize> = (0..tracks.len())
        .filter(|&i| tracks[i].num_frames() >= g0 + protocol.history + protocol.steps)
        .collect();
    let mut rollout_model = Vec::new();
    let mut rollout_baseline = None;
    if !long.is_empty() {
        let topology = Topology::new(nodes, device)?;
        // The model rolls out under the graphs inferred above (refined, when it refines);
        // the baseline under graphs drawn from its prior.
        let run = |m: &CausalModel,
                   inferred: Option<&[InferredGraph]>,
                   seed: u64|
         -> Result<Vec<Vec<f64>>> {
            let mut rng = ChaCha8Rng::seed_from_u64(seed);
            let group: Vec<&Track> = long.iter().map(|&i| &tracks[i]).collect();
            let mut errors = Vec::new();
            for (c, chunk) in group.chunks(32).enumerate() {
                let graph = if let Some(inferred) = inferred {
                    let idx = &long[c * 32..c * 32 + chunk.len()];
                    let types: Vec<Vec<usize>> =
                        idx.iter().map(|&i| inferred[i].types.clone()).collect();
                    let params: Vec<f32> = idx
                        .iter()
                        .flat_map(|&i| inferred[i].params.iter().copied())
                        .collect();
                    EdgeGraph {
                        weights: one_hot(&types, m.config.prior.len(), device)?,
                        param: Tensor::from_vec(params, (chunk.len(), types[0].len(), 1), device)?,
                    }
                } else {
                    let post = {
                        let (mut k, mut a) = (Vec::new(), Vec::new());
                        for t in chunk {
                            let (x, y) = t.window(0, g0, device)?;
                            k.push(x);
                            a.push(y);
                        }
                        m.posterior(&topology, &Tensor::cat(&k, 0)?, &Tensor::cat(&a, 0)?)?
                    };
                    m.hard_graph(&post, &mut rng)?
                };
                let hist: Vec<Tensor> = chunk
                    .iter()
                    .map(|t| frames_tensor(&t.keypoints[h0..h0 + h], device))
                    .collect::<Result<_>>()?;
                let acts: Vec<Tensor> = chunk
                    .iter()
                    .map(|t| frames_tensor(&t.actions[h0..h0 + h + protocol.steps - 1], device))
                    .collect::<Result<_>>()?;
                let preds = m.dynamics.rollout(
                    &topology,
                    &Tensor::cat(&hist, 0)?,
                    &Tensor::cat(&acts, 0)?,
                    &graph,
                    protocol.steps,
                )?;
                let means: Vec<Vec<Vec<Vec<f32>>>> = preds
                    .iter()
                    .map(|p| p.mean.to_vec3::<f32>())
                    .collect::<candle_core::Result<_>>()?;
                for (b, t) in chunk.iter().enumerate() {
                    let truth = t.truth.as_ref().expect("checked");
                    let per_step = (0..protocol.steps)
                        .map(|s| {
                            let frame = g0 + protocol.history + s;
                            let mut e = 0.0;
                            for (ball, &node) in truth.ball_to_node.iter().enumerate() {
                                let p = &means[s][b][node];
                                let q = truth.balls[frame][ball];
                                e += (p[0] as f64 - q[0] as f64).powi(2)
                                    + (p[1] as f64 - q[1] as f64).powi(2);
                            }
                            e / (2 * truth.ball_to_node.len()) as f64
                        })
                        .collect();
                    errors.push(per_step);
                }
            }
            Ok(errors)
        };
        let mean_curve = |errs: &[Vec<f64>]| -> Vec<f64> {
            (0..protocol.steps)
                .map(|s| errs.iter().map(|e| e[s]).sum::<f64>() / errs.len() as f64)
                .collect()
        };
        let errs = run(model, Some(&graphs), 11)?;
        for (k, &i) in long.iter().enumerate() {
            per_episode[i].rollout_final_error = errs[k].last().copied();
        }
        rollout_model = mean_curve(&errs);
        if let Some(b) = baseline {
            rollout_baseline = Some(mean_curve(&run(b, None, 12)?));
        }
    }
    Ok(DiscoveryReport {
        episodes: tracks.len(),
        nodes,
        protocol: protocol.clone(),
        keypoint_mse_mean: per_episode.iter().map(|e| e.keypoint_mse).sum::<f64>()
            / per_episode.len() as f64,
        edge_accuracy: curve,
        correlation,
        calibration,
        rollout_model,
        rollout_baseline,
        rollout_episodes: long.len(),
        per_episode,
    })
}

/// The report as markdown tables.
pub fn markdown(report: &DiscoveryReport) -> String {
    let mut s = String::new();
    // Episodes without a true graph (the Fabric world): only prediction error is measured,
    // against the keypoints themselves.
    let graph_truth =
        !report.edge_accuracy.is_empty() || report.correlation.iter().any(|c| c.pairs > 0);
    if !graph_truth {
        s.push_str(&format!(
            "{} episodes, {} keypoints; no ground-truth graph: prediction error only, against the keypoints' own future\n",
            report.episodes, report.nodes
        ));
    } else {
        s.push_str(&format!(
            "{} episodes, {} keypoints, keypoint MSE {:.2e}\n\n",
            report.episodes, report.nodes, report.keypoint_mse_mean
        ));
        s.push_str("| observed frames | episodes | edge accuracy median | q1 | q3 | mean | mean confidence | ECE |\n|---|---|---|---|---|---|---|---|\n");
        for p in &report.edge_accuracy {
            s.push_str(&format!(
                "| {} | {} | {:.1}% | {:.1}% | {:.1}% | {:.1}% | {:.1}% | {:.3} |\n",
                p.observed_frames,
                p.episodes,
                100.0 * p.median,
                100.0 * p.q1,
                100.0 * p.q3,
                100.0 * p.mean,
                100.0 * p.mean_confidence,
                p.ece
            ));
        }
        s.push_str(&format!(
            "\ncalibration of the chosen relations at {} observed frames: ",
            report.protocol.graph_frames
        ));
        s.push_str(&super::calibration::markdown(&report.calibration));
        s.push_str("\n| relation | pairs | abs Pearson(parameter, truth) |\n|---|---|---|\n");
        for c in &report.correlation {
            s.push_str(&format!(
                "| {} | {} | {:.3} |\n",
                c.kind, c.pairs, c.abs_pearson
            ));
        }
    }
    if !report.rollout_model.is_empty() {
        s.push_str(&format!(
            "\nrollout over {} episodes (graph from frames 0..{}, history {}, MSE per step)\n\n| step | model | baseline |\n|---|---|---|\n",
            report.rollout_episodes, report.protocol.graph_frames, report.protocol.history
        ));
        for (i, m) in report.rollout_model.iter().enumerate() {
            let step = i + 1;
            if step == 1 || step % 10 == 0 {
                let b = report
                    .rollout_baseline
                    .as_ref()
                    .map_or("-".to_string(), |b| format!("{:.5}", b[i]));
                s.push_str(&format!("| {step} | {m:.5} | {b} |\n"));
            }
        }
    }
    s
}
