//! `vcdn train dynamics`, `vcdn infer` and `vcdn eval` (causal discovery) end to end, with
//! tiny models and short episodes.

mod common;

use std::path::Path;

use common::{assert_clean_failure, ok, run_in};

fn simulate(dir: &Path, out: &str, episodes: &str, frames: &str, balls: &str) {
    ok(&run_in(
        dir,
        &[
            "simulate",
            "--episodes",
            episodes,
            "--frames",
            frames,
            "--balls",
            balls,
            "--size",
            "32",
            "--out",
            out,
        ],
    ));
}

fn train_perception(dir: &Path, out: &str, keypoints: &str) {
    ok(&run_in(
        dir,
        &[
            "train",
            "perception",
            "--data",
            "data",
            "--out",
            out,
            "--steps",
            "30",
            "--batch",
            "2",
            "--nf",
            "2",
            "--image-size",
            "16",
            "--keypoints",
            keypoints,
            "--valid-every",
            "0",
            "--checkpoint-every",
            "0",
            "--valid-pairs",
            "2",
        ],
    ));
}

fn train_dynamics(dir: &Path, steps: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "train",
        "dynamics",
        "--data",
        "data",
        "--out",
        "ckpt",
        "--steps",
        steps,
        "--batch",
        "2",
        "--hidden",
        "8",
        "--rollout",
        "2",
        "--min-observed",
        "10",
        "--valid-every",
        "2",
        "--checkpoint-every",
        "2",
    ];
    args.extend_from_slice(extra);
    run_in(dir, &args)
}

fn config(dir: &Path) -> serde_json::Value {
    serde_json::from_slice(&std::fs::read(dir.join("ckpt/config.json")).unwrap()).unwrap()
}

/// Data (6 episodes of 3 balls, 40 frames), a tiny perception checkpoint `ckpt` and a
/// 3-step inference + dynamics model in it.
fn setup() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    simulate(tmp.path(), "data", "6", "40", "3");
    train_perception(tmp.path(), "ckpt", "3");
    ok(&train_dynamics(tmp.path(), "3", &[]));
    tmp
}

#[test]
fn dynamics_training_names_relations_caches_keypoints_and_resumes() {
    let tmp = setup();
    let dir = tmp.path();
    for f in [
        "dynamics.safetensors",
        "dynamics.optimizer.safetensors",
        "perception.safetensors",
    ] {
        assert!(dir.join("ckpt").join(f).exists(), "{f} missing");
    }
    let cfg = config(dir);
    let section = &cfg["dynamics"];
    let mut names: Vec<String> = section["relation_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap().to_string())
        .collect();
    names.sort();
    assert_eq!(names, vec!["none", "rod", "spring"]);
    assert_eq!(section["num_keypoints"], 3);
    // Edge parameters are mapped to world units per relation kind.
    let calibration = section["param_calibration"].as_array().unwrap();
    assert!(!calibration.is_empty());
    for c in calibration {
        assert!(
            ["spring", "rod"].contains(&c["kind"].as_str().unwrap()),
            "{c}"
        );
        assert!(c["slope"].as_f64().unwrap().is_finite());
    }
    assert_eq!(section["summary"]["steps_done"], 3);
    assert!(section["command"]
        .as_str()
        .unwrap()
        .contains("train dynamics"));
    assert!(section["keypoints"]
        .as_str()
        .unwrap()
        .contains("perception"));
    // The perception section survives.
    assert!(cfg["perception"]["architecture"]["num_keypoints"] == 3);
    // Detected keypoints were cached beside the data.
    let cache: Vec<_> = std::fs::read_dir(dir.join("data/.vcdn-cache"))
        .unwrap()
        .map(|e| e.unwrap().file_name().into_string().unwrap())
        .collect();
    assert!(
        cache.iter().any(|n| n.starts_with("keypoints-")),
        "{cache:?}"
    );

    // A second start refuses to overwrite; --resume continues to the new total.
    assert_clean_failure(&train_dynamics(dir, "5", &[]), "--resume");
    ok(&train_dynamics(dir, "5", &["--resume"]));
    assert_eq!(config(dir)["dynamics"]["summary"]["steps_done"], 5);

    // Loss curves go to a recording.
    ok(&train_dynamics(
        dir,
        "7",
        &["--resume", "--save", "curves.rrd"],
    ));
    let rrd = common::read_rrd(&dir.join("curves.rrd"));
    for path in [
        "/train/loss",
        "/train/valid_nll",
        "/train/valid_edge_accuracy",
    ] {
        assert!(
            rrd.entity_paths.contains(path),
            "{path}: {:?}",
            rrd.entity_paths
        );
    }
    assert!(rrd.timelines.contains("step"));

    // The baseline trains beside it, under its own name.
    ok(&train_dynamics(dir, "2", &["--variant", "baseline"]));
    assert!(dir.join("ckpt/baseline.safetensors").exists());
    let cfg = config(dir);
    assert_eq!(cfg["baseline"]["summary"]["steps_done"], 2);
    assert_eq!(cfg["dynamics"]["summary"]["steps_done"], 7);
}

#[test]
fn infer_prints_named_relations_and_rejects_bad_input() {
    let tmp = setup();
    let dir = tmp.path();
    let out = ok(&run_in(
        dir,
        &[
            "infer",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--json",
            "graph.json",
        ],
    ));
    for pair in ["1-0", "2-0", "2-1"] {
        assert!(out.contains(&format!("| {pair} |")), "{out}");
    }
    assert!(
        out.contains("P(spring)") && out.contains("P(rod)") && out.contains("P(none)"),
        "{out}"
    );
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("graph.json")).unwrap()).unwrap();
    let pairs = json["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 3);
    for p in pairs {
        let total: f64 = p["probabilities"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x[1].as_f64().unwrap())
            .sum();
        assert!((total - 1.0).abs() < 1e-4, "{p}");
        assert!(["none", "spring", "rod"].contains(&p["relation"].as_str().unwrap()));
    }
    assert_eq!(json["keypoints"].as_array().unwrap().len(), 40);
    // Which keypoints lost their object in which observed frames, as the report says.
    let lost = json["lost"].as_array().unwrap();
    assert_eq!(lost.len(), 40);
    let nodes = json["keypoints"][0].as_array().unwrap().len();
    for k in 0..nodes {
        let count = lost
            .iter()
            .filter(|f| f.as_array().unwrap()[k].as_bool().unwrap())
            .count();
        let line = format!("keypoint {k} lost its object in {count} of the 40 observed frames");
        assert_eq!(out.contains(&line), count > 0, "{k}: {count}\n{out}");
    }
    // The graph was refined by the dynamics' likelihood, as the checkpoint says; without the
    // refinement the inference module's own probabilities come out.
    let refine = &config(dir)["dynamics"]["architecture"]["refine"];
    assert!(refine["rollout"].as_u64().unwrap() >= 1, "{refine}");
    ok(&run_in(
        dir,
        &[
            "infer",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--no-refine",
            "--json",
            "plain.json",
        ],
    ));
    let plain: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("plain.json")).unwrap()).unwrap();
    let probabilities = |j: &serde_json::Value| -> Vec<serde_json::Value> {
        j["pairs"]
            .as_array()
            .unwrap()
            .iter()
            .map(|p| p["probabilities"].clone())
            .collect()
    };
    assert_ne!(probabilities(&plain), probabilities(&json));

    // Too few observed frames says how many are needed.
    let out = run_in(
        dir,
        &[
            "infer",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--frames",
            "0..5",
        ],
    );
    assert_clean_failure(&out, "at least 11");
    let out = run_in(
        dir,
        &[
            "infer",
            "--checkpoint",
            "ckpt",
            "--video",
            "data/0",
            "--frames",
            "x..5",
        ],
    );
    assert_clean_failure(&out, "malformed frame range");
    // A video without motion.
    std::fs::create_dir(dir.join("still")).unwrap();
    for t in 0..20 {
        std::fs::copy(
            dir.join("data/0/fig_0.png"),
            dir.join(format!("still/fig_{t}.png")),
        )
        .unwrap();
    }
    let out = run_in(dir, &["infer", "--checkpoint", "ckpt", "--video", "still"]);
    assert_clean_failure(&out, "no detectable motion");
    // A checkpoint without inference weights.
    train_perception(dir, "perception_only", "3");
    let out = run_in(
        dir,
        &[
            "infer",
            "--checkpoint",
            "perception_only",
            "--video",
            "data/0",
        ],
    );
    assert_clean_failure(&out, "no inference + dynamics weights");
}

#[test]
fn eval_measures_edges_parameters_rollouts_and_extrapolation() {
    let tmp = setup();
    let dir = tmp.path();
    ok(&train_dynamics(dir, "2", &["--variant", "baseline"]));
    simulate(dir, "test", "2", "150", "3");
    simulate(dir, "test4", "2", "40", "4");
    let out = ok(&run_in(
        dir,
        &[
            "eval",
            "--checkpoint",
            "ckpt",
            "--data",
            "test",
            "--extrapolate",
            "test4",
            "--json",
            "eval.json",
            "--record-as",
            "tiny",
        ],
    ));
    assert!(out.contains("edge accuracy median"), "{out}");
    assert!(
        out.contains("| spring |") && out.contains("| rod |"),
        "{out}"
    );
    assert!(out.contains("| 40 |"), "{out}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("eval.json")).unwrap()).unwrap();
    let r = &json["report"];
    let observed: Vec<u64> = r["edge_accuracy"]
        .as_array()
        .unwrap()
        .iter()
        .map(|p| p["observed_frames"].as_u64().unwrap())
        .collect();
    assert_eq!(observed, (20..=100).step_by(10).collect::<Vec<u64>>());
    for p in r["edge_accuracy"].as_array().unwrap() {
        let (q1, m, q3) = (
            p["q1"].as_f64().unwrap(),
            p["median"].as_f64().unwrap(),
            p["q3"].as_f64().unwrap(),
        );
        assert!((0.0..=1.0).contains(&m) && q1 <= m && m <= q3, "{p}");
    }
    assert_eq!(r["rollout_model"].as_array().unwrap().len(), 40);
    assert_eq!(r["rollout_baseline"].as_array().unwrap().len(), 40);
    assert_eq!(r["rollout_episodes"], 2);
    // Per pair, the inferred parameter and the true one (the confounder scatter's data).
    let pairs = r["per_episode"][0]["pairs"].as_array().unwrap();
    assert_eq!(pairs.len(), 3);
    for pair in pairs {
        assert!(pair["param"].as_f64().is_some(), "{pair}");
        let (kind, v) = (&pair["truth"], pair["true_param"].as_f64().unwrap());
        assert!(
            if kind == "none" { v == 0.0 } else { v > 0.0 },
            "{kind} {v}"
        );
    }
    assert!(r["rollout_model"][39].as_f64().unwrap().is_finite());
    // Pixels through the checkpoint's perception: the keypoint error is measured.
    assert!(r["keypoint_mse_mean"].as_f64().unwrap() > 0.0);
    // Extrapolation: 4 balls, ground-truth keypoints (zero keypoint error), same weights.
    let x = &json["extrapolation"][0]["report"];
    assert_eq!(x["nodes"], 4);
    assert_eq!(x["keypoint_mse_mean"].as_f64().unwrap(), 0.0);
    assert_eq!(x["per_episode"][0]["pairs"].as_array().unwrap().len(), 6);
    // --record-as stores the headline numbers in the checkpoint.
    let m = &config(dir)["dynamics"]["metrics"]["tiny"];
    assert_eq!(m["episodes"], 2);
    assert!(m["rollout_error_step_40_baseline"].as_f64().is_some());
    assert!(
        m["calibration"]["pairs"].as_u64().is_some_and(|p| p <= 6),
        "{m}"
    );

    // Counterfactuals: one random single-edge edit per episode, the truth re-simulated from
    // the scenes the manifest regenerates.
    assert!(
        out.contains("counterfactuals: 2 random single-edge edits on 2 episodes"),
        "{out}"
    );
    let c = &json["counterfactual"];
    assert_eq!(c["cases"], 2);
    assert_eq!(c["factual"].as_array().unwrap().len(), 40);
    assert!(c["ratio_final"].as_f64().unwrap().is_finite());
    // The factual rollout is the evaluation's own (rolled out one episode at a time instead
    // of in a batch).
    let (f, e) = (
        c["factual"][39].as_f64().unwrap(),
        r["rollout_model"][39].as_f64().unwrap(),
    );
    assert!((f - e).abs() <= 1e-5 * e, "{f} {e}");
    for case in c["per_case"].as_array().unwrap() {
        // Each edit gives the pair a relation it does not have, and the world changes.
        let edit = case["edit"].as_str().unwrap();
        let kind = edit.split('=').nth(1).unwrap();
        assert_ne!(kind, case["true_relation"].as_str().unwrap(), "{case}");
        assert!(case["counterfactual_final"].as_f64().unwrap().is_finite());
    }
    assert_eq!(m["counterfactual"]["edits"], 2);
    // An episode that its manifest no longer reproduces is left out; a dataset without a
    // manifest gets none, with a notice.
    let path = dir.join("test/1.json");
    let mut episode: serde_json::Value =
        serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap();
    let x = episode["states"][5][0][0].as_f64().unwrap();
    episode["states"][5][0][0] = (x + 1.0).into();
    std::fs::write(&path, serde_json::to_vec(&episode).unwrap()).unwrap();
    let run_gt = |json: &str| {
        run_in(
            dir,
            &[
                "eval",
                "--checkpoint",
                "ckpt",
                "--data",
                "test",
                "--keypoints",
                "ground-truth",
                "--json",
                json,
            ],
        )
    };
    let read = |name: &str| -> serde_json::Value {
        serde_json::from_slice(&std::fs::read(dir.join(name)).unwrap()).unwrap()
    };
    ok(&run_gt("gt.json"));
    assert_eq!(read("gt.json")["counterfactual"]["episodes"], 1);
    std::fs::rename(dir.join("test/manifest.json"), dir.join("manifest.moved")).unwrap();
    let o = run_gt("gt.json");
    ok(&o);
    assert!(
        String::from_utf8_lossy(&o.stderr).contains("counterfactuals not measured"),
        "{}",
        String::from_utf8_lossy(&o.stderr)
    );
    assert!(read("gt.json").get("counterfactual").is_none());

    // Ground-truth keypoints: zero keypoint error.
    let out = ok(&run_in(
        dir,
        &[
            "eval",
            "--checkpoint",
            "ckpt",
            "--data",
            "test",
            "--keypoints",
            "ground-truth",
        ],
    ));
    assert!(out.contains("keypoint MSE 0.00e0"), "{out}");

    // A perception with fewer keypoints than the dynamics was trained on is refused; one
    // with more is taken, its keypoints without a ball of their own left out.
    train_perception(dir, "two", "2");
    let eval_with = |perception: &str| {
        run_in(
            dir,
            &[
                "eval",
                "--checkpoint",
                "ckpt",
                "--data",
                "test",
                "--perception",
                perception,
            ],
        )
    };
    assert_clean_failure(&eval_with("two"), "detects 2 keypoints, fewer than the 3");
    train_perception(dir, "four", "4");
    let out = ok(&eval_with("four"));
    assert!(out.contains("3 keypoints"), "{out}");
}

#[test]
fn calibrate_fits_the_posterior_temperature_and_eval_reports_calibration() {
    let tmp = setup();
    let dir = tmp.path();
    simulate(dir, "valid", "4", "60", "3");
    let out = ok(&run_in(
        dir,
        &[
            "calibrate",
            "--checkpoint",
            "ckpt",
            "--data",
            "valid",
            "--keypoints",
            "ground-truth",
            "--observed",
            "20,40",
            "--rounds",
            "1",
        ],
    ));
    assert!(out.contains("fitted on 24 pairs of 4 episodes"), "{out}");
    assert!(
        out.contains("| 20 | 12 |") && out.contains("| 40 | 12 |"),
        "{out}"
    );
    let c = config(dir);
    let refine = &c["dynamics"]["architecture"]["refine"];
    let t = refine["temperature"].as_f64().unwrap();
    let x = refine["temperature_exponent"].as_f64().unwrap();
    assert!(
        t > 0.0 && t.is_finite() && (0.0..=1.0).contains(&x),
        "{refine}"
    );
    // One offset per edge type, the first held at 0, each within the fit's range.
    let bias: Vec<f64> = refine["bias"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b.as_f64().unwrap())
        .collect();
    assert_eq!(bias.len(), 3, "{refine}");
    assert!(
        bias[0] == 0.0 && bias.iter().all(|b| b.abs() <= 5.0),
        "{refine}"
    );
    let record = &c["dynamics"]["calibration"];
    assert_eq!(record["episodes"], 4);
    assert!(record["command"].as_str().unwrap().contains("calibrate"));
    // The fit is no worse than the temperature it started from, on the data it was fitted on.
    assert!(
        record["after"]["nll"].as_f64().unwrap()
            <= record["before"]["nll"].as_f64().unwrap() + 1e-9,
        "{record}"
    );
    // The checkpoint still loads and infers with it; eval reports the calibration.
    let out = ok(&run_in(
        dir,
        &[
            "eval",
            "--checkpoint",
            "ckpt",
            "--data",
            "valid",
            "--keypoints",
            "ground-truth",
            "--json",
            "e.json",
        ],
    ));
    assert!(out.contains("expected calibration error"), "{out}");
    assert!(out.contains("| mean confidence | ECE |"), "{out}");
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("e.json")).unwrap()).unwrap();
    let cal = &json["report"]["calibration"];
    assert_eq!(cal["pairs"], 12);
    let binned: u64 = cal["bins"]
        .as_array()
        .unwrap()
        .iter()
        .map(|b| b["count"].as_u64().unwrap())
        .sum();
    assert_eq!(binned, 12);
    let ece = cal["ece"].as_f64().unwrap();
    let brier = cal["brier"].as_f64().unwrap();
    assert!(
        (0.0..=1.0).contains(&ece) && (0.0..=2.0).contains(&brier),
        "{cal}"
    );
    // A sub-pixel fit needs keypoints that follow the balls; this 30-step perception's do
    // not, and the fit says so without writing anything.
    let before = std::fs::read(dir.join("ckpt/config.json")).unwrap();
    assert_clean_failure(
        &run_in(
            dir,
            &[
                "calibrate",
                "--checkpoint",
                "ckpt",
                "--data",
                "valid",
                "--observed",
                "20",
                "--subpixel",
                "fit",
            ],
        ),
        "sub-pixel fit",
    );
    assert_eq!(before, std::fs::read(dir.join("ckpt/config.json")).unwrap());
    // Bad input: a folder without episodes, a dry run leaves the config alone.
    std::fs::create_dir(dir.join("empty")).unwrap();
    let out = run_in(
        dir,
        &["calibrate", "--checkpoint", "ckpt", "--data", "empty"],
    );
    assert!(!out.status.success());
    let before = std::fs::read(dir.join("ckpt/config.json")).unwrap();
    ok(&run_in(
        dir,
        &[
            "calibrate",
            "--checkpoint",
            "ckpt",
            "--data",
            "valid",
            "--keypoints",
            "ground-truth",
            "--observed",
            "20",
            "--dry-run",
        ],
    ));
    assert_eq!(before, std::fs::read(dir.join("ckpt/config.json")).unwrap());
    // Without offsets fitted, the checkpoint's own are kept; a second round runs.
    ok(&run_in(
        dir,
        &[
            "calibrate",
            "--checkpoint",
            "ckpt",
            "--data",
            "valid",
            "--keypoints",
            "ground-truth",
            "--observed",
            "20",
            "--no-bias",
            "--rounds",
            "2",
        ],
    ));
    let c = config(dir);
    assert_eq!(
        c["dynamics"]["architecture"]["refine"]["bias"],
        refine["bias"]
    );
    assert_eq!(c["dynamics"]["calibration"]["rounds"], 2);
    assert_eq!(c["dynamics"]["calibration"]["fit_bias"], false);
    // The spring lengths searched by the likelihood: written with the fit, by learned type.
    // A learned type that is a relation (type 0 is the silent one): the one searched.
    let names: Vec<String> = config(dir)["dynamics"]["relation_names"]
        .as_array()
        .unwrap()
        .iter()
        .map(|n| n.as_str().unwrap().to_string())
        .collect();
    let searched = (1..names.len()).find(|&t| names[t] != "none").unwrap();
    fn args(search: &str) -> [&str; 15] {
        [
            "calibrate",
            "--checkpoint",
            "ckpt",
            "--data",
            "valid",
            "--keypoints",
            "ground-truth",
            "--observed",
            "20",
            "--rounds",
            "1",
            "--param-search",
            "2",
            "--search",
            search,
        ]
    }
    ok(&run_in(dir, &args(&names[searched])));
    let c = config(dir);
    let refine = &c["dynamics"]["architecture"]["refine"];
    assert_eq!(refine["param_search"], 2);
    assert_eq!(refine["searched_types"], serde_json::json!([searched]));
    let before = std::fs::read(dir.join("ckpt/config.json")).unwrap();
    assert_clean_failure(&run_in(dir, &args("none")), "--search none");
    assert_clean_failure(&run_in(dir, &args("spirng")), "unknown relation 'spirng'");
    assert_eq!(before, std::fs::read(dir.join("ckpt/config.json")).unwrap());
    // A range for the searched relation's parameter: written with the fit and kept by the
    // next calibration; `KIND=any` removes it; a malformed one fails before anything runs.
    let ranged = |range: &str| {
        let mut a = args(&names[searched]).to_vec();
        a.extend(["--param-range", range]);
        run_in(dir, &a)
    };
    let spec = format!("{}=0.25:0.875", names[searched]);
    ok(&ranged(&spec));
    let c = config(dir);
    assert_eq!(
        c["dynamics"]["architecture"]["refine"]["param_ranges"],
        serde_json::json!([{"edge_type": searched, "min": 0.25, "max": 0.875}])
    );
    assert!(c["dynamics"]["calibration"]["command"]
        .as_str()
        .unwrap()
        .contains(&spec));
    ok(&run_in(dir, &args(&names[searched])));
    assert_eq!(
        config(dir)["dynamics"]["architecture"]["refine"]["param_ranges"],
        c["dynamics"]["architecture"]["refine"]["param_ranges"]
    );
    ok(&ranged(&format!("{}=any", names[searched])));
    assert!(config(dir)["dynamics"]["architecture"]["refine"]
        .get("param_ranges")
        .is_none());
    let before = std::fs::read(dir.join("ckpt/config.json")).unwrap();
    for bad in ["0.9:0.2", "0.2", "-1:2"] {
        let spec = format!("{}={bad}", names[searched]);
        assert_clean_failure(&ranged(&spec), &format!("--param-range {spec}"));
    }
    assert_clean_failure(&ranged("none=0.1:1"), "--param-range none=0.1:1");
    assert_eq!(before, std::fs::read(dir.join("ckpt/config.json")).unwrap());
    // The likelihood averaged over the searched relation's range needs that range; it is
    // written with the fit, kept by the next calibration and removed by `--marginal 0`.
    let with = |extra: &[&str]| {
        let mut a = args(&names[searched]).to_vec();
        a.extend(extra);
        run_in(dir, &a)
    };
    assert_clean_failure(&with(&["--marginal", "4"]), "--marginal");
    assert_eq!(before, std::fs::read(dir.join("ckpt/config.json")).unwrap());
    ok(&with(&["--marginal", "4", "--param-range", &spec]));
    assert_eq!(
        config(dir)["dynamics"]["architecture"]["refine"]["marginal"],
        4
    );
    ok(&with(&[]));
    assert_eq!(
        config(dir)["dynamics"]["architecture"]["refine"]["marginal"],
        4
    );
    ok(&with(&["--marginal", "0"]));
    assert!(config(dir)["dynamics"]["architecture"]["refine"]
        .get("marginal")
        .is_none());
}
