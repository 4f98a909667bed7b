//! Pictures of the perception module: model tensors as images, heatmaps coloured per
//! keypoint, and the per-frame keypoint logging of `vcdn keypoints`.

use candle_core::Tensor;
use image::{Rgb, RgbImage, Rgba, RgbaImage};
use rerun::RecordingStream;

use super::{paths, style};
use crate::error::{Error, Result};
use crate::model::perception::{Detections, PixelMap};

fn tensor_err(e: candle_core::Error) -> Error {
    Error::invalid(format!("tensor to image: {e}"))
}

fn rr(e: rerun::RecordingStreamError) -> Error {
    Error::invalid(format!("cannot log to the recording: {e}"))
}

/// A model image `[3, S, S]` in [-1, 1] as RGB.
pub fn model_image_to_rgb(t: &Tensor) -> Result<RgbImage> {
    let (c, h, w) = t.dims3().map_err(tensor_err)?;
    if c != 3 {
        return Err(Error::invalid(format!("expected 3 channels, got {c}")));
    }
    let v: Vec<f32> = t
        .flatten_all()
        .and_then(|t| t.to_vec1())
        .map_err(tensor_err)?;
    let plane = h * w;
    Ok(RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let k = y as usize * w + x as usize;
        let px = |ch: usize| {
            (((v[ch * plane + k] * 0.5 + 0.5) * 255.0)
                .round()
                .clamp(0.0, 255.0)) as u8
        };
        Rgb([px(0), px(1), px(2)])
    }))
}

/// Heatmaps `[K, h, w]` (values in [0, 1]) as one RGBA image of `size` x `size`: each cell
/// takes the colour of its strongest keypoint, with that heatmap's value as opacity.
pub fn heatmap_image(heatmaps: &Tensor, size: u32) -> Result<RgbaImage> {
    let (k, h, w) = heatmaps.dims3().map_err(tensor_err)?;
    let v: Vec<f32> = heatmaps
        .flatten_all()
        .and_then(|t| t.to_vec1())
        .map_err(tensor_err)?;
    let small = RgbaImage::from_fn(w as u32, h as u32, |x, y| {
        let cell = y as usize * w + x as usize;
        let (best, value) = (0..k)
            .map(|j| (j, v[j * h * w + cell]))
            .fold((0, 0f32), |a, b| if b.1 > a.1 { b } else { a });
        let [r, g, b, _] = style::keypoint_rgba(best);
        Rgba([r, g, b, (value.clamp(0.0, 1.0) * 255.0) as u8])
    });
    Ok(image::imageops::resize(
        &small,
        size,
        size,
        image::imageops::FilterType::Triangle,
    ))
}

/// Normalises each keypoint's softmax heatmap `[K, h*w]` to a peak of 1, as `[K, h, w]`.
pub fn peak_normalised(prob: &Tensor, side: usize) -> Result<Tensor> {
    let k = prob.dim(0).map_err(tensor_err)?;
    let peak = prob.max_keepdim(1).map_err(tensor_err)?;
    prob.broadcast_div(&(peak + 1e-12).map_err(tensor_err)?)
        .and_then(|t| t.reshape((k, side, side)))
        .map_err(tensor_err)
}

/// Logs one frame's keypoints (and their trails) over the frame at `paths::KEYPOINTS`.
pub fn log_keypoints(rec: &RecordingStream, history: &[Vec<[f32; 2]>], radius: f32) -> Result<()> {
    let Some(now) = history.last() else {
        return Ok(());
    };
    let k = now.len();
    rec.log(
        paths::KEYPOINTS,
        &rerun::Points2D::new(now.clone())
            .with_colors((0..k).map(style::keypoint_rgba))
            .with_radii(vec![radius; k])
            .with_labels((0..k).map(|j| format!("kp {j}"))),
    )
    .map_err(rr)?;
    let trails: Vec<Vec<[f32; 2]>> = (0..k)
        .map(|j| history.iter().map(|f| f[j]).collect())
        .collect();
    rec.log(
        paths::KEYPOINT_TRAILS,
        &rerun::LineStrips2D::new(trails)
            .with_colors((0..k).map(style::keypoint_rgba))
            .with_radii(vec![radius * 0.3; k]),
    )
    .map_err(rr)
}

/// Logs an RGB image.
pub fn log_rgb(rec: &RecordingStream, path: &str, img: &RgbImage) -> Result<()> {
    rec.log(
        path,
        &rerun::Image::from_rgb24(img.as_raw().clone(), [img.width(), img.height()]),
    )
    .map_err(rr)
}

/// Logs an RGBA image (drawn over what lies beneath it in the view).
pub fn log_rgba(rec: &RecordingStream, path: &str, img: &RgbaImage) -> Result<()> {
    rec.log(
        path,
        &rerun::Image::from_rgba32(img.as_raw().clone(), [img.width(), img.height()])
            .with_draw_order(5.0),
    )
    .map_err(rr)
}

/// Logs a video's keypoint detection frame by frame (the `vcdn keypoints` recording): the
/// frame, keypoints with their trails, the heatmaps over the frame (when `detections` holds
/// them) and the reconstruction of each frame (`reconstructions[t]`, model scale); `on_frame`
/// is called after each frame.
pub fn log_keypoint_video(
    rec: &RecordingStream,
    frames: &[RgbImage],
    detections: &Detections,
    reconstructions: &[Tensor],
    map: PixelMap,
    on_frame: &mut dyn FnMut(),
) -> Result<()> {
    let radius = (map.width.max(map.height) as f32 / 64.0).max(1.0);
    let mut history: Vec<Vec<[f32; 2]>> = Vec::new();
    for (t, frame) in frames.iter().enumerate() {
        crate::interrupt::check()?;
        rec.set_time_sequence(paths::TIMELINE_FRAME, t as i64);
        log_rgb(rec, paths::FRAME, frame)?;
        history.push(
            detections.keypoints[t]
                .iter()
                .map(|p| map.keypoint(*p))
                .collect(),
        );
        if history.len() > super::episode::TRAIL_FRAMES {
            history.remove(0);
        }
        log_keypoints(rec, &history, radius)?;
        if let Some(maps) = &detections.heatmaps {
            let heat = peak_normalised(&maps[t], map.map_size)?;
            let layer = image::imageops::resize(
                &heatmap_image(&heat, map.map_size as u32)?,
                map.width,
                map.height,
                image::imageops::FilterType::Triangle,
            );
            log_rgba(rec, paths::HEATMAPS, &layer)?;
        }
        if let Some(r) = reconstructions.get(t) {
            log_rgb(rec, paths::RECONSTRUCTION, &model_image_to_rgb(r)?)?;
        }
        on_frame();
    }
    Ok(())
}
