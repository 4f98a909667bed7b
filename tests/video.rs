//! Video sources: frame folders (reference and natural order), GIF, ffmpeg containers.

use image::{Rgb, RgbImage};
use vcdn::data::video::{Video, VideoKind};

fn frame(value: u8, size: u32) -> RgbImage {
    RgbImage::from_pixel(size, size, Rgb([value, 255 - value, 7]))
}

#[test]
fn a_reference_frame_folder_is_ordered_by_frame_number() {
    let dir = tempfile::tempdir().unwrap();
    for t in [0u8, 1, 2, 10, 11] {
        frame(t * 10, 16)
            .save(dir.path().join(format!("fig_{t}.png")))
            .unwrap();
    }
    let video = Video::open(dir.path()).unwrap();
    assert_eq!(video.kind, VideoKind::FrameFolder);
    let firsts: Vec<u8> = video
        .frames
        .iter()
        .map(|f| f.get_pixel(0, 0).0[0])
        .collect();
    assert_eq!(firsts, vec![0, 10, 20, 100, 110]);
}

#[test]
fn other_frame_folders_use_natural_order_and_accept_jpeg() {
    let dir = tempfile::tempdir().unwrap();
    frame(30, 16).save(dir.path().join("shot10.png")).unwrap();
    frame(10, 16).save(dir.path().join("shot2.png")).unwrap();
    frame(20, 16).save(dir.path().join("shot3.jpg")).unwrap();
    std::fs::write(dir.path().join("notes.txt"), "not a frame").unwrap();
    let video = Video::open(dir.path()).unwrap();
    assert_eq!(video.len(), 3);
    assert!(video.frame_names[0].ends_with("shot2.png"));
    assert!(video.frame_names[1].ends_with("shot3.jpg"));
    assert!(video.frame_names[2].ends_with("shot10.png"));
}

#[test]
fn frames_of_differing_sizes_are_an_error_naming_the_first_offender() {
    let dir = tempfile::tempdir().unwrap();
    frame(0, 16).save(dir.path().join("fig_0.png")).unwrap();
    frame(0, 16).save(dir.path().join("fig_1.png")).unwrap();
    frame(0, 20).save(dir.path().join("fig_2.png")).unwrap();
    frame(0, 24).save(dir.path().join("fig_3.png")).unwrap();
    let err = Video::open(dir.path()).unwrap_err().to_string();
    assert!(err.contains("fig_2.png") && err.contains("20x20"), "{err}");
}

#[test]
fn an_empty_folder_and_an_undecodable_frame_are_errors() {
    let dir = tempfile::tempdir().unwrap();
    let err = Video::open(dir.path()).unwrap_err().to_string();
    assert!(err.contains("no PNG or JPEG frames"), "{err}");
    std::fs::write(dir.path().join("fig_0.png"), b"not a png").unwrap();
    let err = Video::open(dir.path()).unwrap_err().to_string();
    assert!(
        err.contains("fig_0.png") && err.contains("cannot be decoded"),
        "{err}"
    );
}

#[test]
fn an_animated_gif_is_decoded_frame_by_frame() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("clip.gif");
    {
        let file = std::fs::File::create(&path).unwrap();
        let mut enc = image::codecs::gif::GifEncoder::new(file);
        let frames = [0u8, 120, 240].map(|v| {
            let rgba = image::DynamicImage::ImageRgb8(RgbImage::from_pixel(12, 12, Rgb([v, v, v])))
                .to_rgba8();
            image::Frame::new(rgba)
        });
        enc.encode_frames(frames).unwrap();
    }
    let video = Video::open(&path).unwrap();
    assert_eq!(video.kind, VideoKind::Gif);
    assert_eq!(video.len(), 3);
    assert_eq!(video.size(), (12, 12));
    let greys: Vec<u8> = video
        .frames
        .iter()
        .map(|f| f.get_pixel(5, 5).0[0])
        .collect();
    for (g, want) in greys.iter().zip([0u8, 120, 240]) {
        assert!((*g as i32 - want as i32).abs() <= 2, "{greys:?}");
    }
}

#[test]
fn mp4_goes_through_ffmpeg_or_says_ffmpeg_is_missing() {
    let dir = tempfile::tempdir().unwrap();
    let has_ffmpeg = std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok();
    if has_ffmpeg {
        for t in 0..6u8 {
            frame(t * 40, 32)
                .save(dir.path().join(format!("f{t:02}.png")))
                .unwrap();
        }
        let mp4 = dir.path().join("clip.mp4");
        let status = std::process::Command::new("ffmpeg")
            .args(["-v", "error", "-y", "-framerate", "10", "-i"])
            .arg(dir.path().join("f%02d.png"))
            .args(["-pix_fmt", "yuv420p"])
            .arg(&mp4)
            .status()
            .unwrap();
        assert!(status.success());
        let video = Video::open(&mp4).unwrap();
        assert_eq!(video.kind, VideoKind::Ffmpeg);
        assert_eq!(video.len(), 6);
        assert_eq!(video.size(), (32, 32));
        let reds: Vec<i32> = video
            .frames
            .iter()
            .map(|f| f.get_pixel(16, 16).0[0] as i32)
            .collect();
        for (r, want) in reds.iter().zip((0..6).map(|t| t * 40)) {
            assert!((r - want).abs() <= 12, "{reds:?}");
        }
    } else {
        eprintln!("NOTICE: ffmpeg is not installed; checking the missing-ffmpeg error only");
    }
    // Whatever is installed, a missing ffmpeg is reported as such.
    let mp4 = dir.path().join("missing.mp4");
    std::fs::write(&mp4, b"\0\0\0\x18ftypmp42").unwrap();
    std::env::set_var("VCDN_FFMPEG", "/nonexistent/ffmpeg");
    let err = Video::open(&mp4).unwrap_err().to_string();
    std::env::remove_var("VCDN_FFMPEG");
    assert!(
        err.contains("needs ffmpeg, which is not installed"),
        "{err}"
    );
}
