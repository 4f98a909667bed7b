//! Stale or ignored state: resumed runs keep their recorded options (and refuse conflicting
//! ones), caches are keyed by content, scripts stop at the first failing command.

mod common;

use std::path::Path;

use common::{assert_clean_failure, ok, run_in, tiny_inspection_checkpoint};

fn config(path: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(path).unwrap()).unwrap()
}

/// The latest entry of a section's `resume_commands`.
fn last_resume(cfg: &serde_json::Value, section: &str) -> serde_json::Value {
    cfg[section]["resume_commands"]
        .as_array()
        .unwrap()
        .last()
        .unwrap()
        .clone()
}

fn train_perception(dir: &Path, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        "perception",
        "--data",
        "data",
        "--out",
        "kp",
        "--batch",
        "2",
        "--nf",
        "2",
        "--image-size",
        "16",
        "--keypoints",
        "3",
        "--valid-every",
        "0",
        "--checkpoint-every",
        "0",
        "--valid-pairs",
        "2",
    ];
    args.extend_from_slice(extra);
    run_in(dir, &args)
}

#[test]
fn a_resume_keeps_its_options_and_refuses_conflicting_ones() {
    let tmp = tiny_inspection_checkpoint();
    let dir = tmp.path();
    ok(&train_perception(dir, &["--steps", "4", "--lr", "0.002"]));
    // Options left out are the run's own; the planned total survives.
    ok(&run_in(
        dir,
        &[
            "train",
            "perception",
            "--data",
            "data",
            "--out",
            "kp",
            "--resume",
            "--steps",
            "6",
        ],
    ));
    let cfg = config(&dir.join("kp/config.json"));
    let training = &cfg["perception"]["training"];
    assert_eq!(training["batch"], 2);
    assert_eq!(training["lr"], 0.002);
    assert_eq!(training["steps"], 6);
    assert_eq!(cfg["perception"]["summary"]["steps_done"], 6);
    // A conflicting option names both values; a total at or below the current step is refused.
    let resume = |extra: &[&str]| {
        let mut args = vec![
            "train",
            "perception",
            "--data",
            "data",
            "--out",
            "kp",
            "--resume",
        ];
        args.extend_from_slice(extra);
        run_in(dir, &args)
    };
    assert_clean_failure(
        &resume(&["--batch", "4", "--steps", "8"]),
        "--batch 4 conflicts with the resumed run's 2",
    );
    assert_clean_failure(
        &resume(&["--steps", "6"]),
        "not beyond the run's current step 6",
    );
    assert_clean_failure(
        &run_in(
            dir,
            &[
                "train",
                "perception",
                "--data",
                "data",
                "--out",
                "kp",
                "--resume",
            ],
        ),
        "complete at step 6 of 6",
    );
    // A new learning rate applies and is recorded with the command.
    ok(&train_perception(
        dir,
        &["--resume", "--steps", "8", "--lr", "0.0005"],
    ));
    let cfg = config(&dir.join("kp/config.json"));
    assert_eq!(cfg["perception"]["training"]["lr"], 0.0005);
    let last = last_resume(&cfg, "perception");
    assert_eq!(last["at_step"], 6);
    assert_eq!(last["changed"]["lr"], serde_json::json!([0.002, 0.0005]));
    assert_eq!(last["changed"]["steps"], serde_json::json!([6, 8]));
    assert!(last["changed"].get("data").is_none(), "same data: {last}");
    // More data for a stage (here videos of four balls) is recorded with it.
    ok(&run_in(
        dir,
        &[
            "simulate",
            "--episodes",
            "4",
            "--frames",
            "40",
            "--balls",
            "4",
            "--size",
            "32",
            "--seed",
            "11",
            "--out",
            "data4",
        ],
    ));
    ok(&train_perception(
        dir,
        &["--resume", "--steps", "9", "--data", "data4"],
    ));
    let cfg = config(&dir.join("kp/config.json"));
    let last = last_resume(&cfg, "perception");
    let after = &last["changed"]["data"][1]["datasets"];
    assert_eq!(after.as_array().map(Vec::len), Some(2), "{last}");
    assert!(
        after[1]["root"].as_str().unwrap().ends_with("data4"),
        "{last}"
    );

    // The dynamics: the architecture is the run's; the keypoint source may change (a
    // fine-tuning stage), recorded.
    let dynamics = |extra: &[&str]| {
        let mut args = vec![
            "train", "dynamics", "--data", "data", "--out", "ckpt", "--resume",
        ];
        args.extend_from_slice(extra);
        run_in(dir, &args)
    };
    assert_clean_failure(
        &dynamics(&["--hidden", "16", "--steps", "9"]),
        "--hidden 16 conflicts",
    );
    assert_clean_failure(
        &dynamics(&["--rollout", "5", "--steps", "9"]),
        "--rollout 5 conflicts",
    );
    ok(&dynamics(&["--steps", "5"]));
    let cfg = config(&dir.join("ckpt/config.json"));
    assert_eq!(cfg["dynamics"]["training"]["rollout"], 2);
    assert_eq!(cfg["dynamics"]["summary"]["steps_done"], 5);
    ok(&dynamics(&["--keypoints", "ground-truth", "--steps", "6"]));
    let cfg = config(&dir.join("ckpt/config.json"));
    assert_eq!(cfg["dynamics"]["summary"]["steps_done"], 6);
    assert_eq!(cfg["dynamics"]["keypoints"], "ground truth");
    let last = last_resume(&cfg, "dynamics");
    assert_eq!(
        last["changed"]["keypoints"],
        serde_json::json!(["Perception", "GroundTruth"])
    );
    assert!(last["changed"].get("data").is_none(), "same data: {last}");

    // A fine-tuning stage on pooled datasets of two ball counts: the new data is recorded
    // with the stage, the first stage's stays, and the fewest node count is what the dynamics
    // needs of a perception.
    ok(&dynamics(&["--data", "data4", "--steps", "8"]));
    let cfg = config(&dir.join("ckpt/config.json"));
    let d = &cfg["dynamics"];
    assert_eq!(d["summary"]["steps_done"], 8);
    assert_eq!(d["num_keypoints"], 3);
    assert_eq!(d["node_counts"], serde_json::json!([3, 4]));
    assert!(d["data"]["root"].as_str().unwrap().ends_with("data"));
    let last = last_resume(&cfg, "dynamics");
    let [before, after] = last["changed"]["data"].as_array().unwrap().as_slice() else {
        panic!("data change not recorded as [before, after]: {last}");
    };
    assert!(before["root"].as_str().unwrap().ends_with("data"));
    let roots: Vec<&str> = after["datasets"]
        .as_array()
        .unwrap()
        .iter()
        .map(|d| d["root"].as_str().unwrap())
        .collect();
    assert_eq!(roots.len(), 2, "{after}");
    assert!(roots[1].ends_with("data4"), "{roots:?}");
    // Resumed again on the same pool: nothing changed, so no data entry; how often to
    // validate may change (a schedule, not what is learnt), recorded.
    ok(&dynamics(&[
        "--data",
        "data4",
        "--steps",
        "9",
        "--valid-every",
        "50",
    ]));
    let cfg = config(&dir.join("ckpt/config.json"));
    let last = last_resume(&cfg, "dynamics");
    assert!(last["changed"].get("data").is_none(), "{last}");
    assert_eq!(last["changed"]["valid_every"], serde_json::json!([0, 50]));
    assert_eq!(cfg["dynamics"]["training"]["valid_every"], 50);
    // A correction pass added by a stage: recorded, part of the architecture the checkpoint
    // loads with from then on, and never removed again.
    ok(&dynamics(&[
        "--data", "data4", "--steps", "10", "--passes", "1",
    ]));
    let cfg = config(&dir.join("ckpt/config.json"));
    let last = last_resume(&cfg, "dynamics");
    assert_eq!(last["changed"]["passes"], serde_json::json!([0, 1]));
    assert_eq!(cfg["dynamics"]["architecture"]["dynamics"]["passes"], 1);
    assert_eq!(cfg["dynamics"]["summary"]["steps_done"], 10);
    ok(&dynamics(&["--data", "data4", "--steps", "11"]));
    assert_clean_failure(
        &dynamics(&["--data", "data4", "--steps", "12", "--passes", "0"]),
        "cannot be removed",
    );
}

#[test]
fn overwritten_episodes_are_detected_again() {
    let tmp = tiny_inspection_checkpoint();
    let dir = tmp.path();
    let eval = |json: &str| {
        ok(&run_in(
            dir,
            &[
                "eval",
                "--checkpoint",
                "ckpt",
                "--data",
                "data",
                "--json",
                json,
            ],
        ));
        config(&dir.join(json))["report"]["keypoint_mse_mean"]
            .as_f64()
            .unwrap()
    };
    let first = eval("a.json");
    assert_eq!(
        eval("b.json"),
        first,
        "the cached detections are the detections"
    );
    // The episodes rewritten in place with another seed's (the cache beside them stays): the
    // cache must not answer for them.
    ok(&run_in(
        dir,
        &[
            "simulate",
            "--episodes",
            "6",
            "--frames",
            "40",
            "--balls",
            "3",
            "--size",
            "32",
            "--seed",
            "9",
            "--out",
            "new",
        ],
    ));
    common::copy_tree(&dir.join("new"), &dir.join("data"));
    let after = eval("c.json");
    assert_ne!(after, first);
    std::fs::remove_dir_all(dir.join("data/.vcdn-cache")).unwrap();
    assert_eq!(eval("d.json"), after, "cached and fresh detections agree");
}

#[test]
fn a_script_stops_at_its_first_failing_command() {
    let tmp = tiny_inspection_checkpoint();
    let dir = tmp.path();
    let session = |script: &str, extra: &[&str]| {
        std::fs::write(dir.join("s.txt"), script).unwrap();
        let mut args = vec![
            "session",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--observe",
            "0..20",
            "--steps",
            "3",
            "--script",
            "s.txt",
        ];
        args.extend_from_slice(extra);
        run_in(dir, &args)
    };
    let out = session("graph\nset 1-0 glue\nsave after.json\n", &[]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("1 command of the script failed"));
    assert!(
        !dir.join("after.json").exists(),
        "the script went on after the failure"
    );
    let out = session("set 1-0 glue\nfrob\nsave after.json\n", &["--keep-going"]);
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("2 commands of the script failed"));
    assert!(dir.join("after.json").exists());
    ok(&session("graph\nset 1-0 rod\nreroll\nquit\n", &[]));
}
