//! `vcdn rollout` and `vcdn counterfactual` end to end, with tiny models on short simulated
//! episodes: recordings hold the documented entities, no-op edits reproduce the factual
//! rollout, bad edits fail with one line, failed commands leave no recording behind.

mod common;

use std::path::Path;

use common::{assert_clean_failure, ok, read_rrd, run_in, tiny_inspection_checkpoint as setup};

const SIM: [&str; 12] = [
    "--checkpoint",
    "ckpt",
    "--simulate",
    "--balls",
    "3",
    "--sim-frames",
    "40",
    "--size",
    "32",
    "--observe",
    "0..20",
    "--steps",
];

fn json(dir: &Path, name: &str) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join(name)).unwrap()).unwrap()
}

#[test]
fn rollout_records_graphs_trajectories_errors_and_phases() {
    let tmp = setup();
    let dir = tmp.path();
    let mut args = vec!["rollout"];
    args.extend_from_slice(&SIM);
    args.extend_from_slice(&["6", "--baseline", "--save", "r.rrd", "--json", "r.json"]);
    let out = ok(&run_in(dir, &args));
    assert!(
        out.contains("| 1-0 |") && out.contains("| step | factual | baseline |"),
        "{out}"
    );
    let j = json(dir, "r.json");
    assert_eq!(j["observed"], serde_json::json!([0, 20]));
    let branches = j["branches"].as_array().unwrap();
    assert_eq!(branches.len(), 2);
    for b in branches {
        assert_eq!(b["errors"].as_array().unwrap().len(), 6, "{}", b["name"]);
        assert_eq!(b["rollout"]["means"].as_array().unwrap().len(), 6);
        assert_eq!(b["first_frame"], 22);
    }
    assert_eq!(j["inferred_graph"].as_array().unwrap().len(), 3);
    assert_eq!(j["true_graph"].as_array().unwrap().len(), 3);
    let rrd = read_rrd(&dir.join("r.rrd"));
    for path in [
        "/world/frame",
        "/world/frame/keypoints",
        "/graph/inferred",
        "/graph/true",
        "/world/rollout/factual/predicted",
        "/world/rollout/factual/predicted/now",
        "/world/rollout/factual/uncertainty",
        "/world/rollout/factual/truth",
        "/world/rollout/baseline/predicted",
        "/plots/error/factual",
        "/plots/keypoint_error/factual/kp_0",
        "/plots/edge_probability/1-0/spring",
        "/info/phase",
    ] {
        assert!(
            rrd.entity_paths.contains(path),
            "{path} missing: {:?}",
            rrd.entity_paths
        );
    }
    assert!(rrd.has_blueprint);
    assert!(rrd.timelines.contains("frame"));
}

#[test]
fn counterfactuals_reroll_from_the_same_history_and_resimulate_the_truth() {
    let tmp = setup();
    let dir = tmp.path();
    // Read the inferred relation of 1-0, then "edit" it to itself: nothing may change.
    let mut args = vec!["rollout"];
    args.extend_from_slice(&SIM);
    args.extend_from_slice(&["5", "--json", "r.json"]);
    ok(&run_in(dir, &args));
    let inferred = json(dir, "r.json")["inferred_graph"][0]["relation"]
        .as_str()
        .unwrap()
        .to_string();
    let same = format!("1-0={inferred}");
    let mut args = vec!["counterfactual"];
    args.extend_from_slice(&SIM);
    args.extend_from_slice(&[
        "5",
        "--edit",
        &same,
        "--json",
        "same.json",
        "--save",
        "same.rrd",
    ]);
    ok(&run_in(dir, &args));
    let j = json(dir, "same.json");
    let b = j["branches"].as_array().unwrap();
    assert_eq!(b[0]["rollout"]["means"], b[1]["rollout"]["means"]);
    assert_eq!(b[0]["errors"], b[1]["errors"]);
    assert_eq!(j["resimulated_truth"], true);
    let rrd = read_rrd(&dir.join("same.rrd"));
    for path in [
        "/world/rollout/factual/predicted",
        "/world/rollout/counterfactual/predicted",
        "/world/rollout/counterfactual/truth",
        "/plots/error/counterfactual",
    ] {
        assert!(rrd.entity_paths.contains(path), "{path} missing");
    }
    // Removing every relation changes the re-simulated truth where a relation existed.
    let mut args = vec!["counterfactual"];
    args.extend_from_slice(&SIM);
    args.extend_from_slice(&[
        "5",
        "--edit",
        "1-0=none",
        "--edit",
        "2-0=none",
        "--edit",
        "2-1=none",
        "--json",
        "none.json",
    ]);
    ok(&run_in(dir, &args));
    let j = json(dir, "none.json");
    let cf = &j["branches"][1];
    for p in cf["graph"].as_array().unwrap() {
        assert_eq!(p["relation"], "none");
    }
    let truth: serde_json::Value = json(dir, "r.json")["true_graph"].clone();
    let any_relation = truth.as_array().unwrap().iter().any(|r| r["type"] != 0);
    let f = &j["branches"][0];
    if any_relation {
        assert_ne!(
            f["errors"], cf["errors"],
            "the edited truth should differ from the factual one"
        );
    }
}

#[test]
fn bad_edits_and_failed_commands_leave_one_line_and_no_recording() {
    let tmp = setup();
    let dir = tmp.path();
    for (edit, needle) in [
        ("1-0=glue", "unknown relation"),
        ("1-7=spring", "out of range"),
        ("2-2=rod", "self-pair"),
        ("1-0=spring:rest=abc", "not a number"),
    ] {
        let mut args = vec!["counterfactual"];
        args.extend_from_slice(&SIM);
        args.extend_from_slice(&["5", "--edit", edit, "--save", "bad.rrd"]);
        assert_clean_failure(&run_in(dir, &args), needle);
    }
    // The history does not fit the episode.
    let mut args = vec!["rollout"];
    args.extend_from_slice(&SIM[..9]);
    args.extend_from_slice(&["--observe", "0..39", "--save", "early.rrd"]);
    assert_clean_failure(&run_in(dir, &args), "history");
    // A failure after keypoints and the graph were computed: a checkpoint without baseline
    // weights asked for the baseline.
    std::fs::create_dir(dir.join("nobase")).unwrap();
    for f in ["perception.safetensors", "dynamics.safetensors"] {
        std::fs::copy(dir.join("ckpt").join(f), dir.join("nobase").join(f)).unwrap();
    }
    let mut config = json(dir, "ckpt/config.json");
    config.as_object_mut().unwrap().remove("baseline");
    std::fs::write(dir.join("nobase/config.json"), config.to_string()).unwrap();
    let mut args = vec!["rollout"];
    args.extend_from_slice(&SIM);
    args[2] = "nobase";
    args.extend_from_slice(&["5", "--baseline", "--save", "late.rrd"]);
    assert_clean_failure(&run_in(dir, &args), "no baseline weights");
    let leftovers: Vec<String> = std::fs::read_dir(dir)
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .filter(|n| n.contains(".rrd"))
        .collect();
    assert!(leftovers.is_empty(), "{leftovers:?}");
    // --help documents the edit grammar.
    let help = ok(&run_in(dir, &["counterfactual", "--help"]));
    assert!(
        help.contains("I-J=RELATION[:KEY=VALUE]") && help.contains("rest=LENGTH"),
        "{help}"
    );
}

#[test]
fn a_scripted_session_with_keep_going_edits_rerolls_and_survives_bad_commands() {
    let tmp = setup();
    let dir = tmp.path();
    std::fs::write(
        dir.join("script.txt"),
        "graph\nreroll 4\nset 1-0 rod\nbogus command\nset 1-9 spring\nset 1-0 spring rest=abc\nreroll\nundo\nremove 2-1\nreroll 3\nreset\nfigure fig.png\nsave session.json\nhelp\nquit\nreroll\n",
    )
    .unwrap();
    let mut args = vec!["session"];
    args.extend_from_slice(&SIM);
    args.extend_from_slice(&[
        "5",
        "--script",
        "script.txt",
        "--keep-going",
        "--save",
        "s.rrd",
    ]);
    let run = run_in(dir, &args);
    // Three commands failed: the session went on (--keep-going) and says so in its exit code.
    assert_eq!(run.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&run.stderr).contains("3 commands of the script failed"));
    let out = String::from_utf8_lossy(&run.stdout).into_owned();
    assert!(out.contains("error: unknown command 'bogus'"), "{out}");
    assert!(out.contains("out of range"), "{out}");
    assert!(out.contains("not a number"), "{out}");
    assert!(out.contains("Session commands:"), "{out}");
    let j = json(dir, "session.json");
    let branches = j["branches"].as_array().unwrap();
    // Three rerolls before quit (the one after quit never runs), numbered in order.
    let names: Vec<&str> = branches
        .iter()
        .map(|b| b["name"].as_str().unwrap())
        .collect();
    assert_eq!(names, vec!["branch_1", "branch_2", "branch_3"]);
    let steps: Vec<usize> = branches
        .iter()
        .map(|b| b["rollout"]["means"].as_array().unwrap().len())
        .collect();
    assert_eq!(steps, vec![4, 4, 3]);
    assert_eq!(branches[1]["graph"][0]["relation"], "rod");
    assert_eq!(branches[2]["graph"][2]["relation"], "none");
    assert_eq!(
        j["edits"].as_array().unwrap().len(),
        0,
        "reset clears the edits"
    );
    let png = image::open(dir.join("fig.png")).unwrap();
    assert_eq!(png.width(), 32 * 4);
    let rrd = read_rrd(&dir.join("s.rrd"));
    for b in ["branch_1", "branch_2", "branch_3"] {
        assert!(
            rrd.entity_paths
                .contains(&format!("/world/rollout/{b}/predicted")),
            "{b}: {:?}",
            rrd.entity_paths
        );
    }
}

#[test]
fn the_demo_writes_one_recording_with_a_rollout_and_a_counterfactual() {
    let tmp = setup();
    let dir = tmp.path();
    // The demo's episode has 5 balls; a 5-keypoint tiny checkpoint runs it.
    ok(&run_in(
        dir,
        &[
            "train",
            "perception",
            "--data",
            "data",
            "--out",
            "five",
            "--steps",
            "30",
            "--batch",
            "2",
            "--nf",
            "2",
            "--image-size",
            "16",
            "--keypoints",
            "5",
            "--valid-every",
            "0",
            "--checkpoint-every",
            "0",
            "--valid-pairs",
            "2",
        ],
    ));
    std::fs::copy(
        dir.join("ckpt/dynamics.safetensors"),
        dir.join("five/dynamics.safetensors"),
    )
    .unwrap();
    let mut cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("five/config.json")).unwrap()).unwrap();
    let ck: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("ckpt/config.json")).unwrap()).unwrap();
    cfg["dynamics"] = ck["dynamics"].clone();
    std::fs::write(
        dir.join("five/config.json"),
        serde_json::to_vec(&cfg).unwrap(),
    )
    .unwrap();
    let out = ok(&run_in(
        dir,
        &["demo", "--checkpoint", "five", "--seed", "3"],
    ));
    assert!(out.contains("rerun recordings/demo.rrd"), "{out}");
    assert!(out.contains("| step | factual | counterfactual |"), "{out}");
    let rrd = read_rrd(&dir.join("recordings/demo.rrd"));
    for path in [
        "/world/rollout/factual/predicted",
        "/world/rollout/counterfactual/predicted",
        "/world/rollout/counterfactual/truth",
        "/graph/true",
        "/graph/inferred",
    ] {
        assert!(rrd.entity_paths.contains(path), "{path} missing");
    }
}

/// The same frames of the same episode give the same keypoints, graph, probabilities and
/// parameters whichever command inspects them: `infer`, `rollout` and `session` (frames 0..20)
/// and `infer` and `eval` (the whole 40-frame episode, eval's graph frames).
#[test]
fn every_command_sees_the_same_graph_of_the_same_frames() {
    let tmp = setup();
    let dir = tmp.path();
    let video = ["--checkpoint", "ckpt", "--video", "data/0"];
    let run = |args: &[&str]| ok(&run_in(dir, args));
    run(&[
        &["infer"][..],
        &video,
        &["--frames", "0..20", "--json", "i20.json"],
    ]
    .concat());
    run(&[&["infer"][..], &video, &["--json", "i40.json"]].concat());
    run(&[
        &["rollout"][..],
        &video,
        &["--observe", "0..20", "--steps", "3", "--json", "r.json"],
    ]
    .concat());
    std::fs::write(dir.join("s.txt"), "save s.json\nquit\n").unwrap();
    run(&[
        &["session"][..],
        &video,
        &["--observe", "0..20", "--steps", "3", "--script", "s.txt"],
    ]
    .concat());
    run(&[
        "eval",
        "--checkpoint",
        "ckpt",
        "--data",
        "data",
        "--json",
        "e.json",
    ]);
    let (i20, i40, r, s, e) = (
        json(dir, "i20.json"),
        json(dir, "i40.json"),
        json(dir, "r.json"),
        json(dir, "s.json"),
        json(dir, "e.json"),
    );
    // Keypoints: infer's observed frames are the first frames of rollout's track.
    let kp_r = r["keypoints"].as_array().unwrap();
    for (t, frame) in i20["keypoints"].as_array().unwrap().iter().enumerate() {
        assert_eq!(frame, &kp_r[t], "keypoints of frame {t}");
    }
    assert_eq!(i20["pairs"], r["inferred_graph"]);
    assert_eq!(i20["pairs"], s["inferred_graph"]);
    // eval reports learned types; the names map them to the relations infer prints.
    let names: Vec<String> = e["relation_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap().to_string())
        .collect();
    let episode = e["report"]["per_episode"]
        .as_array()
        .unwrap()
        .iter()
        .find(|p| p["episode"] == "0")
        .expect("episode 0 evaluated");
    for (p, pair) in i40["pairs"].as_array().unwrap().iter().enumerate() {
        let evaluated = &episode["pairs"][p];
        assert_eq!((&pair["i"], &pair["j"]), (&evaluated["i"], &evaluated["j"]));
        assert_eq!(pair["relation"], evaluated["inferred"], "pair {p}");
        assert_eq!(pair["param"], evaluated["param"], "pair {p}");
        for (k, name) in names.iter().enumerate() {
            let from_infer = pair["probabilities"]
                .as_array()
                .unwrap()
                .iter()
                .find(|q| q[0] == name.as_str())
                .map(|q| q[1].clone());
            assert_eq!(
                from_infer.as_ref(),
                Some(&evaluated["probabilities"][k]),
                "pair {p}, {name}"
            );
        }
    }
}

/// The shipped Ball checkpoint is built into the binary: the demo runs in an empty folder.
#[test]
fn the_demo_runs_from_any_folder() {
    let tmp = tempfile::tempdir().unwrap();
    let out = ok(&run_in(tmp.path(), &["demo", "--seed", "1"]));
    assert!(out.contains("counterfactual"), "{out}");
    assert!(tmp.path().join("recordings/demo.rrd").is_file());
    assert!(read_rrd(&tmp.path().join("recordings/demo.rrd")).has_blueprint);
}
