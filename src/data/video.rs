//! Video sources: every command that looks at pixels reads them through [`Video::open`].
//!
//! - A folder of frames: `fig_T.png` ordered by `T` when the folder holds such files (the
//!   reference layout), otherwise every PNG/JPEG file in natural sort order
//!   (`frame2.png` before `frame10.png`).
//! - An animated GIF.
//! - MP4 and any other container, decoded by an installed `ffmpeg` (found on `PATH`, or
//!   named by the `VCDN_FFMPEG` environment variable).
//!
//! All frames of one video must share one size; decoded frames are RGB.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};
use std::process::Command;

use image::{AnimationDecoder, RgbImage};
use rayon::prelude::*;

use crate::error::{Error, Result};

/// Where the frames came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum VideoKind {
    /// A folder of image files, or a single PNG/JPEG (a one-frame video).
    FrameFolder,
    /// An animated GIF.
    Gif,
    /// Any other container (MP4, ...), decoded by `ffmpeg`.
    Ffmpeg,
}

/// The frame sides vcdn renders and reads (pixels): below 8 a ball is a speck, above 4096 an
/// episode of a few hundred frames no longer fits in memory.
pub const FRAME_SIDES: std::ops::RangeInclusive<u32> = 8..=4096;

/// A decoded video: frames in order, all of one size.
#[derive(Debug, Clone)]
pub struct Video {
    /// The file or folder the video was opened from.
    pub path: PathBuf,
    /// How it was decoded.
    pub kind: VideoKind,
    /// The frames in order, RGB, all of one size.
    pub frames: Vec<RgbImage>,
    /// Where each frame came from (file paths for folders, `path#T` otherwise).
    pub frame_names: Vec<String>,
}

impl Video {
    /// Opens any supported source.
    pub fn open(path: &Path) -> Result<Self> {
        let meta = std::fs::metadata(path).map_err(|e| Error::io(path, e))?;
        let video = if meta.is_dir() {
            Self::open_folder(path)?
        } else {
            match extension(path).as_deref() {
                Some("gif") => Self::open_gif(path)?,
                Some("png") | Some("jpg") | Some("jpeg") => {
                    let img = load_image(path)?;
                    Video {
                        path: path.into(),
                        kind: VideoKind::FrameFolder,
                        frames: vec![img],
                        frame_names: vec![path.display().to_string()],
                    }
                }
                _ => Self::open_ffmpeg(path)?,
            }
        };
        video.check_sizes()?;
        Ok(video)
    }

    /// Number of frames.
    pub fn len(&self) -> usize {
        self.frames.len()
    }

    /// Whether the video has no frames (never true for an opened video).
    pub fn is_empty(&self) -> bool {
        self.frames.is_empty()
    }

    /// `(width, height)` of every frame.
    pub fn size(&self) -> (u32, u32) {
        self.frames.first().map_or((0, 0), |f| f.dimensions())
    }

    fn check_sizes(&self) -> Result<()> {
        let Some(first) = self.frames.first() else {
            return Err(Error::format(&self.path, "video holds no frames"));
        };
        let size = first.dimensions();
        if !FRAME_SIDES.contains(&size.0) || !FRAME_SIDES.contains(&size.1) {
            return Err(Error::format(
                &self.path,
                format!(
                    "frames are {}x{}; vcdn reads frames of {} to {} pixels a side",
                    size.0,
                    size.1,
                    FRAME_SIDES.start(),
                    FRAME_SIDES.end()
                ),
            ));
        }
        if let Some(k) = self.frames.iter().position(|f| f.dimensions() != size) {
            let (w, h) = self.frames[k].dimensions();
            return Err(Error::format(
                &self.path,
                format!(
                    "frame {} ({}) is {w}x{h}, the first frame is {}x{}",
                    k, self.frame_names[k], size.0, size.1
                ),
            ));
        }
        Ok(())
    }

    /// A folder of frames (see the module doc for the order).
    pub fn open_folder(dir: &Path) -> Result<Self> {
        let files = frame_files(dir)?;
        if files.is_empty() {
            return Err(Error::format(dir, "folder holds no PNG or JPEG frames"));
        }
        let (w, h) = load_image(&files[0])?.dimensions();
        crate::io::check_memory(
            files.len() as f64 * w as f64 * h as f64 * 3.0,
            &format!("decoding the {} frames of {}", files.len(), dir.display()),
        )?;
        let frames = files
            .par_iter()
            .map(|f| load_image(f))
            .collect::<Result<Vec<_>>>()?;
        Ok(Video {
            path: dir.into(),
            kind: VideoKind::FrameFolder,
            frames,
            frame_names: files.iter().map(|f| f.display().to_string()).collect(),
        })
    }

    /// An animated GIF, frames composited as the GIF prescribes.
    pub fn open_gif(path: &Path) -> Result<Self> {
        let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
        let decoder = image::codecs::gif::GifDecoder::new(std::io::BufReader::new(file))
            .map_err(|e| Error::format(path, format!("not a readable GIF: {e}")))?;
        let frames = decoder
            .into_frames()
            .map(|f| f.map(|f| image::DynamicImage::ImageRgba8(f.into_buffer()).to_rgb8()))
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|e| Error::format(path, format!("GIF frame cannot be decoded: {e}")))?;
        let names = (0..frames.len())
            .map(|t| format!("{}#{t}", path.display()))
            .collect();
        Ok(Video {
            path: path.into(),
            kind: VideoKind::Gif,
            frames,
            frame_names: names,
        })
    }

    /// Any container `ffmpeg` reads, decoded to RGB frames.
    pub fn open_ffmpeg(path: &Path) -> Result<Self> {
        let ffmpeg = std::env::var_os("VCDN_FFMPEG").unwrap_or_else(|| "ffmpeg".into());
        let probe = Command::new(&ffmpeg).arg("-version").output();
        if probe.is_err() {
            return Err(Error::MissingTool(format!(
                "{}: reading this video needs ffmpeg, which is not installed (install it, e.g. `apt-get install ffmpeg`, or pass a frame folder or GIF)",
                path.display()
            )));
        }
        // A first pass reads the frame size from one decoded PNG frame.
        let first = Command::new(&ffmpeg)
            .args(["-v", "error", "-i"])
            .arg(path)
            .args(["-frames:v", "1", "-f", "image2pipe", "-vcodec", "png", "-"])
            .output()
            .map_err(|e| Error::io(path, e))?;
        if !first.status.success() || first.stdout.is_empty() {
            return Err(Error::format(
                path,
                format!(
                    "ffmpeg cannot decode this video: {}",
                    String::from_utf8_lossy(&first.stderr).trim()
                ),
            ));
        }
        let (w, h) = image::load_from_memory(&first.stdout)
            .map_err(|e| Error::format(path, format!("ffmpeg returned an unreadable frame: {e}")))?
            .to_rgb8()
            .dimensions();
        let raw = Command::new(&ffmpeg)
            .args(["-v", "error", "-i"])
            .arg(path)
            .args(["-f", "rawvideo", "-pix_fmt", "rgb24", "-"])
            .output()
            .map_err(|e| Error::io(path, e))?;
        if !raw.status.success() {
            return Err(Error::format(
                path,
                format!(
                    "ffmpeg cannot decode this video: {}",
                    String::from_utf8_lossy(&raw.stderr).trim()
                ),
            ));
        }
        let frame_bytes = (w * h * 3) as usize;
        let frames: Vec<RgbImage> = raw
            .stdout
            .chunks_exact(frame_bytes)
            .map(|c| RgbImage::from_raw(w, h, c.to_vec()).expect("chunk has the frame's size"))
            .collect();
        let names = (0..frames.len())
            .map(|t| format!("{}#{t}", path.display()))
            .collect();
        Ok(Video {
            path: path.into(),
            kind: VideoKind::Ffmpeg,
            frames,
            frame_names: names,
        })
    }
}

fn extension(path: &Path) -> Option<String> {
    path.extension()
        .and_then(|e| e.to_str())
        .map(|e| e.to_ascii_lowercase())
}

/// Decodes one image file to RGB.
pub fn load_image(path: &Path) -> Result<RgbImage> {
    let reader = image::ImageReader::open(path).map_err(|e| Error::io(path, e))?;
    let reader = reader
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?;
    let img = reader
        .decode()
        .map_err(|e| Error::format(path, format!("frame cannot be decoded: {e}")))?;
    // `into_rgb8` hands over an RGB8 frame's buffer as it is (`to_rgb8` copied every frame).
    Ok(img.into_rgb8())
}

/// The frame files of a folder, in playback order.
pub fn frame_files(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut images = Vec::new();
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if path.is_file() && matches!(extension(&path).as_deref(), Some("png" | "jpg" | "jpeg")) {
            images.push(path);
        }
    }
    let fig_index = |p: &PathBuf| -> Option<u64> {
        let stem = p.file_stem()?.to_str()?;
        stem.strip_prefix("fig_")?.parse().ok()
    };
    let numbered: Vec<(u64, PathBuf)> = images
        .iter()
        .filter_map(|p| fig_index(p).map(|t| (t, p.clone())))
        .collect();
    if !numbered.is_empty() {
        let mut numbered = numbered;
        numbered.sort();
        return Ok(numbered.into_iter().map(|(_, p)| p).collect());
    }
    images.sort_by(|a, b| natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
    Ok(images)
}

/// Compares strings treating runs of digits as numbers (`a2` < `a10`).
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (mut a, mut b) = (a.as_bytes(), b.as_bytes());
    loop {
        match (a.first(), b.first()) {
            (None, None) => return Ordering::Equal,
            (None, _) => return Ordering::Less,
            (_, None) => return Ordering::Greater,
            (Some(x), Some(y)) if x.is_ascii_digit() && y.is_ascii_digit() => {
                let na = a.iter().take_while(|c| c.is_ascii_digit()).count();
                let nb = b.iter().take_while(|c| c.is_ascii_digit()).count();
                let (da, db) = (trim_zeros(&a[..na]), trim_zeros(&b[..nb]));
                let ord = da
                    .len()
                    .cmp(&db.len())
                    .then_with(|| da.cmp(db))
                    .then(na.cmp(&nb));
                if ord != Ordering::Equal {
                    return ord;
                }
                a = &a[na..];
                b = &b[nb..];
            }
            (Some(x), Some(y)) => {
                if x != y {
                    return x.cmp(y);
                }
                a = &a[1..];
                b = &b[1..];
            }
        }
    }
}

fn trim_zeros(d: &[u8]) -> &[u8] {
    let k = d.iter().take_while(|&&c| c == b'0').count();
    &d[k..]
}

/// The encoded bytes of up to `max` frames of a frame folder, in playback order (an absent
/// folder has none).
pub fn read_frame_files(dir: &Path, max: usize) -> Result<Vec<Vec<u8>>> {
    if !dir.is_dir() {
        return Ok(Vec::new());
    }
    frame_files(dir)?
        .into_iter()
        .take(max)
        .map(|f| std::fs::read(&f).map_err(|e| Error::io(&f, e)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order_compares_numbers_by_value() {
        let mut v = vec!["f10.png", "f2.png", "f1.png", "e100.png", "f02.png"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(
            v,
            vec!["e100.png", "f1.png", "f2.png", "f02.png", "f10.png"]
        );
    }
}
