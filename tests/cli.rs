//! End-to-end runs of the real binary in fresh temporary folders.

mod common;

use common::{assert_clean_failure, run_in, tree_bytes};

fn simulate(dir: &std::path::Path, out: &str, extra: &[&str]) -> std::process::Output {
    let mut args = vec![
        "simulate",
        "--episodes",
        "3",
        "--frames",
        "20",
        "--size",
        "64",
        "--out",
        out,
    ];
    args.extend_from_slice(extra);
    run_in(dir, &args)
}

#[test]
fn simulate_writes_the_reference_layout_with_a_manifest() {
    let dir = tempfile::tempdir().unwrap();
    let out = simulate(dir.path(), "data", &["--balls", "4"]);
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let data = dir.path().join("data");
    for n in 0..3 {
        assert!(data.join(format!("{n}.json")).is_file());
        for t in 0..20 {
            let img = image::open(data.join(format!("{n}/fig_{t}.png"))).unwrap();
            assert_eq!((img.width(), img.height()), (64, 64));
        }
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("0.json")).unwrap()).unwrap();
    for key in [
        "states",
        "actions",
        "relations",
        "dt_secs",
        "num_balls",
        "states_doc",
        "relations_doc",
    ] {
        assert!(json.get(key).is_some(), "missing field {key}");
    }
    assert_eq!(json["num_balls"], 4);
    assert_eq!(json["relations"].as_array().unwrap().len(), 6);
    assert_eq!(json["relations"][0]["i"], 1);
    let manifest: serde_json::Value =
        serde_json::from_slice(&std::fs::read(data.join("manifest.json")).unwrap()).unwrap();
    assert_eq!(manifest["options"]["seed"], 0);
    assert_eq!(manifest["options"]["config"]["num_balls"], 4);
    // Nothing staged is left beside the output.
    let leftovers: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(leftovers, vec![std::ffi::OsString::from("data")]);
}

#[test]
fn one_seed_gives_identical_bytes_another_seed_differs() {
    let dir = tempfile::tempdir().unwrap();
    assert!(
        simulate(dir.path(), "a", &["--seed", "3", "--threads", "1"])
            .status
            .success()
    );
    assert!(
        simulate(dir.path(), "b", &["--seed", "3", "--threads", "2"])
            .status
            .success()
    );
    assert!(simulate(dir.path(), "c", &["--seed", "4"]).status.success());
    let (a, b, c) = (
        tree_bytes(&dir.path().join("a")),
        tree_bytes(&dir.path().join("b")),
        tree_bytes(&dir.path().join("c")),
    );
    assert_eq!(a.len(), 3 * 21 + 1);
    assert!(a == b, "same seed gave different files");
    assert_eq!(a.keys().collect::<Vec<_>>(), c.keys().collect::<Vec<_>>());
    assert_ne!(
        a[std::path::Path::new("0.json")],
        c[std::path::Path::new("0.json")]
    );
}

#[test]
fn render_reproduces_the_simulated_frames_from_the_episode_file() {
    let dir = tempfile::tempdir().unwrap();
    assert!(simulate(dir.path(), "data", &[]).status.success());
    let out = run_in(
        dir.path(),
        &[
            "render",
            "--episode",
            "data/1.json",
            "--out",
            "frames",
            "--size",
            "64",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rendered = tree_bytes(&dir.path().join("frames"));
    let original = tree_bytes(&dir.path().join("data/1"));
    assert_eq!(rendered.len(), 20);
    // JSON rounds to 6 decimals; frames may differ by a grey level at most here and there.
    for (name, bytes) in &original {
        let a = image::load_from_memory(bytes).unwrap().to_rgb8();
        let b = image::load_from_memory(&rendered[name]).unwrap().to_rgb8();
        let worst = a
            .as_raw()
            .iter()
            .zip(b.as_raw())
            .map(|(x, y)| x.abs_diff(*y))
            .max()
            .unwrap();
        assert!(worst <= 1, "{}: differs by {worst}", name.display());
    }
}

#[test]
fn render_accepts_the_reference_hdf5_and_json() {
    let Some(reference) = common::reference_dir("render of reference episodes") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    for (ext, size) in [("h5", "110"), ("json", "64")] {
        let ep = reference.join(format!("ball/demo/2.{ext}"));
        let out_dir = format!("frames_{ext}");
        let out = run_in(
            dir.path(),
            &[
                "render",
                "--episode",
                ep.to_str().unwrap(),
                "--out",
                &out_dir,
                "--size",
                size,
            ],
        );
        assert!(
            out.status.success(),
            "{}",
            String::from_utf8_lossy(&out.stderr)
        );
        let img = image::open(dir.path().join(format!("{out_dir}/fig_499.png"))).unwrap();
        assert_eq!(img.width().to_string(), size);
    }
}

#[test]
fn bad_simulation_arguments_fail_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    let cases: &[(&[&str], &str)] = &[
        (&["--env", "pendulum"], "unknown environment 'pendulum'"),
        (
            &["--balls", "0"],
            "'0' for '--balls <BALLS>': 0 is not in 2..=20",
        ),
        (&["--balls", "1"], "1 is not in 2..=20"),
        (&["--frames", "0"], "0 is not in 1..=100000"),
        (&["--episodes", "0"], "0 is not in 1..=1000000"),
        (&["--relation-probs", "0.5,0.5,0.5"], "sum to 1"),
        (&["--relation-probs", "0.5,0.5"], "expected 3 numbers"),
        (&["--relation-probs", "a,b,c"], "not a comma-separated list"),
        (&["--rest-range", "50,10"], "rest length range"),
        (&["--balls", "60"], "60 is not in 2..=20"),
        (&["--stiffness", "nan"], "not a finite number"),
    ];
    for (extra, needle) in cases {
        let mut args = vec!["simulate", "--out", "out"];
        if !extra.contains(&"--frames") {
            args.extend_from_slice(&["--frames", "3"]);
        }
        args.extend_from_slice(extra);
        let out = run_in(dir.path(), &args);
        assert_clean_failure(&out, needle);
        assert!(
            !dir.path().join("out").exists(),
            "{extra:?} left output behind"
        );
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            0,
            "{extra:?} left files behind"
        );
    }
}

#[test]
fn an_unwritable_or_occupied_output_folder_is_refused() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(dir.path().join("file"), b"x").unwrap();
    let out = run_in(
        dir.path(),
        &["simulate", "--frames", "2", "--out", "file/data"],
    );
    assert_clean_failure(&out, "file");
    std::fs::create_dir(dir.path().join("full")).unwrap();
    std::fs::write(dir.path().join("full/keep.txt"), b"x").unwrap();
    let out = run_in(dir.path(), &["simulate", "--frames", "2", "--out", "full"]);
    assert_clean_failure(&out, "not empty");
    assert_eq!(
        std::fs::read(dir.path().join("full/keep.txt")).unwrap(),
        b"x"
    );
    // --overwrite replaces it once the new dataset is complete.
    let out = run_in(
        dir.path(),
        &["simulate", "--frames", "2", "--out", "full", "--overwrite"],
    );
    assert!(out.status.success());
    assert!(dir.path().join("full/0.json").is_file() && !dir.path().join("full/keep.txt").exists());
}

#[test]
fn malformed_episodes_fail_with_one_line_and_no_output() {
    let dir = tempfile::tempdir().unwrap();
    assert!(simulate(dir.path(), "data", &[]).status.success());
    let good = std::fs::read(dir.path().join("data/0.json")).unwrap();
    std::fs::write(dir.path().join("truncated.json"), &good[..good.len() / 3]).unwrap();
    std::fs::write(
        dir.path().join("garbage.h5"),
        b"\x89HDF\r\n\x1a\nnot really",
    )
    .unwrap();
    std::fs::write(
        dir.path().join("shape.json"),
        br#"{"dt_secs":0.02,"states":[[[0,0,0,0]]],"actions":[[[0,0]]],"relations":[]}"#,
    )
    .unwrap();
    for (file, needle) in [
        ("truncated.json", "malformed episode JSON"),
        ("garbage.h5", "garbage.h5"),
        ("shape.json", "at least 2 are needed"),
        ("missing.json", "missing.json"),
        ("data/0", "not an episode file"),
    ] {
        let out = run_in(
            dir.path(),
            &["render", "--episode", file, "--out", "frames"],
        );
        assert_clean_failure(&out, needle);
        assert!(
            !dir.path().join("frames").exists(),
            "{file}: output left behind"
        );
        let out = run_in(dir.path(), &["view", "--episode", file, "--save", "x.rrd"]);
        assert_clean_failure(&out, needle);
        assert!(
            !dir.path().join("x.rrd").exists(),
            "{file}: recording left behind"
        );
    }
}

#[test]
fn an_empty_frame_folder_fails_with_one_line() {
    let dir = tempfile::tempdir().unwrap();
    assert!(simulate(dir.path(), "data", &[]).status.success());
    for f in std::fs::read_dir(dir.path().join("data/0")).unwrap() {
        std::fs::remove_file(f.unwrap().path()).unwrap();
    }
    let out = run_in(
        dir.path(),
        &["view", "--episode", "data/0.json", "--save", "x.rrd"],
    );
    assert_clean_failure(&out, "no PNG or JPEG frames");
    assert!(!dir.path().join("x.rrd").exists());
    let staged: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .filter_map(|e| {
            let n = e.unwrap().file_name().to_string_lossy().to_string();
            n.contains("partial").then_some(n)
        })
        .collect();
    assert!(staged.is_empty(), "{staged:?}");
}
