//! The library's error type: every variant names the thing that was wrong, so that the
//! binary can print it as one line and exit non-zero.

use std::path::{Path, PathBuf};

/// Everything that can go wrong in vcdn's library layers.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A file or folder could not be read or written.
    #[error("{}: {source}", path.display())]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// What the operating system reported.
        #[source]
        source: std::io::Error,
    },
    /// A file exists but its contents are not what its format requires.
    #[error("{}: {message}", path.display())]
    Format {
        /// The file.
        path: PathBuf,
        /// What its contents lack or contradict, in words.
        message: String,
    },
    /// The input does not allow what was asked (an episode too short for the observed
    /// frames, a video without motion, a checkpoint without the weights a command needs, ...).
    #[error("{0}")]
    Invalid(String),
    /// A command-line value is out of its valid range or malformed (exit code 2, as for
    /// clap's own usage errors).
    #[error("{0}")]
    Usage(String),
    /// A signal (Ctrl-C, SIGTERM, SIGHUP) stopped the work; what was staged has been removed.
    #[error("interrupted by {0}")]
    Interrupted(String),
    /// A required external program is not installed.
    #[error("{0}")]
    MissingTool(String),
    /// Something failed that no input should make fail (a bug, or the machine: a thread pool
    /// or a temporary folder that cannot be made).
    #[error("internal error: {0}")]
    Internal(String),
}

/// Shorthand used across the library.
pub type Result<T, E = Error> = std::result::Result<T, E>;

impl Error {
    /// An I/O error on `path`.
    pub fn io(path: impl AsRef<Path>, source: std::io::Error) -> Self {
        Error::Io {
            path: path.as_ref().to_path_buf(),
            source,
        }
    }

    /// A format error in `path`.
    pub fn format(path: impl AsRef<Path>, message: impl Into<String>) -> Self {
        Error::Format {
            path: path.as_ref().to_path_buf(),
            message: message.into(),
        }
    }

    /// An invalid argument or configuration.
    pub fn invalid(message: impl Into<String>) -> Self {
        Error::Invalid(message.into())
    }

    /// A command-line value that cannot be used.
    pub fn usage(message: impl Into<String>) -> Self {
        Error::Usage(message.into())
    }

    /// The exit code this error ends the process with: 2 for usage errors (as clap's own), 1
    /// for everything else (interruptions exit with 128 + the signal's number instead).
    pub fn exit_code(&self) -> i32 {
        match self {
            Error::Usage(_) => 2,
            _ => 1,
        }
    }

    /// An internal failure.
    pub fn internal(message: impl std::fmt::Display) -> Self {
        Error::Internal(message.to_string())
    }
}

/// A candle error as one line: without the backtrace candle attaches when `RUST_BACKTRACE`
/// is set, newlines folded.
pub fn candle_message(e: &candle_core::Error) -> String {
    let mut e = e;
    loop {
        match e {
            candle_core::Error::WithBacktrace { inner, .. } => e = inner,
            candle_core::Error::Context { inner, context } => {
                return format!("{context}: {}", candle_message(inner));
            }
            other => {
                return other
                    .to_string()
                    .lines()
                    .next()
                    .unwrap_or_default()
                    .to_string()
            }
        }
    }
}

/// A tensor operation that fails is vcdn's fault, not the input's: inputs are checked (shapes,
/// frame counts, checkpoint tensors) before they reach the models, and loading maps the
/// errors a file can cause to [`Error::Format`] naming it.
impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Internal(candle_message(&e))
    }
}
