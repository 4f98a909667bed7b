//! Output that is never left half-written, and PNG encoding: the file-system primitives every
//! layer that writes uses (datasets, checkpoints, caches, recordings, figures, JSON).
//!
//! Every file or folder is first written under a hidden staging name beside its destination
//! (`.NAME.partial-PID`, on the same file system) and renamed into place only when complete,
//! so a failure or an interruption never leaves a truncated file under the requested name. A
//! process killed outright (SIGKILL) cannot remove its staging; the next run into the same
//! destination does, recognising it as stale by its process number ([`remove_stale_staging`]).

use std::io::Write as _;
use std::path::{Path, PathBuf};

use image::codecs::png::{CompressionType, FilterType, PngEncoder};
use image::{ImageEncoder, RgbImage};

use crate::error::{Error, Result};

/// The folder `path` lives in (`.` for a bare file name).
pub fn parent_dir(path: &Path) -> PathBuf {
    match path.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    }
}

/// The hidden staging name of `dest` for this process: `.NAME.partial-PID` in the same folder.
/// Stale stagings of `dest` left by processes that no longer run are removed first.
pub fn staging_path(dest: &Path) -> Result<PathBuf> {
    let name = dest.file_name().ok_or_else(|| {
        Error::invalid(format!("output path {} has no file name", dest.display()))
    })?;
    remove_stale_staging(dest);
    Ok(parent_dir(dest).join(format!(
        "{}{}",
        staging_prefix(&name.to_string_lossy()),
        std::process::id()
    )))
}

fn staging_prefix(name: &str) -> String {
    format!(".{name}.partial-")
}

/// Removes the stagings of `dest` (`.NAME.partial-PID`, files or folders) whose process no
/// longer runs: what a killed run left behind. Best effort: what cannot be removed stays.
pub fn remove_stale_staging(dest: &Path) {
    let (Some(name), Ok(entries)) = (dest.file_name(), std::fs::read_dir(parent_dir(dest))) else {
        return;
    };
    let prefix = staging_prefix(&name.to_string_lossy());
    for entry in entries.flatten() {
        let file_name = entry.file_name();
        let Some(pid) = file_name
            .to_str()
            .and_then(|n| n.strip_prefix(&prefix))
            .and_then(|p| p.parse::<u32>().ok())
        else {
            continue;
        };
        if pid == std::process::id() || process_alive(pid) {
            continue;
        }
        let path = entry.path();
        let _ = if path.is_dir() {
            std::fs::remove_dir_all(&path)
        } else {
            std::fs::remove_file(&path)
        };
    }
}

/// Whether process `pid` exists (signal 0 probes without delivering anything).
fn process_alive(pid: u32) -> bool {
    let Ok(pid) = libc::pid_t::try_from(pid) else {
        return false;
    };
    // SAFETY: kill with signal 0 only checks that the process exists and may be signalled.
    let r = unsafe { libc::kill(pid, 0) };
    r == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

/// Writes `bytes` to `path` through a staging file in the same folder and a rename.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    let tmp = staging_path(path)?;
    std::fs::write(&tmp, bytes).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })?;
    std::fs::rename(&tmp, path).map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        Error::io(path, e)
    })
}

/// Writes `value` as pretty-printed JSON to `path`, atomically. Output holds numbers only:
/// a `null` (what JSON makes of a NaN or an infinity, or an absent value that should have
/// been left out) is refused as an internal error, so that no command succeeds with an
/// undefined number in its output.
pub fn write_json(path: &Path, value: &impl serde::Serialize) -> Result<()> {
    let cannot =
        |e: serde_json::Error| Error::internal(format!("cannot serialise {}: {e}", path.display()));
    let bytes = serde_json::to_vec_pretty(value).map_err(cannot)?;
    // serde_json writes a NaN or infinity as `null`. Only output that holds the word at all
    // (a number or, harmlessly, a string) is walked as a tree to find where: building the
    // tree for every file took as long as writing it.
    if bytes.windows(4).any(|w| w == b"null") {
        let tree = serde_json::to_value(value).map_err(cannot)?;
        if let Some(at) = first_null(&tree, "") {
            return Err(Error::internal(format!(
                "{}: the output would hold an undefined number at {at}",
                path.display()
            )));
        }
    }
    write_atomic(path, &bytes)
}

/// The JSON path of the first `null` in `value` (`at` is the path of `value` itself).
pub fn first_null(value: &serde_json::Value, at: &str) -> Option<String> {
    match value {
        serde_json::Value::Null => Some(if at.is_empty() { ".".into() } else { at.into() }),
        serde_json::Value::Array(items) => items
            .iter()
            .enumerate()
            .find_map(|(i, v)| first_null(v, &format!("{at}[{i}]"))),
        serde_json::Value::Object(map) => map
            .iter()
            .find_map(|(k, v)| first_null(v, &format!("{at}.{k}"))),
        _ => None,
    }
}

/// Writes `bytes` to a new file `path` directly (for files inside a staging folder, which is
/// atomic as a whole).
pub fn write_file(path: &Path, bytes: &[u8]) -> Result<()> {
    let mut f = std::fs::File::create(path).map_err(|e| Error::io(path, e))?;
    f.write_all(bytes).map_err(|e| Error::io(path, e))
}

/// Refuses work that would need more than the memory this machine has available (Linux's
/// `MemAvailable`; elsewhere nothing is checked): `bytes` is the estimate, `what` names the
/// work in the error. Without it, an allocation that cannot be met aborts the process.
pub fn check_memory(bytes: f64, what: &str) -> Result<()> {
    let available = std::fs::read_to_string("/proc/meminfo").ok().and_then(|m| {
        m.lines()
            .find(|l| l.starts_with("MemAvailable:"))
            .and_then(|l| l.split_whitespace().nth(1))
            .and_then(|kib| kib.parse::<f64>().ok())
            .map(|kib| kib * 1024.0)
    });
    match available {
        Some(avail) if bytes > avail => Err(Error::invalid(format!(
            "{what} would need about {:.1} GB of memory, {:.1} GB are available: ask for less",
            bytes / 1e9,
            avail / 1e9
        ))),
        _ => Ok(()),
    }
}

/// Encodes an RGB image as JPEG at `quality` (1-100) in memory.
pub fn encode_jpeg(img: &RgbImage, quality: u8) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(img.len() / 8);
    image::codecs::jpeg::JpegEncoder::new_with_quality(&mut bytes, quality)
        .encode_image(img)
        .expect("JPEG encoding of a non-empty RGB image into memory cannot fail");
    bytes
}

/// Encodes an RGB image as PNG in memory (fast compression: frames are written by the
/// thousand).
pub fn encode_png(img: &RgbImage) -> Vec<u8> {
    let mut bytes = Vec::with_capacity(img.len() / 2);
    PngEncoder::new_with_quality(&mut bytes, CompressionType::Fast, FilterType::Sub)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgb8,
        )
        .expect("PNG encoding of a non-empty RGB image into memory cannot fail");
    bytes
}

/// A folder built under a staging name beside its destination and renamed into place by
/// [`StagingDir::commit`]; dropped uncommitted, it is removed.
pub struct StagingDir {
    tmp: PathBuf,
    dest: PathBuf,
    overwrite: bool,
    committed: bool,
}

impl StagingDir {
    /// Prepares a staging folder for `dest`, which must be absent or empty unless `overwrite`.
    pub fn new(dest: &Path, overwrite: bool) -> Result<Self> {
        if dest.exists() && !overwrite {
            let empty = dest.is_dir()
                && std::fs::read_dir(dest)
                    .map_err(|e| Error::io(dest, e))?
                    .next()
                    .is_none();
            if !empty {
                return Err(Error::invalid(format!(
                    "output folder {} exists and is not empty (pass --overwrite to replace it)",
                    dest.display()
                )));
            }
        }
        let tmp = staging_path(dest)?;
        let parent = parent_dir(dest);
        std::fs::create_dir_all(&parent).map_err(|e| Error::io(&parent, e))?;
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(|e| Error::io(dest, e))?;
        }
        std::fs::create_dir(&tmp).map_err(|e| Error::io(dest, e))?;
        Ok(StagingDir {
            tmp,
            dest: dest.to_path_buf(),
            overwrite,
            committed: false,
        })
    }

    /// The folder to write into.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    /// Moves the finished folder to its destination.
    pub fn commit(mut self) -> Result<()> {
        if self.dest.exists() {
            if self.dest.is_dir() {
                // Either empty, or `overwrite` was asked for.
                debug_assert!(
                    self.overwrite
                        || std::fs::read_dir(&self.dest).map_or(true, |mut d| d.next().is_none())
                );
                std::fs::remove_dir_all(&self.dest).map_err(|e| Error::io(&self.dest, e))?;
            } else {
                std::fs::remove_file(&self.dest).map_err(|e| Error::io(&self.dest, e))?;
            }
        }
        std::fs::rename(&self.tmp, &self.dest).map_err(|e| Error::io(&self.dest, e))?;
        self.committed = true;
        Ok(())
    }
}

impl Drop for StagingDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.tmp);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn atomic_writes_leave_only_the_destination() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.json");
        write_json(&path, &serde_json::json!({"a": 1})).unwrap();
        write_atomic(&path, b"second").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"second");
        let names: Vec<_> = std::fs::read_dir(dir.path()).unwrap().collect();
        assert_eq!(names.len(), 1);
        // A destination in a missing folder fails, naming the destination, and leaves nothing.
        let err = write_atomic(&dir.path().join("no/such/file"), b"x").unwrap_err();
        assert!(err.to_string().contains("no/such/file"), "{err}");
    }

    #[test]
    fn json_with_an_undefined_number_is_refused() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.json");
        let err = write_json(&path, &serde_json::json!({"errors": [0.5, f64::NAN]})).unwrap_err();
        assert!(err.to_string().contains(".errors[1]"), "{err}");
        assert!(!path.exists());
        let err = write_json(&path, &serde_json::json!({"a": {"b": null}})).unwrap_err();
        assert!(err.to_string().contains(".a.b"), "{err}");
        // Serialised straight from a struct (no tree first): an infinity is found and named,
        // and the word in a string is no undefined number.
        #[derive(serde::Serialize)]
        struct Row {
            name: &'static str,
            v: Vec<f32>,
        }
        let err = write_json(
            &path,
            &Row {
                name: "x",
                v: vec![1.0, f32::INFINITY],
            },
        )
        .unwrap_err();
        assert!(err.to_string().contains(".v[1]"), "{err}");
        assert!(!path.exists());
        write_json(
            &path,
            &Row {
                name: "null",
                v: vec![1.0],
            },
        )
        .unwrap();
        assert!(std::fs::read_to_string(&path).unwrap().contains("\"null\""));
    }

    #[test]
    fn stale_staging_of_dead_processes_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("data");
        // A process number beyond the kernel's limit never runs; ours does.
        let dead = dir.path().join(".data.partial-4294967");
        std::fs::create_dir(&dead).unwrap();
        let dead_file = dir.path().join(".data.partial-4294966");
        std::fs::write(&dead_file, b"x").unwrap();
        let ours = dir
            .path()
            .join(format!(".data.partial-{}", std::process::id()));
        std::fs::write(&ours, b"x").unwrap();
        let other = dir.path().join(".other.partial-4294967");
        std::fs::write(&other, b"x").unwrap();
        remove_stale_staging(&dest);
        assert!(!dead.exists() && !dead_file.exists());
        assert!(ours.exists() && other.exists());
    }

    #[test]
    fn an_uncommitted_staging_folder_is_removed() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("data");
        {
            let staging = StagingDir::new(&dest, false).unwrap();
            write_file(&staging.path().join("f"), b"1").unwrap();
        }
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
        let staging = StagingDir::new(&dest, false).unwrap();
        write_file(&staging.path().join("f"), b"1").unwrap();
        staging.commit().unwrap();
        assert_eq!(std::fs::read(dest.join("f")).unwrap(), b"1");
        assert!(StagingDir::new(&dest, false).is_err());
    }
}
