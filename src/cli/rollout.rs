//! `vcdn rollout`: infer the graph of an episode from its observed frames, roll the dynamics
//! out after a history window, and record it all (frames, keypoints, the inferred graph, the
//! true graph when simulated, predicted versus true futures, errors, edge probabilities).
//!
//! [`Inspection`] is the shared core of `rollout`, `counterfactual`, `session` and `demo`.

use std::ops::Range;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context as _};
use candle_core::Device;
use clap::Args;
use serde::Serialize;

use super::common::RecordingArgs;
use super::infer::{check_motion, named_pairs, parse_range, PairOut};
use super::source::{Source, SourceArgs};
use crate::data::edit::Edit;
use crate::data::relation::{self, Relation, RelationKind};
use crate::eval::graph::ParamCalibration;
use crate::eval::keypoints::normalised_truth;
use crate::model::checkpoint::{load_perception, write_atomic, LoadedPerception};
use crate::model::discovery::{
    infer_graphs, load_causal, rollout_track, InferredGraph, LoadedCausal, PairGraph, Rollout,
    Variant,
};
use crate::model::tracks::{detect_keypoints, Track};
use crate::sim::generate::encode_png;
use crate::sim::multibody::resimulate_edited;
use crate::viz::recording::Recording;
use crate::viz::rollout::{self as vr, Branch, DrawnPair, PixelMap};
use crate::viz::{self, paths};

/// Arguments shared by the inspection commands.
#[derive(Debug, Clone, Args)]
pub struct InspectArgs {
    /// Checkpoint folder with perception and inference + dynamics weights.
    #[arg(long, default_value = "checkpoints/ball")]
    pub checkpoint: PathBuf,
    #[command(flatten)]
    pub source: SourceArgs,
    /// Frames the graph is inferred from, `A..B` (default `0..100`, shortened to leave room
    /// for the history and one predicted frame).
    #[arg(long, value_name = "A..B")]
    pub observe: Option<String>,
    /// History frames before the rollout (must be the model's; default the model's).
    #[arg(long)]
    pub history: Option<usize>,
    /// Predicted frames.
    #[arg(long, default_value_t = 40)]
    pub steps: usize,
}

/// Everything an inspection command works from.
pub struct Inspection {
    pub source: Source,
    pub perception: LoadedPerception,
    pub causal: LoadedCausal,
    pub baseline: Option<LoadedCausal>,
    pub track: Track,
    pub map: PixelMap,
    pub observe: Range<usize>,
    pub history: Range<usize>,
    pub steps: usize,
    pub inferred: InferredGraph,
    pub calibration: Vec<ParamCalibration>,
    pub device: Device,
}

/// The JSON of a rollout branch.
#[derive(Debug, Clone, Serialize)]
pub struct BranchOut {
    pub name: String,
    pub graph: Vec<PairOut>,
    pub first_frame: usize,
    /// Mean squared error over keypoints per step (normalised units), where truth exists.
    pub errors: Vec<f64>,
    pub rollout: Rollout,
}

impl Inspection {
    /// Loads the checkpoint, opens the source, detects keypoints and infers the graph.
    pub fn prepare(args: &InspectArgs) -> anyhow::Result<Self> {
        let device = Device::Cpu;
        let perception = load_perception(&args.checkpoint, &device)?;
        let causal = load_causal(&args.checkpoint, Variant::Full, &device)?;
        let baseline = load_causal(&args.checkpoint, Variant::Baseline, &device).ok();
        let h = causal.model.dynamics.config.history;
        if let Some(req) = args.history {
            if req != h {
                bail!(
                    "--history {req}: the dynamics of {} was trained with a history of {h} frames",
                    args.checkpoint.display()
                );
            }
        }
        if args.steps == 0 {
            bail!("--steps must be at least 1");
        }
        let source = args.source.open()?;
        let len = source.frames.len();
        let observe = match &args.observe {
            Some(spec) => parse_range(spec, len)?,
            None => 0..100.min(len.saturating_sub(h + 1)).max(1),
        };
        let need = causal.model.min_observed_frames();
        if observe.len() < need {
            bail!(
                "{} observed frames ({}..{}) are too few: the model needs at least {need}",
                observe.len(),
                observe.start,
                observe.end
            );
        }
        let history = observe.end..observe.end + h;
        if history.end > len {
            bail!(
                "the history {}..{} needs {} frames, the source has {len}: observe fewer frames",
                history.start,
                history.end,
                history.end
            );
        }
        let k = perception.config.num_keypoints;
        let bar = super::common::progress(len as u64, "keypoints");
        let mut keypoints = Vec::with_capacity(len);
        for chunk in source.frames.chunks(64) {
            keypoints.extend(detect_keypoints(&perception.model, chunk, 64, &device)?);
            bar.inc(chunk.len() as u64);
        }
        bar.finish_and_clear();
        let track = match (&source.truth, &source.cloth) {
            (Some(t), _) => Track::detected(source.name.clone(), keypoints, &t.episode)
                .with_context(|| format!("{k} keypoints on {} balls", t.episode.num_balls()))?,
            // A cloth episode's frames: the drags are known, so predictions use them.
            (None, Some(c)) => Track::cloth_detected(source.name.clone(), keypoints, c),
            (None, None) => Track::from_keypoints(source.name.clone(), keypoints),
        };
        let observed = Track {
            keypoints: track.keypoints[observe.clone()].to_vec(),
            ..track.clone()
        };
        check_motion(
            &observed,
            &format!(
                "frames {}..{} of {}",
                observe.start, observe.end, source.name
            ),
        )?;
        let inferred = infer_graphs(
            &causal.model,
            &[&track],
            observe.start,
            observe.len(),
            &device,
        )?
        .remove(0);
        let (w, hgt) = source.frames[0].dimensions();
        let map = PixelMap {
            width: w,
            height: hgt,
            map_size: perception.config.map_size(),
        };
        let calibration = causal.section.param_calibration.clone().unwrap_or_default();
        Ok(Inspection {
            source,
            perception,
            causal,
            baseline,
            track,
            map,
            observe,
            history,
            steps: args.steps,
            inferred,
            calibration,
            device,
        })
    }

    pub fn nodes(&self) -> usize {
        self.track.num_nodes()
    }

    /// The inferred graph, named.
    pub fn inferred_pairs(&self) -> Vec<PairOut> {
        named_pairs(
            &self.inferred,
            &self.causal.relation_names,
            &self.calibration,
            self.nodes(),
        )
    }

    /// A definite graph as named pairs (confidence 1 where `graph` differs from inference).
    pub fn pairs_of(&self, graph: &PairGraph) -> Vec<PairOut> {
        let inferred = PairGraph::from_inferred(&self.inferred);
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
            &self.causal.relation_names,
            &self.calibration,
            self.nodes(),
        )
    }

    /// Named pairs to draw.
    pub fn drawn(pairs: &[PairOut]) -> Vec<DrawnPair> {
        pairs
            .iter()
            .map(|p| DrawnPair {
                i: p.i,
                j: p.j,
                kind: p.relation,
                confidence: p
                    .probabilities
                    .iter()
                    .find(|(k, _)| *k == p.relation)
                    .map_or(1.0, |(_, q)| *q),
                param_world: p.param_world,
            })
            .collect()
    }

    /// Rolls the dynamics out under `graph` from the history window.
    pub fn roll(&self, graph: &PairGraph) -> anyhow::Result<Rollout> {
        Ok(rollout_track(
            &self.causal.model,
            &self.track,
            self.history.start,
            self.steps,
            graph,
            &self.device,
        )?)
    }

    /// The true positions of every keypoint over the rollout frames, where known: the balls
    /// they follow (simulated; `positions` overrides the episode, e.g. a re-simulation), or
    /// the detected keypoints (a video).
    pub fn truth(
        &self,
        rollout: &Rollout,
        positions: Option<&[Vec<[f64; 2]>]>,
    ) -> Option<Vec<Vec<[f32; 2]>>> {
        let frames = rollout.first_frame..rollout.first_frame + rollout.means.len();
        match (&self.track.truth, &self.source.truth) {
            (Some(t), Some(sim)) => {
                let n = self.nodes();
                let mut node_ball = vec![None; n];
                for (b, &k) in t.ball_to_node.iter().enumerate() {
                    node_ball[k] = Some(b);
                }
                let rows: Vec<Vec<[f32; 2]>> = frames
                    .filter(|&f| f < positions.map_or(sim.episode.num_frames(), |p| p.len()))
                    .map(|f| {
                        (0..n)
                            .map(|k| match node_ball[k] {
                                Some(b) => {
                                    let p =
                                        positions.map_or(sim.episode.position(f, b), |p| p[f][b]);
                                    let q = normalised_truth(p);
                                    [q[0] as f32, q[1] as f32]
                                }
                                None => self.track.keypoints.get(f).map_or([0.0; 2], |r| r[k]),
                            })
                            .collect()
                    })
                    .collect();
                (!rows.is_empty()).then_some(rows)
            }
            _ => {
                let rows: Vec<Vec<[f32; 2]>> = frames
                    .filter_map(|f| self.track.keypoints.get(f).cloned())
                    .collect();
                (!rows.is_empty()).then_some(rows)
            }
        }
    }

    /// Mean squared error per step of `rollout` against `truth`.
    pub fn errors(rollout: &Rollout, truth: Option<&[Vec<[f32; 2]>]>) -> Vec<f64> {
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

    /// The inferred graph with `edits` applied (relation names to learned types; lengths to
    /// the model's parameter through the calibration).
    pub fn edited(&self, base: &PairGraph, edits: &[Edit]) -> anyhow::Result<PairGraph> {
        let mut g = base.clone();
        let names = &self.causal.relation_names;
        for e in edits {
            let p = relation::pair_index(e.i, e.j);
            let learned = names.iter().position(|n| *n == e.kind).with_context(|| {
                format!(
                    "the model has no edge type named {} (its types: {names:?})",
                    e.kind
                )
            })?;
            let calibration = self.calibration.iter().find(|c| c.kind == e.kind);
            let param = match (e.param, calibration) {
                (Some(v), Some(c)) => c.to_model(v) as f32,
                (Some(_), None) if e.kind != RelationKind::None => bail!(
                    "the checkpoint has no calibration of {} lengths, so '{}' cannot be set; leave the length out",
                    e.kind,
                    match e.kind { RelationKind::Spring => "rest", _ => "length" }
                ),
                _ if names[base.types[p]] == e.kind => base.params[p],
                (None, Some(c)) => {
                    // A new relation at the keypoints' current distance.
                    let last = &self.track.keypoints[self.history.end - 1];
                    let d = ((last[e.i][0] - last[e.j][0]).powi(2) + (last[e.i][1] - last[e.j][1]).powi(2)).sqrt();
                    c.to_model(d as f64 * 80.0) as f32
                }
                _ => base.params[p],
            };
            g.types[p] = learned;
            g.params[p] = param;
        }
        Ok(g)
    }

    /// For a simulated source: the true positions under `edits` (re-simulated by rapier from
    /// the same state and forces, the edit acting from the last history frame on).
    pub fn resimulate(&self, edits: &[Edit]) -> anyhow::Result<Option<Vec<Vec<[f64; 2]>>>> {
        let (Some(sim), Some(truth)) = (&self.source.truth, &self.track.truth) else {
            return Ok(None);
        };
        let mut relations: Vec<Relation> = sim.episode.relations.clone();
        let n = self.nodes();
        let mut node_ball = vec![None; n];
        for (b, &k) in truth.ball_to_node.iter().enumerate() {
            node_ball[k] = Some(b);
        }
        let from = self.history.end - 1;
        for e in edits {
            let (Some(a), Some(b)) = (node_ball[e.i], node_ball[e.j]) else {
                bail!(
                    "keypoint {} or {} follows no ball, so the edit cannot be re-simulated",
                    e.i,
                    e.j
                );
            };
            let idx = relation::pair_index(a, b);
            let r = &mut relations[idx];
            let distance = {
                let (p, q) = (sim.episode.position(from, a), sim.episode.position(from, b));
                (p[0] - q[0]).hypot(p[1] - q[1])
            };
            r.param = match (e.kind, e.param) {
                (RelationKind::None, _) => 0.0,
                (_, Some(v)) => v,
                (k, None) if k == r.kind => r.param,
                _ => distance,
            };
            r.kind = e.kind;
        }
        let episode = resimulate_edited(
            &sim.config,
            &sim.scene,
            &sim.episode.actions,
            from,
            &relations,
        )?;
        Ok(Some(
            (0..episode.num_frames())
                .map(|t| episode.positions(t))
                .collect(),
        ))
    }

    /// Rolls the no-inference baseline out from the history window under a graph drawn from
    /// its prior (seeded, so figures and recordings agree).
    pub fn baseline_rollout(&self) -> anyhow::Result<Rollout> {
        let b = self
            .baseline
            .as_ref()
            .context("the checkpoint has no baseline weights (train them with `vcdn train dynamics --variant baseline`)")?;
        let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(0);
        let (k, a) = self.track.window(0, 1, &self.device)?;
        let post = b.model.posterior(
            &crate::model::graph::Topology::new(self.nodes(), &self.device)?,
            &k,
            &a,
        )?;
        let drawn = b.model.hard_graph(&post, &mut rng)?;
        let types: Vec<Vec<f32>> = drawn.weights.squeeze(0)?.to_vec2()?;
        let prior_graph = PairGraph {
            types: types
                .iter()
                .map(|row| row.iter().position(|&v| v > 0.5).unwrap_or(0))
                .collect(),
            params: vec![0.0; types.len()],
        };
        Ok(rollout_track(
            &b.model,
            &self.track,
            self.history.start,
            self.steps,
            &prior_graph,
            &self.device,
        )?)
    }

    /// Logs the frames, keypoints, inferred graph (overlay and graph view), the true graph,
    /// the phases and the edge probabilities as the observation grows.
    pub fn log_observation(&self, rec: &rerun::RecordingStream) -> anyhow::Result<()> {
        let dt = self
            .source
            .truth
            .as_ref()
            .map_or(0.02, |t| t.episode.dt_secs);
        let pngs: Vec<Vec<u8>> = self.source.frames.iter().map(encode_png).collect();
        let pairs = self.inferred_pairs();
        vr::log_observation(
            rec,
            &pngs,
            &self.track.keypoints,
            &Self::drawn(&pairs),
            self.map,
            dt,
        )?;
        let first: Vec<[f32; 2]> = self.track.keypoints[self.observe.start]
            .iter()
            .map(|p| self.map.keypoint(*p))
            .collect();
        vr::log_graph_view(rec, paths::GRAPH_INFERRED, &Self::drawn(&pairs), &first)?;
        if let Some(sim) = &self.source.truth {
            viz::episode::log_graph(rec, paths::GRAPH_TRUE, &sim.episode, sim.view)?;
        }
        vr::log_phases(
            rec,
            self.observe.clone(),
            self.history.clone(),
            self.history.end..self.history.end + self.steps,
        )?;
        vr::log_edge_probability_styles(rec, self.nodes())?;
        let need = self.causal.model.min_observed_frames();
        // The belief as frames arrive: 40 points, or 10 when every graph is refined (a
        // refinement costs about 0.2 s, the inference module alone 10 ms).
        let points = if self.causal.model.config.refine.is_some() {
            10
        } else {
            40
        };
        let stride = (self.observe.len() / points).max(1);
        let ends: Vec<usize> = (self.observe.start + need..=self.observe.end)
            .step_by(stride)
            .collect();
        for end in ends {
            let g = infer_graphs(
                &self.causal.model,
                &[&self.track],
                self.observe.start,
                end - self.observe.start,
                &self.device,
            )?
            .remove(0);
            let named = named_pairs(
                &g,
                &self.causal.relation_names,
                &self.calibration,
                self.nodes(),
            );
            let probs: Vec<Vec<(RelationKind, f32)>> =
                named.into_iter().map(|p| p.probabilities).collect();
            vr::log_edge_probabilities(rec, end - 1, self.nodes(), &probs)?;
        }
        Ok(())
    }

    /// Rolls out under `graph`, logs it as branch `name` with its truth, and returns its JSON.
    pub fn log_branch(
        &self,
        rec: Option<&rerun::RecordingStream>,
        name: &str,
        graph: &PairGraph,
        positions: Option<&[Vec<[f64; 2]>]>,
    ) -> anyhow::Result<BranchOut> {
        let rollout = self.roll(graph)?;
        let truth = self.truth(&rollout, positions);
        let pairs = self.pairs_of(graph);
        if let Some(rec) = rec {
            let dt = self
                .source
                .truth
                .as_ref()
                .map_or(0.02, |t| t.episode.dt_secs);
            let drawn = Self::drawn(&pairs);
            let branch = Branch {
                name,
                graph: &drawn,
                first_frame: rollout.first_frame,
                means: &rollout.means,
                cholesky: &rollout.cholesky,
                truth: truth.as_deref(),
            };
            vr::log_branch(rec, &branch, self.map, dt)?;
        }
        Ok(BranchOut {
            name: name.into(),
            graph: pairs,
            first_frame: rollout.first_frame,
            errors: Self::errors(&rollout, truth.as_deref()),
            rollout,
        })
    }
}

/// Arguments of `vcdn rollout`.
#[derive(Debug, Args)]
pub struct RolloutArgs {
    #[command(flatten)]
    pub inspect: InspectArgs,
    /// Also roll out the no-inference baseline (when the checkpoint has one).
    #[arg(long)]
    pub baseline: bool,
    /// Write the inferred graph and the per-step errors to this JSON file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// Writes `value` as pretty JSON atomically.
pub fn write_json(path: &Path, value: &impl Serialize) -> anyhow::Result<()> {
    write_atomic(path, &serde_json::to_vec_pretty(value)?)?;
    Ok(())
}

/// Prints the per-step errors of branches (every 10 steps).
pub fn print_errors(branches: &[&BranchOut]) {
    if branches.iter().all(|b| b.errors.is_empty()) {
        return;
    }
    let mut header = String::from("| step |");
    for b in branches {
        header.push_str(&format!(" {} |", b.name));
    }
    println!("\n{header}\n|{}", "---|".repeat(branches.len() + 1));
    let steps = branches.iter().map(|b| b.errors.len()).max().unwrap_or(0);
    for s in (0..steps).filter(|s| *s == 0 || (s + 1) % 10 == 0 || s + 1 == steps) {
        let mut row = format!("| {} |", s + 1);
        for b in branches {
            row.push_str(
                &b.errors
                    .get(s)
                    .map_or(" - |".into(), |e| format!(" {e:.5} |")),
            );
        }
        println!("{row}");
    }
}

/// Prints a named graph as a table.
pub fn print_graph(pairs: &[PairOut]) {
    println!("| pair | relation | confidence | length (world units) |\n|---|---|---|---|");
    for p in pairs {
        let conf = p
            .probabilities
            .iter()
            .find(|(k, _)| *k == p.relation)
            .map_or(1.0, |(_, q)| *q);
        let len = p.param_world.map_or("-".into(), |v| format!("{v:.1}"));
        println!(
            "| {}-{} | {} | {:.0}% | {len} |",
            p.i,
            p.j,
            p.relation,
            100.0 * conf
        );
    }
}

/// Runs `vcdn rollout`.
pub fn run(args: RolloutArgs) -> anyhow::Result<()> {
    let ins = Inspection::prepare(&args.inspect)?;
    let rec = match args.recording.sink(None) {
        Some(sink) => Some(Recording::open(
            &sink,
            "rollout",
            viz::blueprint::rollout(),
        )?),
        None => None,
    };
    let stream = rec.as_ref().map(|r| &r.rec);
    if let Some(s) = stream {
        ins.log_observation(s)?;
    }
    let graph = PairGraph::from_inferred(&ins.inferred);
    let factual = ins.log_branch(stream, "factual", &graph, None)?;
    let mut branches = vec![factual];
    if args.baseline {
        let rollout = ins.baseline_rollout()?;
        let truth = ins.truth(&rollout, None);
        if let Some(s) = stream {
            let branch = Branch {
                name: "baseline",
                graph: &[],
                first_frame: rollout.first_frame,
                means: &rollout.means,
                cholesky: &rollout.cholesky,
                truth: truth.as_deref(),
            };
            let dt = ins
                .source
                .truth
                .as_ref()
                .map_or(0.02, |t| t.episode.dt_secs);
            vr::log_branch(s, &branch, ins.map, dt)?;
        }
        branches.push(BranchOut {
            name: "baseline".into(),
            graph: Vec::new(),
            first_frame: rollout.first_frame,
            errors: Inspection::errors(&rollout, truth.as_deref()),
            rollout,
        });
    }
    println!(
        "{}: graph from frames {}..{}, history {}..{}, {} predicted frames\n",
        ins.source.name,
        ins.observe.start,
        ins.observe.end,
        ins.history.start,
        ins.history.end,
        ins.steps
    );
    print_graph(&branches[0].graph);
    print_errors(&branches.iter().collect::<Vec<_>>());
    if let Some(path) = &args.json {
        write_json(
            path,
            &serde_json::json!({
                "source": ins.source.name,
                "checkpoint": args.inspect.checkpoint.display().to_string(),
                "observed": [ins.observe.start, ins.observe.end],
                "history": [ins.history.start, ins.history.end],
                "steps": ins.steps,
                "inferred_graph": branches[0].graph,
                "true_graph": ins.source.truth.as_ref().map(|t| t.episode.relations.clone()),
                "branches": branches,
            }),
        )?;
    }
    if let Some(rec) = rec {
        rec.finish()?;
    }
    Ok(())
}
