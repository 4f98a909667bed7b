//! `vcdn keypoints`: detect keypoints on any video with a perception checkpoint, write them
//! as JSON and show frames, keypoints, heatmaps, trails and reconstructions in Rerun.

use std::path::PathBuf;

use anyhow::Context as _;
use candle_core::{Device, IndexOp, Tensor};
use clap::Args;
use serde::Serialize;

use super::common::{progress, RecordingArgs};
use crate::data::video::Video;
use crate::model::checkpoint::{load_perception, write_atomic};
use crate::model::perception::{keypoint_to_image_fraction, preprocess, Transporter};
use crate::viz::{self, paths, recording::Recording};

/// Arguments of `vcdn keypoints`.
#[derive(Debug, Args)]
pub struct KeypointsArgs {
    /// Perception checkpoint: a checkpoint folder or a .safetensors file.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// Video: a frame folder, a GIF, or a container ffmpeg reads.
    #[arg(long)]
    pub video: PathBuf,
    /// Write per-frame keypoints (pixels and normalised coordinates) to this JSON file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Frames per forward pass.
    #[arg(long, default_value_t = 64)]
    pub batch: usize,
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// One keypoint in one frame.
#[derive(Debug, Clone, Serialize)]
pub struct KeypointJson {
    /// Column in frame pixels (pixel edges at integers).
    pub x_px: f64,
    /// Row in frame pixels.
    pub y_px: f64,
    /// Normalised x in [-1, 1] (rightward), the model's own coordinate.
    pub x: f64,
    /// Normalised y in [-1, 1] (downward).
    pub y: f64,
}

/// What `--json` writes.
#[derive(Debug, Clone, Serialize)]
pub struct KeypointsFile {
    pub checkpoint: String,
    pub video: String,
    pub frame_width: u32,
    pub frame_height: u32,
    pub num_keypoints: usize,
    /// `keypoints[t][k]`.
    pub keypoints: Vec<Vec<KeypointJson>>,
}

/// What [`detect`] finds in a video.
pub struct Detections {
    /// `keypoints[t][k]`, in [-1, 1].
    pub keypoints: Vec<Vec<[f64; 2]>>,
    /// Per frame, the softmax heatmaps `[K, h*w]`.
    pub softmax: Vec<Tensor>,
}

/// Keypoints and softmax heatmaps of every frame.
pub fn detect(
    model: &Transporter,
    frames: &[image::RgbImage],
    batch: usize,
    device: &Device,
) -> anyhow::Result<Detections> {
    let mut keypoints = Vec::with_capacity(frames.len());
    let mut heatmaps = Vec::with_capacity(frames.len());
    let bar = progress(frames.len() as u64, "keypoints");
    for chunk in frames.chunks(batch.max(1)) {
        let x = preprocess(chunk, model.config.image_size, device)?;
        let (kp, prob) = model.keypoint_predictor.keypoints_and_softmax(&x, false)?;
        let kp: Vec<Vec<Vec<f32>>> = kp.to_vec3()?;
        for (t, frame) in kp.iter().enumerate() {
            keypoints.push(frame.iter().map(|p| [p[0] as f64, p[1] as f64]).collect());
            heatmaps.push(prob.i(t)?);
        }
        bar.inc(chunk.len() as u64);
    }
    bar.finish_and_clear();
    Ok(Detections {
        keypoints,
        softmax: heatmaps,
    })
}

/// Runs `vcdn keypoints`.
pub fn run(args: KeypointsArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let loaded = load_perception(&args.checkpoint, &device)?;
    let video = Video::open(&args.video)?;
    let model = &loaded.model;
    let (w, h) = video.size();
    let n = model.config.map_size();
    let Detections {
        keypoints,
        softmax: heatmaps,
    } = detect(model, &video.frames, args.batch, &device)?;
    let to_px = |p: [f64; 2]| {
        [
            keypoint_to_image_fraction(p[0], n) * w as f64,
            keypoint_to_image_fraction(p[1], n) * h as f64,
        ]
    };
    if let Some(path) = &args.json {
        let file = KeypointsFile {
            checkpoint: args.checkpoint.display().to_string(),
            video: args.video.display().to_string(),
            frame_width: w,
            frame_height: h,
            num_keypoints: model.config.num_keypoints,
            keypoints: keypoints
                .iter()
                .map(|f| {
                    f.iter()
                        .map(|&p| {
                            let [x_px, y_px] = to_px(p);
                            KeypointJson {
                                x_px,
                                y_px,
                                x: p[0],
                                y: p[1],
                            }
                        })
                        .collect()
                })
                .collect(),
        };
        write_atomic(path, &serde_json::to_vec_pretty(&file)?)
            .with_context(|| format!("cannot write {}", path.display()))?;
        eprintln!(
            "wrote keypoints of {} frames to {}",
            video.len(),
            path.display()
        );
    }
    let Some(sink) = args.recording.sink(None) else {
        if args.json.is_none() {
            eprintln!("detected {} keypoints on {} frames (pass --json, --save, --spawn or --connect to keep them)", model.config.num_keypoints, video.len());
        }
        return Ok(());
    };
    let recording = Recording::open(
        &sink,
        &format!("keypoints {}", args.video.display()),
        viz::blueprint::keypoints(),
    )?;
    let rec = &recording.rec;
    let first = preprocess(&video.frames[..1], model.config.image_size, &device)?;
    let radius = (w.max(h) as f32 / 64.0).max(1.0);
    let mut history: Vec<Vec<[f32; 2]>> = Vec::new();
    let bar = progress(video.len() as u64, "recording");
    for (t, frame) in video.frames.iter().enumerate() {
        rec.set_time_sequence(paths::TIMELINE_FRAME, t as i64);
        viz::perception::log_rgb(rec, paths::FRAME, frame)?;
        history.push(
            keypoints[t]
                .iter()
                .map(|&p| to_px(p))
                .map(|[x, y]| [x as f32, y as f32])
                .collect(),
        );
        if history.len() > viz::episode::TRAIL_FRAMES {
            history.remove(0);
        }
        viz::perception::log_keypoints(rec, &history, radius)?;
        let heat = viz::perception::peak_normalised(&heatmaps[t], n)?;
        let layer = image::imageops::resize(
            &viz::perception::heatmap_image(&heat, n as u32)?,
            w,
            h,
            image::imageops::FilterType::Triangle,
        );
        viz::perception::log_rgba(rec, paths::HEATMAPS, &layer)?;
        let target = preprocess(
            std::slice::from_ref(frame),
            model.config.image_size,
            &device,
        )?;
        let out = model.reconstruct(&first, &target, false)?;
        viz::perception::log_rgb(
            rec,
            paths::RECONSTRUCTION,
            &viz::perception::model_image_to_rgb(&out.output.i(0)?)?,
        )?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    recording.finish()?;
    if let viz::recording::Sink::Save(path) = &sink {
        eprintln!(
            "wrote recording {} (open it with `rerun {}`)",
            path.display(),
            path.display()
        );
    }
    Ok(())
}
