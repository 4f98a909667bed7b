//! Paper-style figures (`vcdn figure`): keypoint panels, discovery-and-prediction panels,
//! counterfactual panels and evaluation curves, drawn with plotters into PNG, SVG or an
//! animated GIF (the format comes from the file extension).
//!
//! A figure is a [`Figure`]: a logical size in pixels and a `draw` over any plotters
//! backend, optionally at one animation frame. [`write()`] renders it at a scale (PNG, GIF) or
//! as vectors (SVG) and writes the file atomically. Colours are the recordings' own
//! ([`super::style`]), so a keypoint or a relation kind looks the same in Rerun and on paper.
//! Text is drawn by plotters with the bundled DejaVu Sans (no system fonts needed).

pub mod curves;
pub mod dynamics;
pub mod inspection;
pub mod keypoints;
pub mod panel;

use std::path::Path;
use std::sync::OnceLock;

use image::codecs::gif::{GifEncoder, Repeat};
use image::{Delay, Frame, RgbImage, RgbaImage};
use plotters::coord::Shift;
use plotters::prelude::*;

use crate::error::{Error, Result};
use crate::io::write_atomic;

/// The font every figure's text uses, registered once as plotters' "sans-serif".
const FONT: &[u8] = include_bytes!("DejaVuSans.ttf");

/// Registers the bundled font (idempotent).
pub fn ensure_font() -> Result<()> {
    static DONE: OnceLock<bool> = OnceLock::new();
    let ok = *DONE.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, FONT).is_ok()
    });
    if ok {
        Ok(())
    } else {
        Err(Error::invalid("the bundled figure font cannot be read"))
    }
}

/// Output format, from the file extension.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    /// A still image, drawn at the write options' scale.
    Png,
    /// A still vector image, at logical size.
    Svg,
    /// An animation, one image per animation frame at the write options' scale (figures with a time
    /// axis only).
    Gif,
}

impl Format {
    /// The format of `path`'s extension (`.png`, `.svg` or `.gif`, any case); any other is an
    /// error.
    pub fn from_path(path: &Path) -> Result<Self> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(|e| e.to_ascii_lowercase());
        match ext.as_deref() {
            Some("png") => Ok(Format::Png),
            Some("svg") => Ok(Format::Svg),
            Some("gif") => Ok(Format::Gif),
            _ => Err(Error::invalid(format!(
                "{}: a figure is written as .png, .svg or .gif",
                path.display()
            ))),
        }
    }
}

/// Logical-to-device scale: figures are laid out in logical pixels and drawn at `s` times
/// that (PNG and GIF; SVG at 1).
#[derive(Debug, Clone, Copy)]
pub struct Scale(pub f64);

impl Scale {
    /// A logical coordinate in device pixels.
    pub fn px(self, v: f64) -> i32 {
        (v * self.0).round() as i32
    }

    /// A logical length in device pixels, at least 1.
    pub fn len(self, v: f64) -> u32 {
        ((v * self.0).round() as u32).max(1)
    }

    /// A font of `size` logical pixels.
    pub fn font(self, size: f64) -> FontDesc<'static> {
        ("sans-serif", size * self.0).into_font()
    }
}

/// The result of drawing on backend `DB`.
pub type DrawResult<DB> =
    std::result::Result<(), DrawingAreaErrorKind<<DB as DrawingBackend>::ErrorType>>;

/// A figure: its size, its animation (if any) and how to draw it.
pub trait Figure {
    /// Logical width and height.
    fn size(&self) -> (u32, u32);
    /// Logical size of one animation frame.
    fn animation_size(&self) -> (u32, u32) {
        self.size()
    }
    /// Frames of the animation (a GIF); 0 when the figure has no time axis.
    fn animation_frames(&self) -> usize {
        0
    }
    /// Draws the still figure (`frame` None) or animation frame `frame`.
    fn draw<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        s: Scale,
        frame: Option<usize>,
    ) -> DrawResult<DB>;
}

fn draw_err(e: impl std::fmt::Debug) -> Error {
    Error::invalid(format!("cannot draw the figure: {e:?}"))
}

/// Renders `fig` (still, or `frame` of its animation) into an RGB image at `scale`.
pub fn render_rgb(fig: &impl Figure, scale: f64, frame: Option<usize>) -> Result<RgbImage> {
    ensure_font()?;
    let (w, h) = match frame {
        Some(_) => fig.animation_size(),
        None => fig.size(),
    };
    let s = Scale(scale);
    let (dw, dh) = (s.len(w as f64), s.len(h as f64));
    let mut buf = vec![255u8; dw as usize * dh as usize * 3];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (dw, dh)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        fig.draw(&root, s, frame).map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    RgbImage::from_raw(dw, dh, buf).ok_or_else(|| Error::invalid("figure buffer size"))
}

/// Renders `fig` as an SVG document.
pub fn render_svg(fig: &impl Figure) -> Result<String> {
    ensure_font()?;
    let (w, h) = fig.size();
    let mut out = String::new();
    {
        let root = SVGBackend::with_string(&mut out, (w, h)).into_drawing_area();
        root.fill(&WHITE).map_err(draw_err)?;
        fig.draw(&root, Scale(1.0), None).map_err(draw_err)?;
        root.present().map_err(draw_err)?;
    }
    Ok(out)
}

/// Options of [`write()`].
#[derive(Debug, Clone, Copy)]
pub struct WriteOptions {
    /// Device pixels per logical pixel (PNG, GIF).
    pub scale: f64,
    /// Animation frames per second (GIF).
    pub fps: f64,
}

/// Writes `fig` to `path` in the format its extension names, atomically.
pub fn write(fig: &impl Figure, path: &Path, options: WriteOptions) -> Result<()> {
    if !(options.scale > 0.0 && options.scale <= 16.0) {
        return Err(Error::invalid(format!(
            "--scale {}: give a factor in (0, 16]",
            options.scale
        )));
    }
    let bytes = match Format::from_path(path)? {
        Format::Png => {
            let img = render_rgb(fig, options.scale, None)?;
            crate::io::encode_png(&img)
        }
        Format::Svg => render_svg(fig)?.into_bytes(),
        Format::Gif => {
            let n = fig.animation_frames();
            if n == 0 {
                return Err(Error::invalid(format!(
                    "{}: this figure has no time axis to animate; write .png or .svg",
                    path.display()
                )));
            }
            if !(options.fps > 0.0 && options.fps <= 100.0) {
                return Err(Error::invalid(format!(
                    "--fps {}: give a rate in (0, 100]",
                    options.fps
                )));
            }
            let delay = Delay::from_numer_denom_ms((1000.0 / options.fps).round() as u32, 1);
            let mut out = Vec::new();
            {
                let mut enc = GifEncoder::new_with_speed(&mut out, 10);
                enc.set_repeat(Repeat::Infinite).map_err(gif_err)?;
                for k in 0..n {
                    let rgb = render_rgb(fig, options.scale, Some(k))?;
                    let rgba: RgbaImage = image::DynamicImage::ImageRgb8(rgb).into_rgba8();
                    enc.encode_frame(Frame::from_parts(rgba, 0, 0, delay))
                        .map_err(gif_err)?;
                }
            }
            out
        }
    };
    write_atomic(path, &bytes)
}

fn gif_err(e: image::ImageError) -> Error {
    Error::invalid(format!("cannot encode the GIF: {e}"))
}
