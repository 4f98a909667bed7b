//! Arguments and helpers shared by several subcommands.

use std::path::PathBuf;

use clap::Args;
use indicatif::{ProgressBar, ProgressStyle};

use crate::viz::recording::Sink;

/// Where to send a Rerun recording; the flags of `rerun::clap::RerunArgs`, except that
/// `--save` writes atomically (a temporary file renamed into place when complete).
#[derive(Debug, Clone, Default, Args)]
pub struct RecordingArgs {
    /// Write the recording to this .rrd file (open it with `rerun FILE.rrd`).
    #[arg(long, value_name = "FILE.rrd")]
    pub save: Option<PathBuf>,
    /// Start a Rerun viewer and stream to it (needs `rerun` on PATH: pip install rerun-sdk==0.36.3).
    #[arg(long)]
    pub spawn: bool,
    /// Stream to a running Rerun viewer (default URL rerun+http://127.0.0.1:9876/proxy).
    #[arg(long, value_name = "URL", num_args = 0..=1, default_missing_value = "")]
    pub connect: Option<String>,
    /// Write the recording stream to standard output (pipe it into `rerun -`).
    #[arg(long)]
    pub stdout: bool,
}

impl RecordingArgs {
    /// The chosen sink; `default` applies when no flag was given.
    pub fn sink(&self, default: Option<Sink>) -> Option<Sink> {
        if self.stdout {
            Some(Sink::Stdout)
        } else if let Some(path) = &self.save {
            Some(Sink::Save(path.clone()))
        } else if let Some(url) = &self.connect {
            Some(Sink::Connect((!url.is_empty()).then(|| url.clone())))
        } else if self.spawn {
            Some(Sink::Spawn)
        } else {
            default
        }
    }
}

/// A progress bar on stderr (hidden when stderr is not a terminal).
pub fn progress(len: u64, what: &str) -> ProgressBar {
    let bar = ProgressBar::new(len);
    bar.set_style(
        ProgressStyle::with_template(
            "{msg:>10} [{bar:40.cyan/blue}] {pos}/{len} ({per_sec}, ETA {eta})",
        )
        .expect("static progress template")
        .progress_chars("=> "),
    );
    bar.set_message(what.to_string());
    bar
}
