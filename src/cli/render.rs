//! `vcdn render`: draw the ground truth of an episode to frames.

use std::path::PathBuf;

use super::common::ranges;
use clap::Args;

use crate::data::episode::Episode;
use crate::io::StagingDir;
use crate::sim::generate::write_frames;
use crate::sim::render::View;

/// Arguments of `vcdn render`.
#[derive(Debug, Args)]
pub struct RenderArgs {
    /// Episode file: vcdn's or the reference's N.json, or the reference's N.h5.
    #[arg(long)]
    pub episode: PathBuf,
    /// Output folder for fig_T.png (must be absent or empty, unless --overwrite).
    #[arg(long)]
    pub out: PathBuf,
    /// Frame size in pixels (square).
    #[arg(long, default_value_t = 110, value_parser = ranges::frame_size())]
    pub size: u32,
    /// Replace an existing output folder once the new one is complete.
    #[arg(long)]
    pub overwrite: bool,
}

/// Runs `vcdn render`.
pub fn run(args: RenderArgs) -> anyhow::Result<()> {
    if args.size < 8 {
        anyhow::bail!("frame size must be at least 8 pixels, got {}", args.size);
    }
    let episode = Episode::read(&args.episode)?;
    let staging = StagingDir::new(&args.out, args.overwrite)?;
    write_frames(&episode, staging.path(), View::new(args.size))?;
    staging.commit()?;
    eprintln!(
        "rendered {} frames to {}",
        episode.num_frames(),
        args.out.display()
    );
    Ok(())
}
