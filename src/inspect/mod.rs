//! The inspection pipeline: the one path from a video to what V-CDN says about it, which
//! every command, example and test goes through.
//!
//! ```text
//! Source (video, dataset episode, simulation)
//!   -> keypoints (perception, one detection path)      Inspection::prepare
//!   -> the refined graph of the observed frames         Inspection::inferred / inferred_pairs
//!   -> rollouts after the history window                Inspection::branch
//!   -> edits and counterfactual rollouts                Inspection::edited / counterfactual
//!   -> the re-simulated truth of simulated episodes     Inspection::resimulate
//!   -> errors against the truth                         Branch::errors
//! ```
//!
//! ```no_run
//! use vcdn::inspect::{source::{Source, SourceSpec}, InspectOptions, Inspection, Models};
//! use vcdn::model::checkpoint::Checkpoint;
//! # fn main() -> vcdn::Result<()> {
//! let device = candle_core::Device::Cpu;
//! let models = Models::load(&Checkpoint::shipped_ball(), &device)?;
//! let source = Source::open(&SourceSpec::Video("video/0".into()))?;
//! let ins = Inspection::prepare(models, source, &InspectOptions::default(), &mut |_| ())?;
//! for pair in ins.inferred_pairs() {
//!     println!("{}-{}: {} ({:.0}%)", pair.i, pair.j, pair.relation, 100.0 * pair.confidence());
//! }
//! let factual = ins.branch("factual", &ins.inferred_graph(), None)?;
//! println!("step-40 error {:?}", factual.errors.last());
//! # Ok(())
//! # }
//! ```

pub mod graph;
pub mod keypoints;
pub mod session;
pub mod source;

use std::ops::Range;

use candle_core::Device;
use rand::SeedableRng;
use serde::Serialize;

use self::graph::{check_motion, named_pairs, NamedPair};
use self::source::{Source, Truth};
use crate::data::edit::Edit;
use crate::data::matching::normalised_truth;
use crate::data::relation::{self, RelationKind};
use crate::error::{Error, Result};
use crate::model::checkpoint::{load_perception, Checkpoint, CheckpointConfig, LoadedPerception};
use crate::model::discovery::{
    infer_graphs, load_causal, rollout_track, CausalSection, InferredGraph, LoadedCausal,
    PairGraph, Rollout, Variant,
};
use crate::model::graph::Topology;
use crate::model::perception::{Detections, PixelMap};
use crate::model::tracks::{distinct_keypoints, found_keypoints, pick, Track};
use crate::sim::multibody::resimulate_with_edits;
use crate::stats::ParamCalibration;

/// The models of a checkpoint: perception, inference + dynamics, and the no-inference
/// baseline where the checkpoint has one.
pub struct Models {
    /// Where the models were loaded from.
    pub checkpoint: Checkpoint,
    /// The perception module (Transporter keypoints) with its configuration.
    pub perception: LoadedPerception,
    /// Inference + dynamics, with the names of the learned edge types and its `config.json` section
    /// (refinement settings, parameter calibration).
    pub causal: LoadedCausal,
    /// The no-inference baseline, when the checkpoint has one.
    pub baseline: Option<LoadedCausal>,
}

impl Models {
    /// Loads every model of `checkpoint`; the baseline is optional, but a baseline that is
    /// present must load.
    pub fn load(checkpoint: &Checkpoint, device: &Device) -> Result<Self> {
        let perception = load_perception(checkpoint, device)?;
        let causal = load_causal(checkpoint, Variant::Full, device)?;
        let config = CheckpointConfig::read_from(checkpoint)?;
        let baseline = match CausalSection::read(&config, Variant::Baseline, checkpoint)? {
            Some(_) => Some(load_causal(checkpoint, Variant::Baseline, device)?),
            None => None,
        };
        if perception.config.num_keypoints < 2 {
            return Err(Error::invalid(format!(
                "{}: a graph needs at least 2 keypoints, the perception detects {}",
                checkpoint.label(),
                perception.config.num_keypoints
            )));
        }
        Ok(Models {
            checkpoint: checkpoint.clone(),
            perception,
            causal,
            baseline,
        })
    }

    /// Whether the perception has keypoints to spare: more than the graphs the dynamics was
    /// trained on have nodes (the fewest, when it was trained on several ball counts: a
    /// perception made for videos of up to that many balls). Those
    /// that find no object in a video are then left out of its graph ([`track_of`]).
    pub fn spare_keypoints(&self) -> bool {
        self.causal
            .section
            .record
            .get("num_keypoints")
            .and_then(|v| v.as_u64())
            .is_some_and(|trained| (self.perception.config.num_keypoints as u64) > trained)
    }

    /// The calibration of the edge parameter to world lengths, per relation.
    pub fn calibration(&self) -> &[ParamCalibration] {
        self.causal
            .section
            .param_calibration
            .as_deref()
            .unwrap_or_default()
    }
}

/// Which frames an inspection uses.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct InspectOptions {
    /// Frames the graph is inferred from (default `0..100`, shortened to leave room for the
    /// history and one predicted frame).
    pub observe: Option<Range<usize>>,
    /// History frames before the rollout: must be the model's, which is the default.
    pub history: Option<usize>,
    /// Predicted frames (0: the graph only, no room needed for a history and a rollout).
    pub steps: usize,
    /// Refine the inference module's graph by the dynamics' likelihood, as the checkpoint
    /// says (false: the inference module's own graph).
    pub refine: bool,
}

impl Default for InspectOptions {
    fn default() -> Self {
        InspectOptions {
            observe: None,
            history: None,
            steps: 40,
            refine: true,
        }
    }
}

/// Frames observed by default: the evaluation protocol's first 100.
pub const DEFAULT_OBSERVED: usize = 100;

/// One rollout (factual, counterfactual or the baseline) with its errors against the truth.
#[derive(Debug, Clone, Serialize)]
pub struct Branch {
    /// The branch's name in recordings, figures and JSON (`factual`, `counterfactual`, `baseline`,
    /// `branch_N`, ...).
    pub name: String,
    /// The graph it was rolled out under, named (empty for the baseline).
    pub graph: Vec<NamedPair>,
    /// Frame index of the first predicted frame.
    pub first_frame: usize,
    /// Mean squared error over keypoints per step (normalised units), where truth exists.
    pub errors: Vec<f64>,
    /// The predicted Gaussians: per step and keypoint, mean and Cholesky factor.
    pub rollout: Rollout,
    /// `[step][keypoint]` true positions (normalised), where known.
    #[serde(skip)]
    pub truth: Option<Vec<Vec<[f32; 2]>>>,
    /// Whether the truth is a re-simulation of the edited world (a counterfactual of a
    /// simulated source).
    pub resimulated: bool,
    /// The edits of the inferred graph it was rolled out under, as the edit grammar writes
    /// them (empty for the factual branch and the baseline).
    pub edits: Vec<String>,
}

impl Branch {
    /// `[step][keypoint]` distance (normalised units) between this branch's predicted
    /// keypoints and `reference`'s at the same step: how far an edit moved each keypoint.
    /// As many steps as both branches predict.
    pub fn divergence(&self, reference: &Branch) -> Vec<Vec<f64>> {
        self.rollout
            .means
            .iter()
            .zip(&reference.rollout.means)
            .map(|(a, b)| {
                a.iter()
                    .zip(b)
                    .map(|(p, q)| ((p[0] - q[0]) as f64).hypot((p[1] - q[1]) as f64))
                    .collect()
            })
            .collect()
    }

    /// Mean over keypoints of [`Branch::divergence`], per step.
    pub fn mean_divergence(&self, reference: &Branch) -> Vec<f64> {
        self.divergence(reference)
            .iter()
            .map(|row| row.iter().sum::<f64>() / row.len().max(1) as f64)
            .collect()
    }
}

/// Everything known about one episode after inference: the models, the source, the keypoint
/// track, the observed and history windows and the refined graph.
pub struct Inspection {
    /// The checkpoint's models.
    pub models: Models,
    /// The frames inspected and what is known of them.
    pub source: Source,
    /// Keypoints detected on every frame of the source (normalised, x right, y down), with the
    /// source's actions and truth aligned to them.
    pub track: Track,
    /// Keypoint coordinates to the source's frame pixels.
    pub map: PixelMap,
    /// Frames the graph is inferred from (half-open).
    pub observe: Range<usize>,
    /// The history window rollouts start from: the dynamics' `H` frames right after `observe`.
    pub history: Range<usize>,
    /// Frames predicted after the history (0: the graph only).
    pub steps: usize,
    /// The graph of the observed frames, with per-pair type probabilities (refined by the dynamics'
    /// likelihood when the checkpoint and the options say so).
    pub inferred: InferredGraph,
    /// Where the models run (the CPU).
    pub device: Device,
}

impl Inspection {
    /// Detects keypoints on every frame of `source` (`on_frames` is told how many frames
    /// each batch finished), builds the track (with the source's forces and truth where it
    /// has them) and infers the graph of the observed frames.
    pub fn prepare(
        mut models: Models,
        source: Source,
        options: &InspectOptions,
        on_frames: &mut dyn FnMut(usize),
    ) -> Result<Self> {
        let device = Device::Cpu;
        if !options.refine {
            models.causal.model.config.refine = None;
        }
        let h = models.causal.model.dynamics.config.history;
        if let Some(req) = options.history {
            if req != h {
                return Err(Error::invalid(format!(
                    "--history {req}: the dynamics of {} was trained with a history of {h} frames",
                    models.checkpoint.label()
                )));
            }
        }
        let len = source.frames.len();
        if len == 0 {
            return Err(Error::invalid(format!("{} has no frames", source.name)));
        }
        let observe = match &options.observe {
            Some(r) => r.clone(),
            None if options.steps == 0 => 0..DEFAULT_OBSERVED.min(len),
            None => 0..DEFAULT_OBSERVED.min(len.saturating_sub(h + 1)).max(1),
        };
        if observe.is_empty() || observe.end > len {
            return Err(Error::invalid(format!(
                "frame range {}..{} is empty or beyond the video's {len} frames",
                observe.start, observe.end
            )));
        }
        let need = models.causal.model.min_observed_frames();
        if observe.len() < need {
            return Err(Error::invalid(format!(
                "{} observed frames ({}..{}) are too few: the model needs at least {need}",
                observe.len(),
                observe.start,
                observe.end
            )));
        }
        let history = observe.end..observe.end + h;
        if options.steps > 0 && history.end > len {
            return Err(Error::invalid(format!(
                "the history {}..{} needs {} frames, the source has {len}: observe fewer frames",
                history.start, history.end, history.end
            )));
        }
        let detections =
            models
                .perception
                .model
                .detect(&source.frames, false, &device, on_frames)?;
        let track = track_of(&source, &detections, models.spare_keypoints())?;
        check_motion(
            &track,
            observe.clone(),
            &format!(
                "frames {}..{} of {}",
                observe.start, observe.end, source.name
            ),
        )?;
        let inferred = infer_graphs(
            &models.causal.model,
            &[&track],
            observe.start,
            observe.len(),
            &device,
        )?
        .remove(0);
        let (width, height) = source.frames[0].dimensions();
        let map = PixelMap::of(&models.perception.model, width, height);
        Ok(Inspection {
            models,
            source,
            track,
            map,
            observe,
            history,
            steps: options.steps,
            inferred,
            device,
        })
    }

    /// Number of keypoints.
    pub fn nodes(&self) -> usize {
        self.track.num_nodes()
    }

    /// The model's names of its learned edge types.
    pub fn relation_names(&self) -> &[RelationKind] {
        &self.models.causal.relation_names
    }

    /// The inferred graph as a definite graph (each pair's most likely type).
    pub fn inferred_graph(&self) -> PairGraph {
        PairGraph::from_inferred(&self.inferred)
    }

    /// The inferred graph, named.
    pub fn inferred_pairs(&self) -> Vec<NamedPair> {
        named_pairs(
            &self.inferred,
            self.relation_names(),
            self.models.calibration(),
            self.nodes(),
        )
    }

    /// The graph inferred from the first `frames` observed frames only (how the belief grows
    /// as frames arrive), named.
    pub fn belief_after(&self, frames: usize) -> Result<Vec<NamedPair>> {
        let g = infer_graphs(
            &self.models.causal.model,
            &[&self.track],
            self.observe.start,
            frames,
            &self.device,
        )?
        .remove(0);
        Ok(named_pairs(
            &g,
            self.relation_names(),
            self.models.calibration(),
            self.nodes(),
        ))
    }

    /// A definite graph as named pairs: where it differs from the inference, the pair's type
    /// is certain (an edit), elsewhere the inferred probabilities stand.
    pub fn pairs_of(&self, graph: &PairGraph) -> Vec<NamedPair> {
        let inferred = self.inferred_graph();
        let mut probs = self.inferred.clone();
        for p in 0..graph.types.len() {
            if graph.types[p] != inferred.types[p] || graph.params[p] != inferred.params[p] {
                probs.probs[p] = (0..probs.probs[p].len())
                    .map(|k| if k == graph.types[p] { 1.0 } else { 0.0 })
                    .collect();
            }
        }
        probs.types = graph.types.clone();
        probs.params = graph.params.clone();
        named_pairs(
            &probs,
            self.relation_names(),
            self.models.calibration(),
            self.nodes(),
        )
    }

    /// Rolls the dynamics out under `graph` from the history window; a rollout that leaves
    /// the finite numbers (an edit far outside what the model was trained on) is an error.
    pub fn roll(&self, graph: &PairGraph) -> Result<Rollout> {
        let rollout = rollout_track(
            &self.models.causal.model,
            &self.track,
            self.history.start,
            self.steps,
            graph,
            &self.device,
        )?;
        check_finite(&rollout)?;
        Ok(rollout)
    }

    /// The true position of every keypoint over the frames of `rollout`, where known: the
    /// balls they follow (`positions` overrides the episode, e.g. a re-simulation), or the
    /// detected keypoints themselves (a video, cloth).
    pub fn truth(
        &self,
        rollout: &Rollout,
        positions: Option<&[Vec<[f64; 2]>]>,
    ) -> Option<Vec<Vec<[f32; 2]>>> {
        let frames = rollout.first_frame..rollout.first_frame + rollout.means.len();
        let rows: Vec<Vec<[f32; 2]>> = match (&self.track.truth, self.source.ball_truth()) {
            (Some(t), Some((episode, _))) => {
                let n = self.nodes();
                let mut node_ball = vec![None; n];
                for (b, &k) in t.ball_to_node.iter().enumerate() {
                    node_ball[k] = Some(b);
                }
                let known = positions.map_or(episode.num_frames(), |p| p.len());
                frames
                    .filter(|&f| f < known)
                    .map(|f| {
                        (0..n)
                            .map(|k| match node_ball[k] {
                                Some(b) => {
                                    let p = positions.map_or(episode.position(f, b), |p| p[f][b]);
                                    let q = normalised_truth(p);
                                    [q[0] as f32, q[1] as f32]
                                }
                                None => self.track.keypoints.get(f).map_or([0.0; 2], |r| r[k]),
                            })
                            .collect()
                    })
                    .collect()
            }
            _ => frames
                .filter_map(|f| self.track.keypoints.get(f).cloned())
                .collect(),
        };
        (!rows.is_empty()).then_some(rows)
    }

    /// The inferred graph `base` with `edits` applied (relation names to learned types,
    /// lengths to the model's parameter through the calibration).
    pub fn edited(&self, base: &PairGraph, edits: &[Edit]) -> Result<PairGraph> {
        base.edited(
            edits,
            self.relation_names(),
            self.models.calibration(),
            &self.track.keypoints[self.history.end - 1],
        )
    }

    /// For a source simulated here: the true positions under `edits`, re-simulated by rapier
    /// from the same scene and forces with the edit acting from the last history frame on.
    /// `None` for a video or a recorded episode (nothing to re-simulate from).
    pub fn resimulate(&self, edits: &[Edit]) -> Result<Option<Vec<Vec<[f64; 2]>>>> {
        let (
            Some(Truth::Ball {
                episode,
                world: Some(world),
                ..
            }),
            Some(truth),
        ) = (&self.source.truth, &self.track.truth)
        else {
            return Ok(None);
        };
        resimulate_with_edits(
            &world.config,
            &world.scene,
            episode,
            &truth.ball_to_node,
            self.history.end - 1,
            edits,
        )
        .map(Some)
    }

    /// Rolls out under `graph` as branch `name`, with its truth (`positions` overrides the
    /// episode's, e.g. a re-simulation) and errors.
    pub fn branch(
        &self,
        name: &str,
        graph: &PairGraph,
        positions: Option<&[Vec<[f64; 2]>]>,
    ) -> Result<Branch> {
        let rollout = self.roll(graph)?;
        let truth = self.truth(&rollout, positions);
        Ok(Branch {
            name: name.into(),
            graph: self.pairs_of(graph),
            first_frame: rollout.first_frame,
            errors: rollout_errors(&rollout, truth.as_deref()),
            rollout,
            truth,
            resimulated: positions.is_some(),
            edits: Vec::new(),
        })
    }

    /// The counterfactual branch `name`: the inferred graph with `edits`, rolled out from the
    /// same history, its truth re-simulated where the source allows.
    pub fn counterfactual(&self, name: &str, edits: &[Edit]) -> Result<Branch> {
        let graph = self.edited(&self.inferred_graph(), edits)?;
        let positions = self.resimulate(edits)?;
        let mut branch = self.branch(name, &graph, positions.as_deref())?;
        branch.edits = edits.iter().map(Edit::to_string).collect();
        Ok(branch)
    }

    /// The no-inference baseline rolled out from the history window under a graph drawn
    /// from its prior (seeded, so that figures and recordings agree).
    pub fn baseline_branch(&self) -> Result<Branch> {
        let b = self.models.baseline.as_ref().ok_or_else(|| {
            Error::invalid(format!(
                "{} has no baseline weights (train them with `vcdn train dynamics --variant baseline`)",
                self.models.checkpoint.label()
            ))
        })?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let (k, a) = self.track.window(0, 1, &self.device)?;
        let post = b
            .model
            .posterior(&Topology::new(self.nodes(), &self.device)?, &k, &a)?;
        let drawn = b.model.hard_graph(&post, &mut rng)?;
        let types: Vec<Vec<f32>> = drawn.weights.squeeze(0)?.to_vec2()?;
        let prior_graph = PairGraph {
            types: types
                .iter()
                .map(|row| row.iter().position(|&v| v > 0.5).unwrap_or(0))
                .collect(),
            params: vec![0.0; types.len()],
        };
        let rollout = rollout_track(
            &b.model,
            &self.track,
            self.history.start,
            self.steps,
            &prior_graph,
            &self.device,
        )?;
        check_finite(&rollout)?;
        let truth = self.truth(&rollout, None);
        Ok(Branch {
            name: "baseline".into(),
            graph: Vec::new(),
            first_frame: rollout.first_frame,
            errors: rollout_errors(&rollout, truth.as_deref()),
            rollout,
            truth,
            resimulated: false,
            edits: Vec::new(),
        })
    }

    /// A counterfactual worth looking at: the relation the model is surest of removed, or,
    /// with none inferred, the two keypoints closest at the last history frame joined by a
    /// spring.
    pub fn telling_edit(&self) -> Result<Edit> {
        let pairs = self.inferred_pairs();
        let confident = pairs
            .iter()
            .filter(|p| p.relation != RelationKind::None)
            .max_by(|a, b| a.confidence().total_cmp(&b.confidence()));
        let spec = match confident {
            Some(p) => format!("{}-{}=none", p.i, p.j),
            None => {
                let last = &self.track.keypoints[self.history.end - 1];
                let dist = |x: usize, y: usize| {
                    (last[x][0] - last[y][0]).powi(2) + (last[x][1] - last[y][1]).powi(2)
                };
                let (i, j) = relation::pairs(self.nodes())
                    .min_by(|&(a, b), &(c, d)| dist(a, b).total_cmp(&dist(c, d)))
                    .ok_or_else(|| Error::invalid("a graph needs at least 2 keypoints"))?;
                format!("{i}-{j}=spring")
            }
        };
        Edit::parse(&spec, self.nodes())
    }
}

/// The keypoint track of `source`'s frames detected by the perception, the frames where a
/// keypoint lost its object filled in ([`found_keypoints`]), and with `drop_unused` the
/// keypoints that find no object left out ([`distinct_keypoints`]): aligned to the balls
/// (and their forces) of a Multi-Body truth, with the drags of a cloth episode, or bare.
pub fn track_of(source: &Source, detections: &Detections, drop_unused: bool) -> Result<Track> {
    let k = detections.keypoints.first().map_or(0, Vec::len);
    let kept = drop_unused
        .then(|| distinct_keypoints(&detections.keypoints, &detections.spread))
        .filter(|ids| {
            // Nothing to tell spare keypoints apart by (heatmaps that find no object at all,
            // as an untrained perception's): the graph takes every keypoint, as without spares.
            let enough = ids.len() >= 2;
            if !enough {
                eprintln!(
                    "{}: {} of the {k} keypoints find an object of their own; the graph takes all {k}",
                    source.name,
                    ids.len()
                );
            }
            enough
        });
    let (keypoints, spread, recovered) = match &kept {
        Some(ids) => (
            pick(&detections.keypoints, ids),
            pick(&detections.spread, ids),
            pick(&detections.recovered, ids),
        ),
        None => (
            detections.keypoints.clone(),
            detections.spread.clone(),
            detections.recovered.clone(),
        ),
    };
    let found = keypoints.first().map_or(0, Vec::len);
    let (keypoints, lost) = found_keypoints(keypoints, &spread, &recovered);
    Ok(match &source.truth {
        Some(Truth::Ball { episode, .. }) => {
            Track::detected(source.name.clone(), keypoints, episode).map_err(|e| {
                Error::invalid(format!(
                    "{found} keypoints (of {k}) on {} balls: {e}",
                    episode.num_balls()
                ))
            })?
        }
        Some(Truth::Cloth(c)) => Track::cloth_detected(source.name.clone(), keypoints, c),
        None => Track::from_keypoints(source.name.clone(), keypoints),
    }
    .marking_lost(lost))
}

/// An error naming the first step of `rollout` whose prediction is not finite.
fn check_finite(rollout: &Rollout) -> Result<()> {
    let bad = rollout
        .means
        .iter()
        .zip(&rollout.cholesky)
        .position(|(m, c)| {
            m.iter()
                .flatten()
                .chain(c.iter().flatten())
                .any(|v| !v.is_finite())
        });
    match bad {
        Some(s) => Err(Error::invalid(format!(
            "the rollout diverged at step {} (frame {}): the predicted positions are not finite numbers",
            s + 1,
            rollout.first_frame + s
        ))),
        None => Ok(()),
    }
}

/// Mean squared error per step of `rollout` against `truth` (empty without truth).
pub fn rollout_errors(rollout: &Rollout, truth: Option<&[Vec<[f32; 2]>]>) -> Vec<f64> {
    let Some(truth) = truth else {
        return Vec::new();
    };
    rollout
        .means
        .iter()
        .zip(truth)
        .map(|(m, t)| {
            m.iter()
                .zip(t)
                .map(|(p, q)| ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2)) as f64 / 2.0)
                .sum::<f64>()
                / m.len().max(1) as f64
        })
        .collect()
}
