//! Pictures of the perception module: model tensors as images, heatmaps coloured per
//! keypoint, and the per-frame keypoint logging of `vcdn keypoints`.

use candle_core::Tensor;
use image::{Rgb, RgbImage, Rgba, RgbaImage};
use rerun::RecordingStream;

use super::{paths, style};
use crate::data::video::{Video, VideoKind};
use crate::error::{Error, Result};
use crate::io::{encode_jpeg, encode_png};
use crate::model::perception::{Detections, PixelMap};
use crate::model::tracks::{lost_keypoints, spare_keypoints};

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

/// How strongly the heatmap of a keypoint that finds no object is drawn, against 1 for the
/// others: such a keypoint's softmax is spread over the whole frame, so at full strength its
/// peak-normalised map would wash the frame in its colour and hide the balls' own maps.
pub const SPARE_HEATMAP_STRENGTH: f32 = 0.15;

/// Scales the rows `[K, h, w]` of the keypoints marked in `spare` by
/// [`SPARE_HEATMAP_STRENGTH`], leaving the others as they are.
pub fn fade_spare_heatmaps(heat: &Tensor, spare: &[bool]) -> Result<Tensor> {
    let k = heat.dim(0).map_err(tensor_err)?;
    if !spare.iter().take(k).any(|&s| s) {
        return Ok(heat.clone());
    }
    let scale: Vec<f32> = (0..k)
        .map(|j| {
            if spare.get(j).copied().unwrap_or(false) {
                SPARE_HEATMAP_STRENGTH
            } else {
                1.0
            }
        })
        .collect();
    let scale = Tensor::from_vec(scale, (k, 1, 1), heat.device()).map_err(tensor_err)?;
    heat.broadcast_mul(&scale).map_err(tensor_err)
}

/// Logs one frame's keypoints (and their trails) over the frame at `paths::KEYPOINTS`; a
/// keypoint that lost its object in this frame (`lost[k]`, see
/// [`crate::model::tracks::lost_keypoints`]) is drawn faint and labelled "lost", one that
/// finds no object in the video (`spare[k]`, see [`spare_keypoints`]) faint and labelled "no
/// object".
pub fn log_keypoints(
    rec: &RecordingStream,
    history: &[Vec<[f32; 2]>],
    lost: &[bool],
    spare: &[bool],
    radius: f32,
) -> Result<()> {
    let Some(now) = history.last() else {
        return Ok(());
    };
    let k = now.len();
    let is_lost = |j: usize| lost.get(j).copied().unwrap_or(false);
    let is_spare = |j: usize| spare.get(j).copied().unwrap_or(false);
    rec.log(
        paths::KEYPOINTS,
        &rerun::Points2D::new(now.clone())
            .with_colors((0..k).map(|j| style::keypoint_rgba_lost(j, is_lost(j) || is_spare(j))))
            .with_radii(vec![radius; k])
            .with_labels((0..k).map(|j| {
                if is_spare(j) {
                    format!("{j} no object")
                } else if is_lost(j) {
                    format!("{j} lost")
                } else {
                    j.to_string()
                }
            })),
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

/// JPEG quality of a video file's frames logged as images ([`log_frame`]).
const FRAME_JPEG_QUALITY: u8 = 90;

/// Logs frame `t` of `video` at the current time: a frame folder's frames as their files' own
/// bytes, a GIF's PNG-encoded, a video file's (ffmpeg) JPEG-encoded. A video file does not go
/// in as a Rerun video asset with frame references, though that would be leaner: the Rerun
/// 0.36 viewer draws a video frame black under a transparent image, and the heatmaps lie over
/// the frame. A JPEG frame at quality 90 is under 2 levels off the decoded one on average (a
/// 500-frame reference demo as H.264 MP4 records in 3.5 MB with JPEG frames, 3.2 MB as an
/// asset).
fn log_frame(rec: &RecordingStream, video: &Video, t: usize) -> Result<()> {
    let image = match video.kind {
        VideoKind::FrameFolder => {
            let file = std::path::Path::new(&video.frame_names[t]);
            let bytes = std::fs::read(file).map_err(|e| Error::io(file, e))?;
            rerun::EncodedImage::from_file_contents(bytes)
        }
        VideoKind::Gif => rerun::EncodedImage::from_file_contents(encode_png(&video.frames[t])),
        VideoKind::Ffmpeg => rerun::EncodedImage::from_file_contents(encode_jpeg(
            &video.frames[t],
            FRAME_JPEG_QUALITY,
        )),
    };
    rec.log(paths::FRAME, &image).map_err(rr)
}

/// PNG bytes of an RGBA image.
fn encode_png_rgba(img: &RgbaImage) -> Vec<u8> {
    use image::ImageEncoder;
    let mut bytes = Vec::new();
    image::codecs::png::PngEncoder::new(&mut bytes)
        .write_image(
            img.as_raw(),
            img.width(),
            img.height(),
            image::ExtendedColorType::Rgba8,
        )
        .expect("PNG encoding of a non-empty RGBA image into memory cannot fail");
    bytes
}

/// Logs a video's keypoint detection frame by frame (the `vcdn keypoints` recording): the
/// frame, keypoints with their trails, the heatmaps over the frame (when `detections` holds
/// them) and the reconstruction of each frame (`reconstructions[t]`, model scale); `on_frame`
/// is called after each frame.
///
/// Kept lean: frames go in as the video file or the frame files themselves,
/// heatmaps at half the frame's resolution and reconstructions at the model's, as PNG.
pub fn log_keypoint_video(
    rec: &RecordingStream,
    video: &Video,
    detections: &Detections,
    reconstructions: &[Tensor],
    map: PixelMap,
    on_frame: &mut dyn FnMut(),
) -> Result<()> {
    let radius = (map.width.max(map.height) as f32 / 64.0).max(1.0);
    // Heatmaps go in as PNG at half the frame's resolution (at least the model's map size),
    // stretched over the frame by a transform: the viewer magnifies encoded images by nearest
    // neighbour, so they are smoothed here to a size where its blocks are not seen.
    let heat_side = (map.width.max(map.height) / 2).max(map.map_size as u32);
    rec.log_static(
        paths::HEATMAPS,
        &rerun::Transform3D::from_scale([
            map.width as f32 / heat_side as f32,
            map.height as f32 / heat_side as f32,
            1.0,
        ]),
    )
    .map_err(rr)?;
    let lost = lost_keypoints(&detections.spread, &detections.recovered);
    // Keypoints that find no object in this video (more keypoints than it has balls): drawn
    // faint and labelled, as graphs and `vcdn eval --extrapolate` leave them out.
    let spare = spare_keypoints(&detections.spread);
    let mut history: Vec<Vec<[f32; 2]>> = Vec::new();
    for t in 0..video.len() {
        crate::interrupt::check()?;
        rec.set_time_sequence(paths::TIMELINE_FRAME, t as i64);
        log_frame(rec, video, t)?;
        history.push(
            detections.keypoints[t]
                .iter()
                .map(|p| map.keypoint(*p))
                .collect(),
        );
        if history.len() > super::episode::TRAIL_FRAMES {
            history.remove(0);
        }
        log_keypoints(rec, &history, &lost[t], &spare, radius)?;
        if let Some(maps) = &detections.heatmaps {
            let heat = fade_spare_heatmaps(&peak_normalised(&maps[t], map.map_size)?, &spare)?;
            let layer = image::imageops::resize(
                &heatmap_image(&heat, map.map_size as u32)?,
                heat_side,
                heat_side,
                image::imageops::FilterType::Triangle,
            );
            rec.log(
                paths::HEATMAPS,
                &rerun::EncodedImage::from_file_contents(encode_png_rgba(&layer))
                    .with_draw_order(5.0),
            )
            .map_err(rr)?;
        }
        if let Some(r) = reconstructions.get(t) {
            rec.log(
                paths::RECONSTRUCTION,
                &rerun::EncodedImage::from_file_contents(encode_png(&model_image_to_rgb(r)?)),
            )
            .map_err(rr)?;
        }
        on_frame();
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn a_video_files_frames_as_jpeg_stay_close_to_the_decoded_frame() {
        let view = crate::sim::render::View::new(110);
        let frame = crate::sim::render::render_frame(&[[0.0, 0.0], [30.0, -20.0]], 6.0, view);
        let bytes = encode_jpeg(&frame, FRAME_JPEG_QUALITY);
        assert_eq!(&bytes[..2], &[0xFF, 0xD8]);
        let back = image::load_from_memory(&bytes).unwrap().to_rgb8();
        let diff: f64 = frame
            .as_raw()
            .iter()
            .zip(back.as_raw())
            .map(|(a, b)| (*a as f64 - *b as f64).abs())
            .sum::<f64>()
            / frame.as_raw().len() as f64;
        assert!(diff < 2.0, "{diff} levels off on average");
        assert!(
            bytes.len() < frame.as_raw().len() / 4,
            "{} bytes",
            bytes.len()
        );
    }

    #[test]
    fn spare_keypoints_heatmaps_are_faded_and_lose_to_used_ones() -> Result<()> {
        // Keypoint 0 peaks in cell 0, keypoint 1 (spare) is flat over the whole 2x2 map.
        let heat = Tensor::from_vec(
            vec![1.0f32, 0.1, 0.1, 0.1, 1.0, 1.0, 1.0, 1.0],
            (2, 2, 2),
            &Device::Cpu,
        )
        .map_err(tensor_err)?;
        let faded = fade_spare_heatmaps(&heat, &[false, true])?;
        let v: Vec<f32> = faded
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .map_err(tensor_err)?;
        assert_eq!(&v[..4], &[1.0, 0.1, 0.1, 0.1]);
        assert!(v[4..]
            .iter()
            .all(|&x| (x - SPARE_HEATMAP_STRENGTH).abs() < 1e-6));
        let image = heatmap_image(&faded, 2)?;
        // Cell 0 is keypoint 0's at full strength; the others are the spare one's, faint.
        assert_eq!(image.get_pixel(0, 0)[3], 255);
        assert!(image.get_pixel(1, 1)[3] <= (SPARE_HEATMAP_STRENGTH * 255.0) as u8 + 1);
        // Without spare keypoints nothing changes.
        let same = fade_spare_heatmaps(&heat, &[false, false])?;
        let w: Vec<f32> = same
            .flatten_all()
            .and_then(|t| t.to_vec1())
            .map_err(tensor_err)?;
        assert_eq!(w[4], 1.0);
        Ok(())
    }
}
