//! `vcdn calibrate --subpixel`: keypoints moved to their balls' colour centroids and mapped
//! into the dynamics' coordinates, fitted on episodes with ground truth, written into the
//! checkpoint and used by every command that detects.

mod common;

use std::path::Path;

use common::{assert_clean_failure, ok, run_in};

fn json(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// Mean squared distance (both coordinates) of `vcdn keypoints --json` output `kp` to the
/// balls of ground-truth episode `truth`, each ball against its nearest keypoint.
fn keypoint_mse(kp: &serde_json::Value, truth: &serde_json::Value) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    for (frame, balls) in kp["keypoints"]
        .as_array()
        .unwrap()
        .iter()
        .zip(truth["states"].as_array().unwrap())
    {
        for ball in balls.as_array().unwrap() {
            let (x, y) = (
                ball[0].as_f64().unwrap() / 80.0,
                -ball[1].as_f64().unwrap() / 80.0,
            );
            sum += frame
                .as_array()
                .unwrap()
                .iter()
                .map(|p| {
                    (p["x"].as_f64().unwrap() - x).powi(2) + (p["y"].as_f64().unwrap() - y).powi(2)
                })
                .fold(f64::INFINITY, f64::min);
            n += 1;
        }
    }
    sum / n as f64 / 2.0
}

#[test]
fn calibrate_fits_subpixel_keypoints_that_every_command_uses() {
    let Some(reference) = common::reference_dir("the sub-pixel calibration test") else {
        return;
    };
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    // Five balls at the reference's frame size, and a tiny dynamics trained on their
    // positions; the perception is the reference's released Ball checkpoint.
    ok(&run_in(
        dir,
        &[
            "simulate",
            "--episodes",
            "4",
            "--frames",
            "40",
            "--out",
            "data",
        ],
    ));
    let mut train = vec![
        "train",
        "dynamics",
        "--data",
        "data",
        "--out",
        "ckpt",
        "--keypoints",
        "ground-truth",
        "--steps",
        "2",
        "--valid-every",
        "0",
        "--checkpoint-every",
        "0",
    ];
    train.extend(common::TINY_DYNAMICS);
    ok(&run_in(dir, &train));
    let released = reference.join("ball/perception.safetensors");
    std::fs::copy(&released, dir.join("ckpt/perception.safetensors")).unwrap();
    let detect = |ckpt: &str, out: &str| {
        ok(&run_in(
            dir,
            &[
                "keypoints",
                "--checkpoint",
                ckpt,
                "--video",
                "data/0",
                "--json",
                out,
            ],
        ));
        json(&dir.join(out))
    };
    let truth = json(&dir.join("data/0.json"));
    let before = keypoint_mse(&detect("ckpt", "before.json"), &truth);

    let calibrate = |extra: &[&str]| {
        let mut args = vec![
            "calibrate",
            "--checkpoint",
            "ckpt",
            "--data",
            "data",
            "--observed",
            "20",
            "--rounds",
            "1",
        ];
        args.extend_from_slice(extra);
        run_in(dir, &args)
    };
    let out = ok(&calibrate(&["--subpixel", "fit"]));
    assert!(out.contains("sub-pixel refinement fitted on"), "{out}");
    let c = json(&dir.join("ckpt/config.json"));
    let s = &c["perception"]["subpixel"];
    // The image map is the renderer's camera (col = 0.706 x + 53.5 at 110 pixels, keypoints
    // x / 80): 0.9738 and 0.0177 on both axes.
    for axis in 0..2 {
        let scale = s["image_to_keypoint"]["scale"][axis].as_f64().unwrap();
        let offset = s["image_to_keypoint"]["offset"][axis].as_f64().unwrap();
        assert!((scale - 0.9738).abs() < 0.005, "{s}");
        assert!((offset - 0.0177).abs() < 0.005, "{s}");
    }
    // Each keypoint follows its ball's colour over the video where its heatmap fails.
    assert_eq!(s["colour_tracking"].as_f64(), Some(20.0), "{s}");
    // The temporal fit stays off unless a checkpoint sets it (it cost the graphs accuracy).
    assert!(s.get("temporal_fit").is_none(), "{s}");
    let record = &c["perception"]["subpixel_calibration"];
    assert!(
        record["rmse_refined"].as_f64().unwrap() < 0.5 * record["rmse_detected"].as_f64().unwrap(),
        "{record}"
    );
    assert!(record["command"]
        .as_str()
        .unwrap()
        .contains("--subpixel fit"));
    // Detection now refines: far closer to the balls than the released detector alone.
    let after = keypoint_mse(&detect("ckpt", "after.json"), &truth);
    let bare = keypoint_mse(&detect(released.to_str().unwrap(), "bare.json"), &truth);
    assert!((before - bare).abs() < 1e-9, "{before} vs {bare}");
    assert!(after < 0.2 * before, "MSE {after} refined against {before}");
    // The file's pixel positions put them on the balls as drawn (0 at the frame's left or
    // top edge: col + 0.5 = 0.706 x + 54 at 110 pixels).
    let refined = json(&dir.join("after.json"));
    let frame = &refined["keypoints"][10];
    assert!(
        frame
            .as_array()
            .unwrap()
            .iter()
            .all(|p| p["recovered"].is_boolean()),
        "{frame}"
    );
    for ball in truth["states"][10].as_array().unwrap() {
        let (cx, cy) = (
            0.706 * ball[0].as_f64().unwrap() + 54.0,
            -0.706 * ball[1].as_f64().unwrap() + 54.0,
        );
        let off = frame
            .as_array()
            .unwrap()
            .iter()
            .map(|p| (p["x_px"].as_f64().unwrap() - cx).hypot(p["y_px"].as_f64().unwrap() - cy))
            .fold(f64::INFINITY, f64::min);
        assert!(
            off < 0.5,
            "a ball at ({cx}, {cy}) px has its nearest keypoint {off} px away"
        );
    }
    // A later calibration keeps it; `off` removes it and detection is the detector's again.
    ok(&calibrate(&[]));
    assert_eq!(
        json(&dir.join("ckpt/config.json"))["perception"]["subpixel"],
        *s
    );
    // Fitting again fits the maps and keeps the perception's own refinement settings.
    let mut c = json(&dir.join("ckpt/config.json"));
    c["perception"]["subpixel"]["colour_dead_zone"] = serde_json::json!(15.0);
    c["perception"]["subpixel"]["steady_colour"] = serde_json::json!(true);
    std::fs::write(
        dir.join("ckpt/config.json"),
        serde_json::to_string_pretty(&c).unwrap(),
    )
    .unwrap();
    ok(&calibrate(&["--subpixel", "fit"]));
    let refitted = &json(&dir.join("ckpt/config.json"))["perception"]["subpixel"];
    assert_eq!(
        refitted["colour_dead_zone"].as_f64(),
        Some(15.0),
        "{refitted}"
    );
    assert_eq!(
        refitted["steady_colour"].as_bool(),
        Some(true),
        "{refitted}"
    );
    ok(&calibrate(&["--subpixel", "off"]));
    let c = json(&dir.join("ckpt/config.json"));
    assert!(c["perception"].get("subpixel").is_none(), "{c}");
    assert!(c["perception"].get("subpixel_calibration").is_none(), "{c}");
    let again = keypoint_mse(&detect("ckpt", "off.json"), &truth);
    assert!((again - before).abs() < 1e-9);

    // Bad input: another perception, true keypoints; a section that cannot work.
    let unchanged = std::fs::read(dir.join("ckpt/config.json")).unwrap();
    assert_clean_failure(
        &calibrate(&["--subpixel", "fit", "--keypoints", "ground-truth"]),
        "--subpixel",
    );
    assert_clean_failure(
        &calibrate(&[
            "--subpixel",
            "fit",
            "--perception",
            released.to_str().unwrap(),
        ]),
        "--subpixel",
    );
    assert_eq!(
        unchanged,
        std::fs::read(dir.join("ckpt/config.json")).unwrap()
    );
    let mut broken = json(&dir.join("ckpt/config.json"));
    let mut bad = s.clone();
    bad["radius"] = serde_json::json!(-1.0);
    broken["perception"]["subpixel"] = bad;
    std::fs::write(
        dir.join("ckpt/config.json"),
        serde_json::to_vec_pretty(&broken).unwrap(),
    )
    .unwrap();
    assert_clean_failure(
        &run_in(
            dir,
            &["keypoints", "--checkpoint", "ckpt", "--video", "data/0"],
        ),
        "sub-pixel",
    );
}
