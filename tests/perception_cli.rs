//! `vcdn train perception` and `vcdn keypoints` end to end, with tiny models.

mod common;

use std::collections::HashMap;
use std::path::Path;

use common::{assert_clean_failure, read_rrd, run_in};

fn tiny_data(dir: &Path) {
    let out = run_in(
        dir,
        &[
            "simulate",
            "--episodes",
            "4",
            "--frames",
            "8",
            "--size",
            "32",
            "--out",
            "data",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

fn train(dir: &Path, out: &str, steps: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        "perception",
        "--data",
        "data",
        "--out",
        out,
        "--steps",
        steps,
        "--batch",
        "2",
        "--nf",
        "2",
        "--image-size",
        "16",
        "--keypoints",
        "3",
        "--valid-every",
        "2",
        "--checkpoint-every",
        "2",
        "--valid-pairs",
        "2",
    ];
    args.extend_from_slice(extra);
    run_in(dir, &args)
}

fn weights(path: &Path) -> HashMap<String, Vec<f32>> {
    let (tensors, _) = vcdn::model::checkpoint::read_safetensors(path).unwrap();
    tensors
        .into_iter()
        .filter(|(_, t)| t.dtype() == candle_core::DType::F32)
        .map(|(k, t)| (k, t.flatten_all().unwrap().to_vec1().unwrap()))
        .collect()
}

#[test]
fn training_writes_a_complete_checkpoint_and_a_recording() {
    let dir = tempfile::tempdir().unwrap();
    tiny_data(dir.path());
    let out = train(dir.path(), "ck", "4", &["--save", "train.rrd"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let ck = dir.path().join("ck");
    for f in [
        "perception.safetensors",
        "optimizer.safetensors",
        "config.json",
    ] {
        assert!(ck.join(f).is_file(), "missing {f}");
    }
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(ck.join("config.json")).unwrap()).unwrap();
    let p = &cfg["perception"];
    assert_eq!(p["architecture"]["num_keypoints"], 3);
    assert_eq!(p["summary"]["steps_done"], 4);
    assert!(p["command"].as_str().unwrap().contains("train perception"));
    assert_eq!(p["data"]["train_episodes"], 4);
    assert!(p["summary"]["last_valid_loss"]
        .as_f64()
        .unwrap()
        .is_finite());
    // The checkpoint loads as a perception model with the reference's names.
    let loaded = vcdn::model::checkpoint::load_perception(
        &vcdn::model::checkpoint::Checkpoint::Folder(ck.clone()),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert_eq!(loaded.config.num_keypoints, 3);
    assert!(weights(&ck.join("perception.safetensors")).contains_key("refiner.model.12.bias"));
    let rrd = read_rrd(&dir.path().join("train.rrd"));
    for path in [
        "/train/loss",
        "/train/valid_loss",
        "/train/sample/reconstruction",
        "/train/sample/heatmaps",
    ] {
        assert!(
            rrd.entity_paths.contains(path),
            "missing {path} in {:?}",
            rrd.entity_paths
        );
    }
}

#[test]
fn a_resumed_run_continues_where_it_stopped() {
    let dir = tempfile::tempdir().unwrap();
    tiny_data(dir.path());
    assert!(train(dir.path(), "straight", "4", &[]).status.success());
    assert!(train(dir.path(), "split", "2", &[]).status.success());
    let out = train(dir.path(), "split", "4", &["--resume"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stderr).contains("resuming"));
    let (a, b) = (
        weights(&dir.path().join("straight/perception.safetensors")),
        weights(&dir.path().join("split/perception.safetensors")),
    );
    assert_eq!(a.len(), b.len());
    let worst = a
        .iter()
        .map(|(k, v)| {
            v.iter()
                .zip(&b[k])
                .map(|(x, y)| (x - y).abs())
                .fold(0f32, f32::max)
        })
        .fold(0f32, f32::max);
    assert!(
        worst < 1e-4,
        "resumed weights differ from an uninterrupted run by {worst}"
    );
    let fresh = weights(&dir.path().join("split/perception.safetensors"));
    assert_ne!(fresh["refiner.model.12.bias"], vec![0.0; 3]);
}

#[test]
fn training_refuses_bad_starts() {
    let dir = tempfile::tempdir().unwrap();
    tiny_data(dir.path());
    assert_clean_failure(
        &train(dir.path(), "nothing", "2", &["--resume"]),
        "cannot resume",
    );
    assert!(train(dir.path(), "ck", "2", &[]).status.success());
    assert_clean_failure(
        &train(dir.path(), "ck", "2", &[]),
        "already holds a checkpoint",
    );
    std::fs::create_dir(dir.path().join("empty")).unwrap();
    let out = run_in(
        dir.path(),
        &["train", "perception", "--data", "empty", "--out", "x"],
    );
    assert_clean_failure(&out, "holds no episodes");
    assert!(!dir.path().join("x").exists());
}

#[test]
fn a_run_with_more_keypoints_starts_from_a_trained_one_on_pooled_datasets() {
    let dir = tempfile::tempdir().unwrap();
    tiny_data(dir.path());
    let three = run_in(
        dir.path(),
        &[
            "simulate",
            "--episodes",
            "3",
            "--frames",
            "8",
            "--size",
            "32",
            "--balls",
            "3",
            "--seed",
            "5",
            "--out",
            "data3",
        ],
    );
    assert!(three.status.success());
    assert!(train(dir.path(), "ck", "2", &[]).status.success());
    let wider = |out: &str, from: &str, nf: &str| {
        run_in(
            dir.path(),
            &[
                "train",
                "perception",
                "--data",
                "data",
                "--data",
                "data3",
                "--out",
                out,
                "--init-from",
                from,
                "--keypoints",
                "5",
                "--nf",
                nf,
                "--image-size",
                "16",
                "--steps",
                "2",
                "--batch",
                "2",
                "--valid-pairs",
                "2",
                "--revive-dead",
            ],
        )
    };
    let out = wider("ck5", "ck", "2");
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("ck5/config.json")).unwrap())
            .unwrap();
    let record = &config["perception"];
    assert_eq!(record["architecture"]["num_keypoints"], 5);
    assert_eq!(record["init_from"]["keypoints"], 3);
    // The fingerprint is that of the source's weights file as it was read.
    let source = std::fs::read(dir.path().join("ck/perception.safetensors")).unwrap();
    let expected = vcdn::model::checkpoint::fnv1a(&source, vcdn::model::checkpoint::FNV_OFFSET);
    assert_eq!(
        record["init_from"]["fingerprint"],
        format!("{expected:016x}")
    );
    assert_eq!(record["data"]["datasets"].as_array().map(Vec::len), Some(2));
    let w = weights(&dir.path().join("ck5/perception.safetensors"));
    assert_eq!(w["keypoint_predictor.model.15.bias"].len(), 5);
    // Another width does not fit, nor does a start for a resumed run; nothing is written.
    assert_clean_failure(&wider("bad", "ck", "4"), "has shape");
    assert!(!dir.path().join("bad").exists());
    assert_clean_failure(&wider("bad", "missing", "2"), "missing");
    let resumed = train(dir.path(), "ck", "4", &["--resume", "--init-from", "ck"]);
    assert_clean_failure(&resumed, "--init-from");
}

#[test]
fn keypoints_are_written_as_json_and_recorded() {
    let dir = tempfile::tempdir().unwrap();
    tiny_data(dir.path());
    assert!(train(dir.path(), "ck", "2", &[]).status.success());
    let out = run_in(
        dir.path(),
        &[
            "keypoints",
            "--checkpoint",
            "ck",
            "--video",
            "data/0",
            "--json",
            "kp.json",
            "--save",
            "kp.rrd",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("kp.json")).unwrap()).unwrap();
    let frames = json["keypoints"].as_array().unwrap();
    assert_eq!(frames.len(), 8);
    assert_eq!(frames[0].as_array().unwrap().len(), 3);
    let kp = &frames[3][1];
    let (x, px) = (kp["x"].as_f64().unwrap(), kp["x_px"].as_f64().unwrap());
    assert!((-1.0..=1.0).contains(&x) && (0.0..=32.0).contains(&px));
    let rrd = read_rrd(&dir.path().join("kp.rrd"));
    for path in [
        "/world/frame",
        "/world/frame/keypoints",
        "/world/frame/keypoint_trails",
        "/world/heatmaps",
        "/reconstruction",
    ] {
        assert!(
            rrd.entity_paths.contains(path),
            "missing {path} in {:?}",
            rrd.entity_paths
        );
    }
}

#[test]
fn reference_checkpoints_run_on_reference_videos() {
    let Some(reference) = common::reference_dir("keypoints on reference videos") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let golden: serde_json::Value = serde_json::from_slice(
        &std::fs::read(reference.join("ball/golden_keypoints.json")).unwrap(),
    )
    .unwrap();
    for (env, ext) in [("ball", "png"), ("cloth", "jpg")] {
        // A short clip of the reference video: its first 3 frames.
        let clip = dir.path().join(format!("{env}_clip"));
        std::fs::create_dir(&clip).unwrap();
        for t in 0..3 {
            std::fs::copy(
                reference.join(format!("{env}/demo/0/fig_{t}.{ext}")),
                clip.join(format!("fig_{t}.{ext}")),
            )
            .unwrap();
        }
        let ck = reference.join(format!("{env}/perception.safetensors"));
        let json = format!("{env}.json");
        let out = run_in(
            dir.path(),
            &[
                "keypoints",
                "--checkpoint",
                ck.to_str().unwrap(),
                "--video",
                clip.to_str().unwrap(),
                "--json",
                &json,
            ],
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let ours: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.path().join(&json)).unwrap()).unwrap();
        assert_eq!(ours["keypoints"].as_array().unwrap().len(), 3);
        if env == "ball" {
            for t in 0..3 {
                for k in 0..5 {
                    let g = golden["episode0"][t][k].as_array().unwrap();
                    let o = &ours["keypoints"][t][k];
                    assert!((o["x"].as_f64().unwrap() - g[0].as_f64().unwrap()).abs() < 0.02);
                    assert!((o["y"].as_f64().unwrap() - g[1].as_f64().unwrap()).abs() < 0.02);
                }
            }
        }
    }
}

#[test]
fn bad_checkpoints_and_videos_fail_with_one_line() {
    let Some(reference) = common::reference_dir("bad checkpoints") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    tiny_data(dir.path());
    let good = reference.join("ball/perception.safetensors");
    let (tensors, meta) = vcdn::model::checkpoint::read_safetensors(&good).unwrap();
    let write = |name: &str, tensors: &HashMap<String, candle_core::Tensor>| {
        let mut sorted: Vec<_> = tensors.iter().collect();
        sorted.sort_by(|a, b| a.0.cmp(b.0));
        std::fs::write(
            dir.path().join(name),
            safetensors::serialize(sorted, Some(meta.clone())).unwrap(),
        )
        .unwrap();
    };
    let mut missing = tensors.clone();
    missing.remove("refiner.model.9.weight");
    write("missing.safetensors", &missing);
    let mut wrong = tensors.clone();
    wrong.insert(
        "refiner.model.9.weight".into(),
        candle_core::Tensor::zeros(
            (16, 32, 3, 3),
            candle_core::DType::F32,
            &candle_core::Device::Cpu,
        )
        .unwrap(),
    );
    write("wrong.safetensors", &wrong);
    let bytes = std::fs::read(&good).unwrap();
    std::fs::write(
        dir.path().join("truncated.safetensors"),
        &bytes[..bytes.len() / 2],
    )
    .unwrap();
    std::fs::write(dir.path().join("text.safetensors"), b"hello").unwrap();
    std::fs::create_dir(dir.path().join("contradicting")).unwrap();
    std::fs::copy(
        &good,
        dir.path().join("contradicting/perception.safetensors"),
    )
    .unwrap();
    std::fs::write(
        dir.path().join("contradicting/config.json"),
        br#"{"perception": {"architecture": {"num_keypoints": 7, "nf": 16, "inv_std": 10.0, "image_size": 64}}}"#,
    )
    .unwrap();
    for (ck, needle) in [
        ("missing.safetensors", "refiner.model.9.weight"),
        ("wrong.safetensors", "refiner.model.9.weight"),
        ("wrong.safetensors", "[16, 32, 5, 5]"),
        ("wrong.safetensors", "[16, 32, 3, 3]"),
        ("truncated.safetensors", "not a readable safetensors"),
        ("text.safetensors", "not a readable safetensors"),
        ("contradicting", "config says 7 keypoints"),
        ("nowhere", "no such checkpoint"),
    ] {
        let out = run_in(
            dir.path(),
            &[
                "keypoints",
                "--checkpoint",
                ck,
                "--video",
                "data/0",
                "--json",
                "kp.json",
            ],
        );
        assert_clean_failure(&out, needle);
        assert!(!dir.path().join("kp.json").exists());
    }
    std::fs::write(dir.path().join("data/0/fig_3.png"), b"broken").unwrap();
    let out = run_in(
        dir.path(),
        &[
            "keypoints",
            "--checkpoint",
            good.to_str().unwrap(),
            "--video",
            "data/0",
            "--json",
            "kp.json",
        ],
    );
    assert_clean_failure(&out, "fig_3.png");
    assert!(!dir.path().join("kp.json").exists());
}

#[test]
fn eval_reports_keypoint_error_and_records_it_in_the_checkpoint() {
    let dir = tempfile::tempdir().unwrap();
    // Three balls for the three keypoints of the tiny model.
    let out = run_in(
        dir.path(),
        &[
            "simulate",
            "--episodes",
            "4",
            "--frames",
            "8",
            "--size",
            "32",
            "--balls",
            "3",
            "--out",
            "data",
        ],
    );
    assert!(out.status.success());
    assert!(train(dir.path(), "ck", "2", &[]).status.success());
    let out = run_in(
        dir.path(),
        &[
            "eval",
            "--checkpoint",
            "ck",
            "--data",
            "data",
            "--json",
            "eval.json",
            "--record-as",
            "tiny",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(String::from_utf8_lossy(&out.stdout).contains("keypoint MSE"));
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("eval.json")).unwrap()).unwrap();
    assert_eq!(report["episodes"].as_array().unwrap().len(), 4);
    assert!(report["mean_mse"].as_f64().unwrap() > 0.0);
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("ck/config.json")).unwrap()).unwrap();
    assert_eq!(cfg["perception"]["metrics"]["tiny"]["episodes"], 4);
    // Training on keeps the recorded metrics.
    assert!(train(dir.path(), "ck", "3", &["--resume"]).status.success());
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("ck/config.json")).unwrap()).unwrap();
    assert_eq!(cfg["perception"]["metrics"]["tiny"]["episodes"], 4);
    // Three keypoints cannot cover five balls.
    let out = run_in(
        dir.path(),
        &[
            "simulate",
            "--episodes",
            "1",
            "--frames",
            "4",
            "--size",
            "32",
            "--out",
            "five",
        ],
    );
    assert!(out.status.success());
    let out = run_in(
        dir.path(),
        &["eval", "--checkpoint", "ck", "--data", "five"],
    );
    assert_clean_failure(&out, "3 keypoints cannot be matched to 5 balls");
}

#[test]
fn the_reference_checkpoint_scores_as_published_on_its_demos() {
    let Some(reference) = common::reference_dir("reference keypoint accuracy") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    let ck = reference.join("ball/perception.safetensors");
    let data = reference.join("ball/demo");
    let out = run_in(
        dir.path(),
        &[
            "eval",
            "--checkpoint",
            ck.to_str().unwrap(),
            "--data",
            data.to_str().unwrap(),
            "--frames",
            "40",
            "--json",
            "e.json",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("e.json")).unwrap()).unwrap();
    let mse = report["mean_mse"].as_f64().unwrap();
    assert!(
        (0.001..0.006).contains(&mse),
        "reference checkpoint keypoint MSE {mse}"
    );
}

#[test]
fn identity_terms_train_and_are_kept_on_record() {
    let dir = tempfile::tempdir().unwrap();
    tiny_data(dir.path());
    let out = train(
        dir.path(),
        "ck",
        "4",
        &["--consistency", "1", "--appearance", "0.5", "--revive-dead"],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let config: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(dir.path().join("ck/config.json")).unwrap())
            .unwrap();
    let training = &config["perception"]["training"];
    assert_eq!(training["consistency"], 1.0);
    assert_eq!(training["appearance"], 0.5);
    assert_eq!(training["revive_dead"], true);
    let loaded = vcdn::model::checkpoint::load_perception(
        &vcdn::model::checkpoint::Checkpoint::Folder(dir.path().join("ck")),
        &candle_core::Device::Cpu,
    )
    .unwrap();
    assert_eq!(loaded.config.num_keypoints, 3);
    // The consistency term pairs batch items, so an odd batch is refused up front.
    let mut args = vec![
        "train",
        "perception",
        "--data",
        "data",
        "--out",
        "odd",
        "--steps",
        "2",
        "--batch",
        "3",
        "--nf",
        "2",
        "--image-size",
        "16",
        "--keypoints",
        "3",
        "--consistency",
        "1",
    ];
    let out = run_in(dir.path(), &args);
    assert_clean_failure(&out, "batch must be even");
    assert!(!dir.path().join("odd/perception.safetensors").exists());
    args.truncate(args.len() - 2);
    args.push("--consistency=-1");
    assert_clean_failure(&run_in(dir.path(), &args), "out of range");
}

#[test]
fn the_codec_augmentation_adds_a_degraded_copy_of_every_training_episode() {
    let dir = tempfile::tempdir().unwrap();
    tiny_data(dir.path());
    let out = train(dir.path(), "plain", "2", &[]);
    assert!(out.status.success());
    let plain = String::from_utf8_lossy(&out.stderr).into_owned();
    let out = train(dir.path(), "codec", "2", &["--augment-codec"]);
    let codec = String::from_utf8_lossy(&out.stderr).into_owned();
    assert!(out.status.success(), "{codec}");
    // 3 training episodes of 8 frames (one of four held out), twice with the augmentation;
    // validation stays clean.
    assert!(
        plain.contains("24 training frames, 8 validation frames"),
        "{plain}"
    );
    assert!(
        codec.contains("48 training frames, 8 validation frames"),
        "{codec}"
    );
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("codec/config.json")).unwrap())
            .unwrap();
    assert_eq!(config["perception"]["training"]["augment_codec"], true);
    // Switched on when resuming a run trained without it, and recorded as a change.
    let out = train(dir.path(), "plain", "3", &["--resume", "--augment-codec"]);
    assert!(out.status.success());
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.path().join("plain/config.json")).unwrap())
            .unwrap();
    let perception = &config["perception"];
    assert_eq!(perception["training"]["augment_codec"], true);
    assert_eq!(
        perception["resume_commands"][0]["changed"]["augment_codec"],
        serde_json::json!([false, true])
    );
}

/// Mean keypoint MSE of `vcdn eval --perception-only` (the shipped perception) on `data`.
fn shipped_keypoint_mse(dir: &Path, data: &str) -> f64 {
    let out = run_in(
        dir,
        &[
            "eval",
            "--data",
            data,
            "--perception-only",
            "--json",
            "kp.json",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let report: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("kp.json")).unwrap()).unwrap();
    assert_eq!(report["episodes"].as_array().unwrap().len(), 2);
    report["mean_mse"].as_f64().unwrap()
}

#[test]
fn eval_reads_episodes_stored_as_video_files() {
    let dir = tempfile::tempdir().unwrap();
    let out = run_in(
        dir.path(),
        &[
            "simulate",
            "--episodes",
            "2",
            "--frames",
            "12",
            "--size",
            "110",
            "--out",
            "data",
        ],
    );
    assert!(out.status.success());
    let png = shipped_keypoint_mse(dir.path(), "data");
    // The same episodes with their frames as one animated GIF each (N.gif beside N.json).
    let gif_data = dir.path().join("gif");
    std::fs::create_dir(&gif_data).unwrap();
    for n in 0..2 {
        std::fs::copy(
            dir.path().join(format!("data/{n}.json")),
            gif_data.join(format!("{n}.json")),
        )
        .unwrap();
        let frames = vcdn::data::video::Video::open(&dir.path().join(format!("data/{n}")))
            .unwrap()
            .frames;
        let file = std::fs::File::create(gif_data.join(format!("{n}.gif"))).unwrap();
        let mut encoder = image::codecs::gif::GifEncoder::new_with_speed(file, 10);
        encoder
            .encode_frames(
                frames
                    .into_iter()
                    .map(|f| image::Frame::new(image::DynamicImage::ImageRgb8(f).to_rgba8())),
            )
            .unwrap();
    }
    let gif = shipped_keypoint_mse(dir.path(), "gif");
    // A palette of 256 colours moves the keypoints a little, not onto other balls.
    assert!(gif < 3.0 * png + 1e-3, "GIF {gif}, PNG {png}");
    let has_ffmpeg = std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok();
    if !has_ffmpeg {
        eprintln!("NOTICE: ffmpeg is not installed; MP4 episodes not checked");
        return;
    }
    // H.264 at ffmpeg's defaults (4:2:0), as examples/compress_dataset.sh writes them.
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("examples/compress_dataset.sh");
    let status = std::process::Command::new("bash")
        .arg(script)
        .args(["data", "mp4"])
        .current_dir(dir.path())
        .status()
        .unwrap();
    assert!(status.success());
    assert!(dir.path().join("mp4/0.mp4").is_file() && !dir.path().join("mp4/0").exists());
    let mp4 = shipped_keypoint_mse(dir.path(), "mp4");
    assert!(mp4 < 3.0 * png + 1e-3, "MP4 {mp4}, PNG {png}");
}
