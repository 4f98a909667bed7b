//! `vcdn simulate --env cloth` end to end: the dataset layout, the episode JSON, determinism,
//! frame sizes, garment choice, and a perception model training and running on the frames.

mod common;

use common::{assert_clean_failure, ok, run_in, tree_bytes};

fn simulate(dir: &std::path::Path, out: &str, extra: &[&str]) {
    let mut args = vec![
        "simulate",
        "--env",
        "cloth",
        "--episodes",
        "2",
        "--frames",
        "30",
        "--out",
        out,
    ];
    args.extend(extra);
    ok(&run_in(dir, &args));
}

#[test]
fn cloth_datasets_have_the_reference_layout_and_are_reproducible() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    simulate(dir, "a", &["--seed", "4"]);
    simulate(dir, "b", &["--seed", "4", "--threads", "1"]);
    simulate(dir, "c", &["--seed", "5"]);
    let (a, b, c) = (
        tree_bytes(&dir.join("a")),
        tree_bytes(&dir.join("b")),
        tree_bytes(&dir.join("c")),
    );
    assert_eq!(
        a, b,
        "the same seed gives the same bytes, whatever the threads"
    );
    assert_ne!(a, c);
    for e in 0..2 {
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join(format!("a/{e}.json"))).unwrap())
                .unwrap();
        assert_eq!(json["env"], "cloth");
        let particles = json["rest"].as_array().unwrap().len();
        assert!(particles > 50);
        let positions = json["positions"].as_array().unwrap();
        assert_eq!(positions.len(), 30);
        assert_eq!(positions[29].as_array().unwrap().len(), particles);
        assert_eq!(json["actions"].as_array().unwrap().len(), 30);
        assert_eq!(json["control_points"].as_array().unwrap().len(), 8);
        let kind = json["garment"]["kind"].as_str().unwrap();
        assert!(["shirt", "pants", "towel"].contains(&kind), "{kind}");
        for k in ["structural", "shear", "bending"] {
            assert!(json["stiffness"][k].as_f64().unwrap() > 0.0);
        }
        for t in [0, 29] {
            let img = image::open(dir.join(format!("a/{e}/fig_{t}.png"))).unwrap();
            assert_eq!((img.width(), img.height()), (64, 64));
        }
        assert!(!dir.join(format!("a/{e}/fig_30.png")).exists());
    }
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("a/manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["env"], "cloth");
    assert_eq!(manifest["num_frames_total"], 60);

    // Larger frames and a chosen garment.
    simulate(dir, "towels", &["--size", "160", "--garments", "towel"]);
    for e in 0..2 {
        let json: serde_json::Value =
            serde_json::from_slice(&std::fs::read(dir.join(format!("towels/{e}.json"))).unwrap())
                .unwrap();
        assert_eq!(json["garment"]["kind"], "towel");
        let img = image::open(dir.join(format!("towels/{e}/fig_0.png"))).unwrap();
        assert_eq!(img.width(), 160);
    }

    // Bad options fail with one line and leave nothing behind.
    let out = run_in(
        dir,
        &[
            "simulate", "--env", "cloth", "--frames", "0", "--out", "bad",
        ],
    );
    assert_clean_failure(&out, "0 is not in 1..=100000");
    assert!(!dir.join("bad").exists());
    let out = run_in(
        dir,
        &[
            "simulate", "--env", "cloth", "--out", "bad", "--save", "x.rrd",
        ],
    );
    assert_clean_failure(&out, "multi-body");
}

#[test]
fn perception_trains_and_detects_keypoints_on_cloth_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    ok(&run_in(
        dir,
        &[
            "simulate",
            "--env",
            "cloth",
            "--episodes",
            "4",
            "--frames",
            "30",
            "--out",
            "data",
        ],
    ));
    ok(&run_in(
        dir,
        &[
            "train",
            "perception",
            "--data",
            "data",
            "--out",
            "ckpt",
            "--steps",
            "40",
            "--batch",
            "2",
            "--nf",
            "2",
            "--image-size",
            "16",
            "--keypoints",
            "10",
            "--valid-every",
            "0",
            "--checkpoint-every",
            "0",
            "--valid-pairs",
            "2",
        ],
    ));
    ok(&run_in(
        dir,
        &[
            "keypoints",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--json",
            "kp.json",
        ],
    ));
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("kp.json")).unwrap()).unwrap();
    assert_eq!(json["num_keypoints"], 10);
    assert_eq!(json["keypoints"].as_array().unwrap().len(), 30);

    // Inference + dynamics with two edge types on the detected keypoints (actions: the drag
    // on the keypoint nearest the grip), the baseline, and the ground-truth ablation.
    for extra in [
        &["--prior", "0.85,0.15"][..],
        &["--prior", "0.85,0.15", "--variant", "baseline"][..],
    ] {
        let mut args = vec![
            "train",
            "dynamics",
            "--data",
            "data",
            "--out",
            "ckpt",
            "--steps",
            "3",
            "--batch",
            "2",
            "--hidden",
            "8",
            "--rollout",
            "2",
            "--valid-every",
            "0",
            "--checkpoint-every",
            "0",
        ];
        args.extend(extra);
        ok(&run_in(dir, &args));
    }
    let config: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("ckpt/config.json")).unwrap()).unwrap();
    assert_eq!(
        config["dynamics"]["architecture"]["prior"]
            .as_array()
            .unwrap()
            .len(),
        2
    );
    assert_eq!(
        config["dynamics"]["architecture"]["inference"]["edge_types"],
        2
    );
    ok(&run_in(
        dir,
        &[
            "train",
            "dynamics",
            "--data",
            "data",
            "--out",
            "gt",
            "--keypoints",
            "ground-truth",
            "--prior",
            "0.85,0.15",
            "--steps",
            "2",
            "--batch",
            "2",
            "--hidden",
            "8",
            "--rollout",
            "2",
            "--valid-every",
            "0",
            "--checkpoint-every",
            "0",
        ],
    ));
    let gt: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("gt/config.json")).unwrap()).unwrap();
    assert_eq!(gt["dynamics"]["num_keypoints"], 10);
    // The whole pipeline runs on a cloth video: graph, rollout, figure.
    let out = ok(&run_in(
        dir,
        &["infer", "--checkpoint", "ckpt", "--video", "data/0"],
    ));
    assert!(out.contains("| 9-8 |") || out.contains("| 8-9 |"), "{out}");
    ok(&run_in(
        dir,
        &[
            "rollout",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--observe",
            "0..20",
            "--steps",
            "5",
            "--baseline",
            "--json",
            "r.json",
        ],
    ));
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("r.json")).unwrap()).unwrap();
    assert_eq!(r["branches"].as_array().unwrap().len(), 2);
    ok(&run_in(
        dir,
        &[
            "figure",
            "dynamics",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--observe",
            "0..20",
            "--steps",
            "5",
            "--out",
            "cloth.png",
            "--scale",
            "1",
        ],
    ));
    assert!(image::open(dir.join("cloth.png")).is_ok());
    let cf = ok(&run_in(
        dir,
        &[
            "counterfactual",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--observe",
            "0..20",
            "--steps",
            "5",
            "--edit",
            "1-0=none",
            "--json",
            "cf.json",
        ],
    ));
    assert!(cf.contains("edited graph"), "{cf}");
    std::fs::write(
        dir.join("script.txt"),
        "graph\nset 1-0 none\nreroll 4\nfigure s.png\nsave s.json\nquit\n",
    )
    .unwrap();
    ok(&run_in(
        dir,
        &[
            "session",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--observe",
            "0..20",
            "--steps",
            "5",
            "--script",
            "script.txt",
        ],
    ));
    assert!(image::open(dir.join("s.png")).is_ok());
    let session: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("s.json")).unwrap()).unwrap();
    assert!(session.to_string().contains("branch_1"), "{session}");
    // Bad prior: one line.
    assert_clean_failure(
        &run_in(
            dir,
            &[
                "train",
                "dynamics",
                "--data",
                "data",
                "--out",
                "bad",
                "--keypoints",
                "ground-truth",
                "--prior",
                "0.5,0.6",
            ],
        ),
        "sum to 1",
    );
}

#[test]
fn the_shipped_cloth_checkpoint_runs_on_a_fresh_episode() {
    let ckpt = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("checkpoints/cloth");
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    ok(&run_in(
        dir,
        &[
            "simulate",
            "--env",
            "cloth",
            "--episodes",
            "1",
            "--frames",
            "130",
            "--seed",
            "99",
            "--out",
            "data",
        ],
    ));
    let ckpt = ckpt.to_str().unwrap();
    ok(&run_in(
        dir,
        &[
            "rollout",
            "--checkpoint",
            ckpt,
            "--video",
            "data/0",
            "--steps",
            "20",
            "--baseline",
            "--json",
            "r.json",
            "--save",
            "r.rrd",
        ],
    ));
    let r: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("r.json")).unwrap()).unwrap();
    for b in r["branches"].as_array().unwrap() {
        let errors = b["errors"].as_array().unwrap();
        assert_eq!(errors.len(), 20);
        assert!(errors.iter().all(|e| e.as_f64().unwrap().is_finite()));
    }
    assert_eq!(r["inferred_graph"].as_array().unwrap().len(), 45);
    assert!(dir.join("r.rrd").exists());
    // A fresh simulated cloth episode straight from the command line.
    ok(&run_in(
        dir,
        &[
            "figure",
            "dynamics",
            "--checkpoint",
            ckpt,
            "--simulate",
            "--env",
            "cloth",
            "--sim-frames",
            "130",
            "--size",
            "64",
            "--steps",
            "10",
            "--out",
            "sim.png",
            "--scale",
            "1",
        ],
    ));
    assert!(image::open(dir.join("sim.png")).is_ok());
}
