//! `vcdn keypoints`: detect keypoints on any video with a perception checkpoint, write them
//! as JSON and show frames, keypoints, heatmaps, trails and reconstructions in Rerun.

use std::path::PathBuf;

use clap::Args;

use super::common::{checkpoint_or_shipped, progress, report_saved, RecordingArgs};
use crate::data::video::Video;
use crate::inspect::keypoints::{reconstructions, KeypointsFile};
use crate::io::write_json;
use crate::model::checkpoint::load_perception;
use crate::model::perception::PixelMap;
use crate::viz::{self, recording::Recording};

/// Arguments of `vcdn keypoints`.
#[derive(Debug, Args)]
pub struct KeypointsArgs {
    /// Perception checkpoint: a checkpoint folder or a .safetensors file (default: the
    /// shipped Ball checkpoint, built into the binary).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Video: a frame folder, a GIF, or a container ffmpeg reads.
    #[arg(long)]
    pub video: PathBuf,
    /// Write per-frame keypoints (pixels and normalised coordinates) to this JSON file.
    #[arg(long, value_name = "OUT.json")]
    pub json: Option<PathBuf>,
    /// Where to send the Rerun recording of frames, keypoints, heatmaps and reconstructions (none
    /// by default).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// Runs `vcdn keypoints`.
pub fn run(args: KeypointsArgs) -> anyhow::Result<()> {
    let device = candle_core::Device::Cpu;
    let checkpoint = checkpoint_or_shipped(args.checkpoint.as_deref())?;
    let loaded = load_perception(&checkpoint, &device)?;
    let video = Video::open(&args.video)?;
    let model = &loaded.model;
    let (w, h) = video.size();
    let map = PixelMap::of(model, w, h);
    let sink = args.recording.sink(None);
    let bar = progress(video.len() as u64, "keypoints");
    let detections = model.detect(&video.frames, sink.is_some(), &device, &mut |n| {
        bar.inc(n as u64)
    });
    bar.finish_and_clear();
    let detections = detections?;
    if let Some(path) = &args.json {
        let file = KeypointsFile::new(
            checkpoint.label(),
            args.video.display().to_string(),
            map,
            &detections,
        );
        write_json(path, &file)?;
        eprintln!(
            "wrote keypoints of {} frames to {}",
            video.len(),
            path.display()
        );
    }
    let Some(sink) = sink else {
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
    let bar = progress(video.len() as u64, "recording");
    let reconstructed = reconstructions(model, &video.frames[0], &video.frames, &device)?;
    viz::perception::log_keypoint_video(
        &recording.rec,
        &video,
        &detections,
        &reconstructed,
        map,
        &mut || bar.inc(1),
    )?;
    bar.finish_and_clear();
    recording.finish()?;
    report_saved(&sink);
    Ok(())
}
