//! Perception parity with the reference forward pass (eval mode), for Ball and Cloth, with
//! bounds about ten times what vcdn measures (so that a regression shows, not only a broken
//! port): keypoints from the golden inputs within 3e-6 (measured 3e-7 Ball, 2e-7 Cloth), the
//! golden reconstruction within 1.5e-6 mean absolute difference (1.4e-7, 7.7e-8), keypoints
//! from the frame files through vcdn's own loading and resizing within 0.009 (Ball, 0.0009)
//! and 0.05 (Cloth, 0.011; the reference's own bound for a correct port is about 0.02).

mod common;

use std::path::Path;

use candle_core::{Device, IndexOp, Tensor};
use vcdn::data::video::load_image;
use vcdn::model::checkpoint::{load_perception, read_safetensors, Checkpoint};
use vcdn::model::perception::preprocess;

fn max_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

fn mean_abs_diff(a: &Tensor, b: &Tensor) -> f32 {
    (a - b)
        .unwrap()
        .abs()
        .unwrap()
        .mean_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// Bounds of one world: keypoints from golden inputs, from frame files, reconstruction MAD.
struct Bounds {
    golden: f32,
    files: f32,
    reconstruction: f32,
}

fn check_env(dir: &Path, episodes: usize, frames: usize, ext: &str, bounds: Bounds) {
    let dev = Device::Cpu;
    let checkpoint = Checkpoint::open(&dir.join("perception.safetensors")).unwrap();
    let loaded = load_perception(&checkpoint, &dev).unwrap();
    let (golden, _) = read_safetensors(&dir.join("golden.safetensors")).unwrap();
    let mut worst_golden = 0f32;
    let mut worst_files = 0f32;
    for n in 0..episodes {
        let inputs = &golden[&format!("episode{n}.inputs")];
        let expected = &golden[&format!("episode{n}.keypoints")];
        let kp = loaded.model.keypoints(inputs).unwrap();
        let d = max_abs_diff(&kp, expected);
        assert!(
            d <= bounds.golden,
            "{}: episode {n}: keypoints from golden inputs differ by {d}",
            dir.display()
        );
        worst_golden = worst_golden.max(d);
        let images: Vec<_> = (0..frames)
            .map(|t| load_image(&dir.join(format!("demo/{n}/fig_{t}.{ext}"))).unwrap())
            .collect();
        let ours = preprocess(&images, loaded.config.image_size, &dev).unwrap();
        let kp_files = loaded.model.keypoints(&ours).unwrap();
        let d = max_abs_diff(&kp_files, expected);
        assert!(
            d <= bounds.files,
            "{}: episode {n}: keypoints from frame files differ by {d}",
            dir.display()
        );
        worst_files = worst_files.max(d);
    }
    let src = golden["reconstruction.source"].unsqueeze(0).unwrap();
    let tgt = golden["reconstruction.target"].unsqueeze(0).unwrap();
    let rec = loaded.model.reconstruct(&src, &tgt, false).unwrap();
    let mad = mean_abs_diff(&rec.output.i(0).unwrap(), &golden["reconstruction.output"]);
    eprintln!(
        "{}: keypoints vs golden (inputs) {worst_golden:.2e}, (frame files) {worst_files:.4}; reconstruction MAD {mad:.2e}",
        dir.display()
    );
    assert!(
        mad <= bounds.reconstruction,
        "reconstruction differs by {mad} on average"
    );
}

#[test]
fn ball_perception_matches_the_reference() {
    let Some(reference) = common::reference_dir("Ball perception parity") else {
        return;
    };
    let bounds = Bounds {
        golden: 3e-6,
        files: 0.009,
        reconstruction: 1.5e-6,
    };
    check_env(&reference.join("ball"), 5, 20, "png", bounds);
}

#[test]
fn cloth_perception_matches_the_reference() {
    let Some(reference) = common::reference_dir("Cloth perception parity") else {
        return;
    };
    let bounds = Bounds {
        golden: 3e-6,
        files: 0.05,
        reconstruction: 1.5e-6,
    };
    check_env(&reference.join("cloth"), 3, 10, "jpg", bounds);
}
