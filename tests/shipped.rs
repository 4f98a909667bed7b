//! The shipped checkpoints still do what the README says: regression bounds just outside the
//! README's figures, measured the way `vcdn eval` measures them (from pixels).

mod common;

use std::path::Path;

use candle_core::Device;
use vcdn::data::dataset::Dataset;
use vcdn::eval::discovery::{evaluate, Protocol};
use vcdn::eval::keypoints::evaluate_keypoints;
use vcdn::model::checkpoint::{load_perception, Checkpoint};
use vcdn::model::discovery::{load_causal, Variant};
use vcdn::model::tracks::load_tracks;

fn shipped(name: &str) -> Checkpoint {
    Checkpoint::Folder(
        Path::new(env!("CARGO_MANIFEST_DIR"))
            .join("checkpoints")
            .join(name),
    )
}

/// On the five reference demos (the reference's own engine and renderer), from pixels: the
/// README reports keypoint MSE 0.0000014 over 500 frames (sub-pixel keypoints that follow
/// their ball's colour, fitted by a disc; 0.00000035 over the first 100, 0.0000011 with
/// centroids, which the bound below refuses), edge accuracy 100% median and 98% mean
/// at 100 observed frames, and a step-40 error of 0.039 against the baseline's 0.201.
#[test]
fn the_shipped_ball_checkpoint_on_the_reference_demos() {
    let Some(reference) = common::reference_dir("the shipped Ball checkpoint regression") else {
        return;
    };
    let dev = Device::Cpu;
    let ckpt = shipped("ball");
    let demos = reference.join("ball/demo");
    let dataset = Dataset::open(&demos).unwrap();
    let perception = load_perception(&ckpt, &dev).unwrap();
    let keypoints = evaluate_keypoints(
        &perception,
        &dataset.train,
        Some(100),
        "demos",
        &dev,
        &mut || (),
    )
    .unwrap();
    eprintln!("keypoint MSE, first 100 frames: {:.2e}", keypoints.mean_mse);
    assert!(keypoints.mean_mse <= 8e-7, "{}", keypoints.mean_mse);

    let cache = tempfile::tempdir().unwrap();
    let tracks = load_tracks(
        &dataset.train,
        Some(&perception),
        cache.path(),
        &dev,
        &mut || (),
    )
    .unwrap();
    let model = load_causal(&ckpt, Variant::Full, &dev).unwrap();
    let baseline = load_causal(&ckpt, Variant::Baseline, &dev).unwrap();
    let report = evaluate(
        &model.model,
        &model.relation_names,
        Some(&baseline.model),
        &tracks,
        &Protocol::default(),
        &dev,
    )
    .unwrap();
    let at100 = report
        .edge_accuracy
        .iter()
        .find(|p| p.observed_frames == 100)
        .unwrap();
    let (model_40, baseline_40) = (
        *report.rollout_model.last().unwrap(),
        *report.rollout_baseline.as_ref().unwrap().last().unwrap(),
    );
    eprintln!(
        "edge accuracy at 100 frames: median {:.3}, mean {:.3}; step-40 error {model_40:.4} vs baseline {baseline_40:.4}",
        at100.median, at100.mean
    );
    assert!(at100.median >= 0.9, "{at100:?}");
    assert!(at100.mean >= 0.94, "{at100:?}");
    assert!(model_40 <= 0.05, "{model_40}");
    assert!(model_40 <= 0.4 * baseline_40, "{model_40} vs {baseline_40}");
}

/// On the first five of the README's 20 held-out cloth episodes (`vcdn simulate --env cloth
/// --episodes 20 --frames 150 --seed 12`), from pixels: the model predicts far better than
/// the baseline at step 40 (README, 20 episodes: 0.0394 against 0.1659).
#[test]
fn the_shipped_cloth_checkpoint_predicts_held_out_episodes() {
    let dev = Device::Cpu;
    let data = tempfile::tempdir().unwrap();
    let out = common::run_in(
        data.path(),
        &[
            "simulate",
            "--env",
            "cloth",
            "--episodes",
            "5",
            "--frames",
            "150",
            "--seed",
            "12",
            "--size",
            "64",
            "--out",
            "test",
        ],
    );
    common::ok(&out);
    let ckpt = shipped("cloth");
    let dataset = Dataset::open(&data.path().join("test")).unwrap();
    let perception = load_perception(&ckpt, &dev).unwrap();
    let tracks = load_tracks(
        &dataset.train,
        Some(&perception),
        &data.path().join("cache"),
        &dev,
        &mut || (),
    )
    .unwrap();
    let model = load_causal(&ckpt, Variant::Full, &dev).unwrap();
    let baseline = load_causal(&ckpt, Variant::Baseline, &dev).unwrap();
    let report = evaluate(
        &model.model,
        &model.relation_names,
        Some(&baseline.model),
        &tracks,
        &Protocol::default(),
        &dev,
    )
    .unwrap();
    let (model_40, baseline_40) = (
        *report.rollout_model.last().unwrap(),
        *report.rollout_baseline.as_ref().unwrap().last().unwrap(),
    );
    eprintln!("cloth step-40 error {model_40:.4} vs baseline {baseline_40:.4}");
    assert!(model_40 <= CLOTH_STEP_40_BOUND, "{model_40}");
    assert!(model_40 <= 0.4 * baseline_40, "{model_40} vs {baseline_40}");
}

/// Just above what these five episodes measure, 0.0430 (the baseline: 0.1594).
const CLOTH_STEP_40_BOUND: f64 = 0.047;

/// A video with fewer balls than the shipped perception has keypoints: the keypoints left
/// over find no ball (wide heatmaps) and are dropped, so the graph is one of the balls; `vcdn
/// eval --extrapolate` measures it from pixels beside the ground-truth keypoints.
#[test]
fn keypoints_that_find_no_ball_are_dropped_for_fewer_balls() {
    let dir = tempfile::tempdir().unwrap();
    for (out, balls, seed) in [("three", "3", "61"), ("five", "5", "62")] {
        common::ok(&common::run_in(
            dir.path(),
            &[
                "simulate",
                "--episodes",
                "2",
                "--frames",
                "150",
                "--balls",
                balls,
                "--seed",
                seed,
                "--size",
                "110",
                "--out",
                out,
            ],
        ));
    }
    let dev = Device::Cpu;
    let perception = load_perception(&shipped("ball"), &dev).unwrap();
    let entries = Dataset::open(&dir.path().join("three")).unwrap().train;
    let cache = tempfile::tempdir().unwrap();
    let all = load_tracks(&entries, Some(&perception), cache.path(), &dev, &mut || ()).unwrap();
    let used = vcdn::model::tracks::load_tracks_selecting(
        &entries,
        Some(&perception),
        true,
        cache.path(),
        &dev,
        &mut || (),
    )
    .unwrap();
    for (a, u) in all.iter().zip(&used) {
        assert_eq!(a.num_nodes(), 5);
        assert_eq!(u.num_nodes(), 3, "track {}", u.name);
        // The kept keypoints are the ones on the balls: their matching error is small.
        let mse = u.truth.as_ref().unwrap().keypoint_mse;
        assert!(mse < 0.01, "{mse}");
    }
    let out = common::ok(&common::run_in(
        dir.path(),
        &[
            "eval",
            "--data",
            "five",
            "--extrapolate",
            "three",
            "--json",
            "eval.json",
        ],
    ));
    assert!(out.contains("edge accuracy per number of balls"), "{out}");
    assert!(out.contains("| 3 | "), "{out}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("eval.json")).unwrap()).unwrap();
    let x = &json["extrapolation"][0];
    assert_eq!(x["report"]["nodes"], 3);
    assert_eq!(x["from_pixels"]["nodes"], 3);
    assert!(x["from_pixels"]["keypoint_mse_mean"].as_f64().unwrap() > 0.0);
}

/// `checkpoints/ball-multi`: a perception with 8 keypoints for videos of 3 to 8 balls beside
/// the Ball dynamics. On a 6-ball and on a 3-ball video `vcdn infer` gives a graph of the
/// balls, the keypoints without a ball of their own left out; on an 8-ball video, where its
/// heatmaps put two keypoints on one ball and none on another, a graph of all eight (the
/// doubled keypoint moved onto the missed ball: `cover_missed`).
#[test]
fn the_multi_count_checkpoint_gives_a_graph_of_the_balls_in_view() {
    let dir = tempfile::tempdir().unwrap();
    let ckpt = Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/ball-multi");
    let ckpt = ckpt.to_str().unwrap();
    for (balls, seed) in [(6usize, "64"), (3, "65"), (8, "66")] {
        let out = format!("b{balls}");
        common::ok(&common::run_in(
            dir.path(),
            &[
                "simulate",
                "--episodes",
                "1",
                "--frames",
                "120",
                "--balls",
                &balls.to_string(),
                "--seed",
                seed,
                "--size",
                "110",
                "--out",
                &out,
            ],
        ));
        let json = format!("{out}.json");
        common::ok(&common::run_in(
            dir.path(),
            &[
                "infer",
                "--checkpoint",
                ckpt,
                "--video",
                &format!("{out}/0"),
                "--json",
                &json,
            ],
        ));
        let graph: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join(&json)).unwrap()).unwrap();
        let pairs = graph["pairs"].as_array().unwrap().len();
        assert_eq!(pairs, balls * (balls - 1) / 2, "{balls} balls");
    }
}
