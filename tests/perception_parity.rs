//! Perception parity with the reference forward pass (eval mode), for Ball and Cloth:
//! keypoints from the golden inputs within 1e-4, the golden reconstruction within 1e-3 mean
//! absolute difference, keypoints from the frame files through vcdn's own loading and
//! resizing within 0.02.

mod common;

use std::path::Path;

use candle_core::{Device, IndexOp, Tensor};
use vcdn::data::video::load_image;
use vcdn::model::checkpoint::{load_perception, read_safetensors};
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

fn check_env(dir: &Path, episodes: usize, frames: usize, ext: &str) {
    let dev = Device::Cpu;
    let loaded = load_perception(&dir.join("perception.safetensors"), &dev).unwrap();
    let (golden, _) = read_safetensors(&dir.join("golden.safetensors")).unwrap();
    let mut worst_golden = 0f32;
    let mut worst_files = 0f32;
    for n in 0..episodes {
        let inputs = &golden[&format!("episode{n}.inputs")];
        let expected = &golden[&format!("episode{n}.keypoints")];
        let kp = loaded.model.keypoints(inputs).unwrap();
        let d = max_abs_diff(&kp, expected);
        assert!(
            d <= 1e-4,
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
            d <= 0.02,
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
    assert!(mad <= 1e-3, "reconstruction differs by {mad} on average");
}

#[test]
fn ball_perception_matches_the_reference() {
    let Some(reference) = common::reference_dir("Ball perception parity") else {
        return;
    };
    check_env(&reference.join("ball"), 5, 20, "png");
}

#[test]
fn cloth_perception_matches_the_reference() {
    let Some(reference) = common::reference_dir("Cloth perception parity") else {
        return;
    };
    check_env(&reference.join("cloth"), 3, 10, "jpg");
}
