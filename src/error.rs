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
    /// An argument or configuration value is out of its valid range.
    #[error("{0}")]
    Invalid(String),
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

impl From<candle_core::Error> for Error {
    fn from(e: candle_core::Error) -> Self {
        Error::Invalid(candle_message(&e))
    }
}
