//! An inspected episode in Rerun: what [`crate::inspect::Inspection`] found (frames,
//! keypoints, the inferred graph, the true graph, the belief as frames arrive), each of its
//! branches (predicted versus true futures, divergence from the factual prediction), the
//! tables and legend that explain them, and the layout with one view per branch.

use rerun::RecordingStream;

use super::graph::{self, DrawnPair};
use super::rollout as vr;
use super::{blueprint, paths, style};
use crate::data::relation::RelationKind;
use crate::error::{Error, Result};
use crate::inspect::graph::NamedPair;
use crate::inspect::{Branch, Inspection};
use crate::io::encode_png;

fn rr(e: rerun::RecordingStreamError) -> Error {
    Error::invalid(format!("cannot log to the recording: {e}"))
}

impl From<&NamedPair> for DrawnPair {
    fn from(p: &NamedPair) -> Self {
        DrawnPair {
            i: p.i,
            j: p.j,
            kind: p.relation,
            confidence: p.confidence(),
            param_world: p.param_world,
        }
    }
}

/// Named pairs to draw.
pub fn drawn(pairs: &[NamedPair]) -> Vec<DrawnPair> {
    pairs.iter().map(DrawnPair::from).collect()
}

/// Points of the belief timeline: 40 when graphs come straight from the inference module,
/// 10 when each is refined (a refinement costs about 0.2 s, the inference module 10 ms).
fn belief_points(ins: &Inspection) -> usize {
    if ins.models.causal.model.config.refine.is_some() {
        10
    } else {
        40
    }
}

/// The first predicted frame: where the observation's overlays end and the branches begin.
pub fn prediction_start(ins: &Inspection) -> usize {
    ins.history.end
}

/// Logs the frames, keypoints, the inferred graph (over the frames, as a graph view and as a
/// table), the true graph, the legend, the phases of the timeline and the edge
/// probabilities as frames arrive.
pub fn log_observation(rec: &RecordingStream, ins: &Inspection) -> Result<()> {
    let dt = ins.source.dt_secs();
    let pngs: Vec<Vec<u8>> = ins.source.frames.iter().map(encode_png).collect();
    let pairs = drawn(&ins.inferred_pairs());
    vr::log_observation(
        rec,
        &pngs,
        &ins.track,
        &pairs,
        ins.map,
        dt,
        prediction_start(ins),
    )?;
    let colors: Vec<[u8; 4]> = (0..ins.nodes()).map(style::keypoint_rgba).collect();
    graph::log_graph_view(rec, paths::GRAPH_INFERRED, &pairs, &colors, true)?;
    let truth = graph::true_pairs(ins);
    if let Some(t) = &truth {
        graph::log_graph_view(rec, paths::GRAPH_TRUE, t, &colors, false)?;
    }
    rec.log_static(
        paths::INFO_GRAPH,
        &rerun::TextDocument::from_markdown(graph_markdown(&pairs, truth.as_deref())),
    )
    .map_err(rr)?;
    rec.log_static(
        paths::INFO_LEGEND,
        &rerun::TextDocument::from_markdown(style::legend_markdown()),
    )
    .map_err(rr)?;
    vr::log_phases(
        rec,
        ins.observe.clone(),
        ins.history.clone(),
        ins.history.end..ins.history.end + ins.steps,
    )?;
    vr::log_edge_probability_styles(rec, ins.nodes())?;
    let need = ins.models.causal.model.min_observed_frames();
    let stride = (ins.observe.len() / belief_points(ins)).max(1);
    for end in (ins.observe.start + need..=ins.observe.end).step_by(stride) {
        let probs: Vec<Vec<(RelationKind, f32)>> = ins
            .belief_after(end - ins.observe.start)?
            .into_iter()
            .map(|p| p.probabilities)
            .collect();
        vr::log_edge_probabilities(rec, end - 1, ins.nodes(), &probs)?;
    }
    Ok(())
}

/// The inferred graph as a markdown table, with the true relation of each pair where known.
pub fn graph_markdown(pairs: &[DrawnPair], truth: Option<&[DrawnPair]>) -> String {
    let mut md = String::from("| pair | relation | parameter | confidence |");
    md.push_str(if truth.is_some() {
        " truth |\n|---|---|---|---|---|\n"
    } else {
        "\n|---|---|---|---|\n"
    });
    let param = |p: &DrawnPair| match (p.kind, p.param_world) {
        (RelationKind::Spring, Some(v)) => format!("rest {v:.0}"),
        (RelationKind::Rod, Some(v)) => format!("length {v:.0}"),
        _ => "-".into(),
    };
    for p in pairs {
        md.push_str(&format!(
            "| {}-{} | {} | {} | {:.0}% |",
            p.i,
            p.j,
            p.kind,
            param(p),
            100.0 * p.confidence
        ));
        if let Some(truth) = truth {
            let t = truth.iter().find(|q| (q.i, q.j) == (p.i, p.j));
            md.push_str(&match t {
                Some(q) => format!(" {} {} |", q.kind, param(q)),
                None => " none |".into(),
            });
        }
        md.push('\n');
    }
    md
}

/// The branches as a markdown table: edits, where the truth comes from, error against it and
/// divergence from `factual` at the last step, and the keypoint the edit moved most.
pub fn branches_markdown(branches: &[&Branch], factual: Option<&Branch>) -> String {
    let mut md = String::from(
        "| branch | edits | truth | error at the last step | moved from factual (mean) | moved most |\n|---|---|---|---|---|---|\n",
    );
    for b in branches {
        let edits = if b.edits.is_empty() {
            "-".to_string()
        } else {
            b.edits.join(", ")
        };
        let truth = match (b.errors.is_empty(), b.resimulated) {
            (true, _) => "none",
            (false, true) => "re-simulated",
            (false, false) => "observed",
        };
        let error = b
            .errors
            .last()
            .map_or("-".into(), |e| format!("{e:.4} (step {})", b.errors.len()));
        let (mean, most) = match factual.filter(|f| f.name != b.name) {
            Some(f) => {
                let d = b.divergence(f);
                match d.last() {
                    Some(row) => {
                        let mean = row.iter().sum::<f64>() / row.len().max(1) as f64;
                        let (k, v) = row
                            .iter()
                            .enumerate()
                            .max_by(|a, b| a.1.total_cmp(b.1))
                            .map_or((0, 0.0), |(k, v)| (k, *v));
                        (format!("{mean:.4}"), format!("kp {k} ({v:.4})"))
                    }
                    None => ("-".into(), "-".into()),
                }
            }
            None => ("-".into(), "-".into()),
        };
        md.push_str(&format!(
            "| {} | {edits} | {truth} | {error} | {mean} | {most} |\n",
            b.name
        ));
    }
    md
}

/// Logs `branch` of `ins` as the `index`-th branch of the recording (its colour in plots):
/// its predicted and true trajectories, uncertainty, errors and divergence from `factual`.
pub fn log_branch(
    rec: &RecordingStream,
    ins: &Inspection,
    branch: &Branch,
    index: usize,
    factual: Option<&Branch>,
) -> Result<()> {
    let graph = drawn(&branch.graph);
    vr::log_branch(
        rec,
        &vr::Branch {
            name: &branch.name,
            graph: &graph,
            first_frame: branch.first_frame,
            means: &branch.rollout.means,
            spread: &branch.rollout.spread,
            truth: branch.truth.as_deref(),
        },
        factual
            .filter(|f| f.name != branch.name)
            .map(|f| f.rollout.means.as_slice()),
        style::branch_rgba(index),
        ins.map,
        ins.source.dt_secs(),
    )
}

/// Logs the branches of a recording from `new_from` on (in order; the colour of each is its
/// place), then the branch table and the layout with one view per branch. A session calls
/// it after each re-roll with all its branches so far and `new_from` at the new one: the
/// table and the layout are re-sent, the branches logged before are not logged again.
pub fn log_branches(
    rec: &RecordingStream,
    ins: &Inspection,
    branches: &[&Branch],
    factual: Option<&Branch>,
    new_from: usize,
) -> Result<()> {
    for (index, b) in branches.iter().enumerate().skip(new_from) {
        log_branch(rec, ins, b, index, factual)?;
    }
    rec.log_static(
        paths::INFO_BRANCHES,
        &rerun::TextDocument::from_markdown(branches_markdown(branches, factual)),
    )
    .map_err(rr)?;
    layout(ins, branches)
        .send(
            rec,
            rerun::blueprint::BlueprintActivation {
                make_active: true,
                make_default: true,
            },
        )
        .map_err(rr)
}

/// The layout of an inspection recording with these branches.
pub fn layout(ins: &Inspection, branches: &[&Branch]) -> rerun::blueprint::Blueprint {
    let panes: Vec<blueprint::BranchPane> = branches
        .iter()
        .enumerate()
        .map(|(index, b)| blueprint::BranchPane {
            name: b.name.clone(),
            title: if b.edits.is_empty() {
                b.name.clone()
            } else {
                format!("{}: {}", b.name, b.edits.join(", "))
            },
            edited: !b.edits.is_empty(),
            color: style::branch_rgba(index),
        })
        .collect();
    let chosen: Vec<String> = ins
        .inferred_pairs()
        .iter()
        .map(|p| paths::edge_probability(p.i, p.j, p.relation))
        .collect();
    let start = prediction_start(ins);
    blueprint::inspection(
        &panes,
        &chosen,
        start..start + ins.steps,
        graph::true_pairs(ins).is_some(),
    )
}
