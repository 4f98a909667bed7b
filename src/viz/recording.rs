//! Where a recording goes, and the atomic `.rrd` write.
//!
//! [`Sink`] mirrors the behaviours of `rerun::clap::RerunArgs` (`--save`, `--spawn`,
//! `--connect`, `--stdout`). A saved recording is streamed into a temporary file beside
//! the destination and renamed into place by [`Recording::finish`]; if the command fails
//! first, the temporary file is removed, so no truncated `.rrd` ever carries the requested name.

use std::path::{Path, PathBuf};

use rerun::blueprint::Blueprint;
use rerun::{RecordingStream, RecordingStreamBuilder};

use crate::error::{Error, Result};

/// Application id of every vcdn recording.
pub const APP_ID: &str = "vcdn";

/// Where to stream a recording.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Sink {
    /// Write an `.rrd` file (atomically).
    Save(PathBuf),
    /// Start a Rerun viewer (`rerun` on `PATH`) and stream to it.
    Spawn,
    /// Stream to a running viewer at this gRPC URL (default `rerun::DEFAULT_CONNECT_URL`).
    Connect(Option<String>),
    /// Write the `.rrd` stream to standard output.
    Stdout,
}

/// An open recording stream and what finishing it entails.
pub struct Recording {
    /// The Rerun stream to log to.
    pub rec: RecordingStream,
    staged: Option<(PathBuf, PathBuf)>,
}

impl Recording {
    /// Opens a recording to `sink` with `blueprint` as its default layout.
    pub fn open(sink: &Sink, recording_name: &str, blueprint: Blueprint) -> Result<Self> {
        let builder = RecordingStreamBuilder::new(APP_ID)
            .recording_name(recording_name)
            .with_default_blueprint(blueprint);
        let fail =
            |what: &str, e: rerun::RecordingStreamError| Error::invalid(format!("{what}: {e}"));
        match sink {
            Sink::Save(dest) => {
                let tmp = temp_path_for(dest)?;
                let rec = builder
                    .save(&tmp)
                    .map_err(|e| fail(&format!("cannot write recording {}", dest.display()), e))?;
                Ok(Recording {
                    rec,
                    staged: Some((tmp, dest.clone())),
                })
            }
            Sink::Spawn => {
                let rec = builder.spawn().map_err(|e| {
                    fail("cannot start the Rerun viewer (install it with `pip install rerun-sdk==0.36.3`, or use --save FILE.rrd)", e)
                })?;
                Ok(Recording { rec, staged: None })
            }
            Sink::Connect(url) => {
                let url = url
                    .clone()
                    .unwrap_or_else(|| rerun::DEFAULT_CONNECT_URL.to_owned());
                let rec = builder
                    .connect_grpc_opts(url.clone())
                    .map_err(|e| fail(&format!("cannot connect to a Rerun viewer at {url}"), e))?;
                Ok(Recording { rec, staged: None })
            }
            Sink::Stdout => {
                let rec = builder
                    .stdout()
                    .map_err(|e| fail("cannot stream the recording to stdout", e))?;
                Ok(Recording { rec, staged: None })
            }
        }
    }

    /// Flushes everything and, for a saved recording, moves it to its destination.
    pub fn finish(mut self) -> Result<()> {
        self.rec
            .flush_blocking()
            .map_err(|e| Error::invalid(format!("cannot flush the recording: {e}")))?;
        let staged = self.staged.take();
        // Dropping the last handle closes the file sink, which writes the footer.
        drop(std::mem::replace(
            &mut self.rec,
            RecordingStream::disabled(),
        ));
        if let Some((tmp, dest)) = staged {
            std::fs::rename(&tmp, &dest).map_err(|e| {
                let _ = std::fs::remove_file(&tmp);
                Error::io(&dest, e)
            })?;
        }
        Ok(())
    }
}

impl Drop for Recording {
    fn drop(&mut self) {
        if let Some((tmp, _)) = self.staged.take() {
            self.rec = RecordingStream::disabled();
            let _ = std::fs::remove_file(tmp);
        }
    }
}

/// The staging path of `dest`, whose folder must exist (the final rename stays on one file
/// system).
fn temp_path_for(dest: &Path) -> Result<PathBuf> {
    let parent = crate::io::parent_dir(dest);
    if !parent.is_dir() {
        return Err(Error::io(
            &parent,
            std::io::Error::new(
                std::io::ErrorKind::NotFound,
                "folder for the recording does not exist",
            ),
        ));
    }
    crate::io::staging_path(dest)
}
