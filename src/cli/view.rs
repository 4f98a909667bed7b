//! `vcdn view`: the ground truth of an episode in Rerun.

use std::path::PathBuf;

use clap::Args;

use super::common::{ranges, RecordingArgs};
use crate::data::episode::{self, Episode};
use crate::data::video;
use crate::io::encode_png;
use crate::sim::render::{self, View};
use crate::viz;
use crate::viz::recording::Sink;

/// Arguments of `vcdn view`.
#[derive(Debug, Args)]
pub struct ViewArgs {
    /// Episode file: vcdn's or the reference's N.json, or the reference's N.h5. Frames are read
    /// from the folder N/ beside it when present, otherwise rendered.
    #[arg(long)]
    pub episode: PathBuf,
    /// Size of rendered frames when the episode has no frame folder.
    #[arg(long, default_value_t = 110, value_parser = ranges::frame_size())]
    pub size: u32,
    /// Where to send the recording (default: spawn a Rerun viewer).
    #[command(flatten)]
    pub recording: RecordingArgs,
}

/// Runs `vcdn view`.
pub fn run(args: ViewArgs) -> anyhow::Result<()> {
    let episode = Episode::read(&args.episode)?;
    let frames_dir = episode::frames_dir(&args.episode);
    let (frames, view) = if frames_dir.is_dir() {
        // Validate sizes through the video source before logging the raw bytes.
        let video = video::Video::open(&frames_dir)?;
        let (w, h) = video.size();
        if w != h {
            anyhow::bail!(
                "{}: frames are {w}x{h}; Multi-Body frames are square",
                frames_dir.display()
            );
        }
        (
            video::read_frame_files(&frames_dir, episode.num_frames())?,
            View::new(w),
        )
    } else {
        let view = View::new(args.size);
        let frames = (0..episode.num_frames())
            .map(|t| {
                encode_png(&render::render_frame(
                    &episode.positions(t),
                    episode.radius,
                    view,
                ))
            })
            .collect();
        (frames, view)
    };
    let sink = args
        .recording
        .sink(Some(Sink::Spawn))
        .expect("a default sink is given");
    let name = format!("view {}", args.episode.display());
    let recording = viz::recording::Recording::open(&sink, &name, viz::blueprint::ground_truth())?;
    viz::episode::log_episode(&recording.rec, &episode, &frames, view)?;
    recording.finish()?;
    if let Sink::Save(path) = &sink {
        eprintln!(
            "wrote recording {} (open it with `rerun {}`)",
            path.display(),
            path.display()
        );
    }
    Ok(())
}
