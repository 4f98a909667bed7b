//! The figures of an inspected episode, built from what the pipeline found: the keypoint
//! panel of a perception model on a video, the discovery-and-prediction panel and the
//! counterfactual panel of an [`Inspection`].

use std::ops::Range;

use candle_core::Device;
use image::RgbImage;

use super::dynamics::{FigureBranch, RolloutFigure};
use super::keypoints::{heatmaps_over, KeypointColumn, KeypointFigure};
use crate::data::edit::Edit;
use crate::error::{Error, Result};
use crate::inspect::keypoints::reconstructions;
use crate::inspect::Inspection;
use crate::model::perception::{PixelMap, Transporter};
use crate::model::tracks::spare_keypoints;
use crate::sim::render::render_frame;
use crate::viz::inspection::drawn;
use crate::viz::perception::{
    fade_spare_heatmaps, heatmap_image, model_image_to_rgb, peak_normalised,
};

/// What a keypoint panel shows.
pub struct KeypointPanel<'a> {
    /// Title above the panel.
    pub title: String,
    /// Every frame of the video.
    pub frames: &'a [RgbImage],
    /// Frames shown as columns.
    pub columns: &'a [usize],
    /// The frame reconstructions start from.
    pub reference: usize,
    /// Frames of the animation (empty for a still figure).
    pub animate: Range<usize>,
    /// Side of one image cell, in logical pixels.
    pub cell: f64,
}

/// The keypoint panel of `model` on `panel.frames`.
pub fn keypoint_figure(
    model: &Transporter,
    panel: &KeypointPanel,
    device: &Device,
) -> Result<KeypointFigure> {
    let frames = panel.frames;
    let len = frames.len();
    if let Some(&bad) = panel
        .columns
        .iter()
        .chain([&panel.reference])
        .chain(panel.animate.clone().last().as_ref())
        .find(|&&f| f >= len)
    {
        return Err(Error::invalid(format!(
            "frame {bad} is out of range: the video has {len} frames"
        )));
    }
    let (w, h) = frames[0].dimensions();
    let map = PixelMap::of(model, w, h);
    let columns_of = |picked: &[usize]| -> Result<Vec<KeypointColumn>> {
        let shown: Vec<RgbImage> = picked.iter().map(|&t| frames[t].clone()).collect();
        let det = model.detect(&shown, true, device, &mut |_| ())?;
        let heat = det.heatmaps.as_deref().unwrap_or_default();
        let rec = reconstructions(model, &frames[panel.reference], &shown, device)?;
        // As in recordings: keypoints that find no object in these frames are drawn faint.
        let spare = spare_keypoints(&det.spread);
        picked
            .iter()
            .enumerate()
            .map(|(k, &t)| {
                let heat = fade_spare_heatmaps(&peak_normalised(&heat[k], map.map_size)?, &spare)?;
                let heatmap = heatmap_image(&heat, w.max(h))?;
                Ok(KeypointColumn {
                    frame_index: t,
                    frame: frames[t].clone(),
                    keypoints: det.keypoints[k].iter().map(|p| map.keypoint(*p)).collect(),
                    heatmaps: heatmaps_over(&frames[t], &heatmap),
                    reconstruction: model_image_to_rgb(&rec[k])?,
                })
            })
            .collect()
    };
    let animation: Vec<usize> = panel.animate.clone().collect();
    Ok(KeypointFigure {
        title: panel.title.clone(),
        columns: columns_of(panel.columns)?,
        animation: if animation.is_empty() {
            Vec::new()
        } else {
            columns_of(&animation)?
        },
        num_keypoints: model.config.num_keypoints,
        reference_frame: panel.reference,
        cell: panel.cell,
    })
}

/// Normalised keypoints to frame pixels, per step.
fn to_pixels(ins: &Inspection, rows: &[Vec<[f32; 2]>]) -> Vec<Vec<[f32; 2]>> {
    rows.iter()
        .map(|r| r.iter().map(|p| ins.map.keypoint(*p)).collect())
        .collect()
}

/// Frames behind the rollout steps: the source's own (the true future).
fn future_frames(ins: &Inspection, first: usize, steps: usize) -> Vec<RgbImage> {
    (first..first + steps)
        .filter_map(|f| ins.source.frames.get(f).cloned())
        .collect()
}

/// The keypoints at the last history frame (where every rollout starts), in frame pixels.
fn start(ins: &Inspection) -> (usize, Vec<[f32; 2]>, RgbImage) {
    let t = ins.history.end - 1;
    let kp = ins.track.keypoints[t]
        .iter()
        .map(|p| ins.map.keypoint(*p))
        .collect();
    (t, kp, ins.source.frames[t].clone())
}

/// The discovery-and-prediction panel: the true graph (where known), the inferred graph and
/// optionally the baseline, at the rollout `steps` (1-based).
pub fn dynamics_figure(
    ins: &Inspection,
    steps: Vec<usize>,
    baseline: bool,
    cell: f64,
) -> Result<RolloutFigure> {
    let (t0, start_kp, start_frame) = start(ins);
    let factual = ins.branch("V-CDN", &ins.inferred_graph(), None)?;
    let frames = future_frames(ins, factual.first_frame, factual.rollout.means.len());
    let truth_px = factual.truth.as_deref().map(|t| to_pixels(ins, t));
    let mut branches = Vec::new();
    if let Some(g) = crate::viz::graph::true_pairs(ins) {
        branches.push(FigureBranch {
            label: "truth".into(),
            graph: g,
            show_confidence: false,
            marked: Vec::new(),
            predicted: Vec::new(),
            truth: truth_px.clone(),
            frames: frames.clone(),
            errors: Vec::new(),
        });
    }
    branches.push(FigureBranch {
        label: "V-CDN".into(),
        graph: drawn(&ins.inferred_pairs()),
        show_confidence: true,
        marked: Vec::new(),
        predicted: to_pixels(ins, &factual.rollout.means),
        truth: truth_px.clone(),
        frames: frames.clone(),
        errors: factual.errors.clone(),
    });
    if baseline {
        let b = ins.baseline_branch()?;
        branches.push(FigureBranch {
            label: "baseline".into(),
            graph: Vec::new(),
            show_confidence: false,
            marked: Vec::new(),
            predicted: to_pixels(ins, &b.rollout.means),
            truth: truth_px,
            frames,
            errors: b.errors,
        });
    }
    Ok(RolloutFigure {
        title: ins.source.name.clone(),
        subtitle: format!(
            "graph inferred from frames {}..{}; {} steps predicted from frame {t0}; solid: predicted, dashed: true",
            ins.observe.start, ins.observe.end, ins.steps
        ),
        start_frame,
        start_index: t0,
        start_keypoints: start_kp,
        branches,
        steps,
        cell,
        side_by_side: false,
    })
}

/// The counterfactual panel: factual and counterfactual (under `edits`, described by
/// `label`) side by side, the edited edges marked, at the rollout `steps` (1-based).
pub fn counterfactual_figure(
    ins: &Inspection,
    edits: &[Edit],
    label: &str,
    steps: Vec<usize>,
    cell: f64,
) -> Result<RolloutFigure> {
    let (t0, start_kp, start_frame) = start(ins);
    let factual = ins.branch("factual", &ins.inferred_graph(), None)?;
    let resimulated = ins.resimulate(edits)?;
    let edited = ins.edited(&ins.inferred_graph(), edits)?;
    let counter = ins.branch("counterfactual", &edited, resimulated.as_deref())?;
    let marked: Vec<(usize, usize)> = edits.iter().map(|e| (e.i, e.j)).collect();
    let f_frames = future_frames(ins, factual.first_frame, factual.rollout.means.len());
    // The counterfactual world's frames: rendered from the re-simulation where there is one;
    // otherwise the start frame (a video cannot show what did not happen).
    let c_frames = match (&resimulated, ins.source.ball_truth()) {
        (Some(pos), Some((episode, view))) => (counter.first_frame
            ..counter.first_frame + counter.rollout.means.len())
            .filter_map(|f| pos.get(f))
            .map(|p| render_frame(p, episode.radius, view))
            .collect(),
        _ => vec![start_frame.clone()],
    };
    let branches = vec![
        FigureBranch {
            label: "factual".into(),
            graph: drawn(&ins.inferred_pairs()),
            show_confidence: true,
            marked: marked.clone(),
            predicted: to_pixels(ins, &factual.rollout.means),
            truth: factual.truth.as_deref().map(|t| to_pixels(ins, t)),
            frames: f_frames,
            errors: factual.errors.clone(),
        },
        FigureBranch {
            label: "counterfactual".into(),
            graph: drawn(&counter.graph),
            show_confidence: false,
            marked,
            predicted: to_pixels(ins, &counter.rollout.means),
            truth: counter.truth.as_deref().map(|t| to_pixels(ins, t)),
            frames: c_frames,
            errors: counter.errors.clone(),
        },
    ];
    Ok(RolloutFigure {
        title: ins.source.name.clone(),
        subtitle: format!(
            "edits {label} from frame {t0}; {}",
            if resimulated.is_some() {
                "counterfactual truth re-simulated"
            } else {
                "no counterfactual truth (a video)"
            }
        ),
        start_frame,
        start_index: t0,
        start_keypoints: start_kp,
        branches,
        steps,
        cell,
        side_by_side: true,
    })
}
