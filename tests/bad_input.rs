//! A corpus of bad inputs, generated at test time from small valid files, run against the
//! binary: truncated and bit-flipped episodes, HDF5 files and checkpoints, weights of the wrong
//! dtype or shape or with non-finite values, config values out of range, out-of-range and
//! malformed flags, edits beyond the world's scale, hostile paths. Every case must exit
//! non-zero with one `error:` line, never panic or abort, and leave no file behind (neither an
//! output nor a hidden staging file).

mod common;

use std::collections::{BTreeSet, HashMap};
use std::path::{Path, PathBuf};

use common::{ok, run_in, tiny_inspection_checkpoint};

/// Every file and folder under `dir`, relative.
fn listing(dir: &Path) -> BTreeSet<PathBuf> {
    let mut out = BTreeSet::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            out.insert(p.strip_prefix(dir).unwrap().to_path_buf());
            if p.is_dir() && !p.is_symlink() {
                stack.push(p);
            }
        }
    }
    out
}

/// One case: `args` run in `dir` must fail cleanly and leave the folder as it was.
fn expect_failure(dir: &Path, args: &[&str], what: &str, failures: &mut Vec<String>) {
    let before = listing(dir);
    let out = run_in(dir, args);
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    let code = out.status.code();
    let mut problems = Vec::new();
    if out.status.success() {
        problems.push("exit 0".to_string());
    }
    if code.is_none() || matches!(code, Some(101 | 134)) {
        problems.push(format!("crashed ({:?})", out.status));
    }
    if stderr.contains("panicked") || stderr.contains("RUST_BACKTRACE") {
        problems.push("panic".into());
    }
    if lines.len() != 1 || !lines[0].starts_with("error:") {
        problems.push(format!("not one error line: {stderr:?}"));
    }
    let after = listing(dir);
    let added: Vec<_> = after.difference(&before).collect();
    if !added.is_empty() {
        problems.push(format!("left {added:?}"));
    }
    if !problems.is_empty() {
        failures.push(format!(
            "{what} ({}): {}",
            args.join(" "),
            problems.join("; ")
        ));
    }
}

/// A change to a checkpoint's files (name to bytes).
type FilesEdit = Box<dyn FnOnce(&mut HashMap<String, Vec<u8>>)>;
/// A change to a JSON document.
type JsonEdit = fn(&mut serde_json::Value);

/// `bytes` cut to `fraction` of their length.
fn truncated(bytes: &[u8], fraction: f64) -> Vec<u8> {
    bytes[..(bytes.len() as f64 * fraction) as usize].to_vec()
}

/// A copy of checkpoint folder `from` in `dir/name`, with `edit` applied to its files.
fn checkpoint_variant(
    dir: &Path,
    from: &Path,
    name: &str,
    edit: impl FnOnce(&mut HashMap<String, Vec<u8>>),
) -> String {
    let mut files: HashMap<String, Vec<u8>> = std::fs::read_dir(from)
        .unwrap()
        .map(|e| {
            let p = e.unwrap().path();
            (
                p.file_name().unwrap().to_string_lossy().into_owned(),
                std::fs::read(&p).unwrap(),
            )
        })
        .collect();
    edit(&mut files);
    let out = dir.join(name);
    std::fs::create_dir_all(&out).unwrap();
    for (f, bytes) in files {
        std::fs::write(out.join(f), bytes).unwrap();
    }
    name.to_string()
}

/// `safetensors` bytes with `f` applied to one tensor's `(dtype, shape, data)`.
fn retensor(
    bytes: &[u8],
    name: &str,
    f: impl FnOnce(safetensors::Dtype, Vec<usize>, Vec<u8>) -> (safetensors::Dtype, Vec<usize>, Vec<u8>),
) -> Vec<u8> {
    let st = safetensors::SafeTensors::deserialize(bytes).unwrap();
    let mut views: Vec<(String, safetensors::Dtype, Vec<usize>, Vec<u8>)> = st
        .tensors()
        .into_iter()
        .map(|(n, t)| (n, t.dtype(), t.shape().to_vec(), t.data().to_vec()))
        .collect();
    let mut f = Some(f);
    for v in &mut views {
        if v.0 == name {
            let (d, s, b) = (f.take().unwrap())(v.1, v.2.clone(), v.3.clone());
            (v.1, v.2, v.3) = (d, s, b);
        }
    }
    assert!(f.is_none(), "no tensor {name}");
    let tensors: Vec<(String, safetensors::tensor::TensorView)> = views
        .iter()
        .map(|(n, d, s, b)| {
            (
                n.clone(),
                safetensors::tensor::TensorView::new(*d, s.clone(), b).unwrap(),
            )
        })
        .collect();
    safetensors::serialize(tensors, None).unwrap()
}

fn json_edit(bytes: &[u8], f: impl FnOnce(&mut serde_json::Value)) -> Vec<u8> {
    let mut v: serde_json::Value = serde_json::from_slice(bytes).unwrap();
    f(&mut v);
    serde_json::to_vec(&v).unwrap()
}

#[test]
fn every_bad_input_fails_with_one_line_and_leaves_nothing() {
    let tmp = tiny_inspection_checkpoint();
    let dir = tmp.path();
    let mut failures = Vec::new();
    let mut cases = 0usize;
    let mut fail = |args: &[&str], what: &str, failures: &mut Vec<String>| {
        cases += 1;
        expect_failure(dir, args, what, failures);
    };

    // --- Episodes: truncated, flipped, non-finite, wrong shapes and types (view, render).
    let episode = std::fs::read(dir.join("data/0.json")).unwrap();
    let mut bad_episodes: Vec<(String, Vec<u8>)> = Vec::new();
    for f in [0.1, 0.5, 0.9, 0.999] {
        bad_episodes.push((format!("truncated at {f}"), truncated(&episode, f)));
    }
    // Flips in the JSON's structure (its first brace, colon and comma) always break it.
    let structural = [
        0,
        episode.iter().position(|&c| c == b':').unwrap(),
        episode.iter().position(|&c| c == b',').unwrap(),
    ];
    for at in structural {
        let mut b = episode.clone();
        b[at] ^= 0x5a;
        bad_episodes.push((format!("bit flip at byte {at}"), b));
    }
    let text = String::from_utf8(episode.clone()).unwrap();
    bad_episodes.push((
        "a state of 1e400".into(),
        text.replacen("[", "[1e400,", 3).into_bytes(),
    ));
    let with = |f: fn(&mut serde_json::Value)| json_edit(&episode, f);
    bad_episodes.push((
        "a non-finite-sized position".into(),
        with(|v| v["states"][3][0][0] = serde_json::json!(1e300)),
    ));
    bad_episodes.push((
        "a ball missing in frame 3".into(),
        with(|v| {
            v["states"][3].as_array_mut().unwrap().pop();
        }),
    ));
    bad_episodes.push((
        "relations missing".into(),
        with(|v| v["relations"] = serde_json::json!([])),
    ));
    bad_episodes.push((
        "states of the wrong type".into(),
        with(|v| v["states"] = serde_json::json!("x")),
    ));
    bad_episodes.push((
        "a negative radius".into(),
        with(|v| v["radius"] = serde_json::json!(-6.0)),
    ));
    bad_episodes.push((
        "a zero time step".into(),
        with(|v| v["dt_secs"] = serde_json::json!(0.0)),
    ));
    bad_episodes.push((
        "a huge rest length".into(),
        with(|v| v["relations"][0]["param"] = serde_json::json!(1e9)),
    ));
    for (k, (what, bytes)) in bad_episodes.iter().enumerate() {
        let name = format!("ep{k}.json");
        std::fs::write(dir.join(&name), bytes).unwrap();
        fail(
            &["view", "--episode", &name, "--save", "v.rrd"],
            what,
            &mut failures,
        );
        fail(
            &["render", "--episode", &name, "--out", "frames"],
            what,
            &mut failures,
        );
    }

    // --- The reference's HDF5, truncated and with a damaged header.
    if let Some(reference) = common::reference_dir("HDF5 bad-input cases") {
        let h5 = std::fs::read(reference.join("ball/demo/0.h5")).unwrap();
        for (k, bytes) in [truncated(&h5, 0.05), truncated(&h5, 0.5), {
            let mut b = h5.clone();
            b[0] ^= 0xff;
            b
        }]
        .iter()
        .enumerate()
        {
            let name = format!("bad{k}.h5");
            std::fs::write(dir.join(&name), bytes).unwrap();
            fail(
                &["view", "--episode", &name, "--save", "v.rrd"],
                "damaged HDF5",
                &mut failures,
            );
        }
    }

    // --- Checkpoints: damaged weights, wrong dtype, shape or values, bad config values.
    let ck = dir.join("ckpt");
    let perception = std::fs::read(ck.join("perception.safetensors")).unwrap();
    let dynamics = std::fs::read(ck.join("dynamics.safetensors")).unwrap();
    let head = "keypoint_predictor.model.15.weight";
    // (folder, what, whether perception is damaged: then `keypoints` fails too, otherwise
    // only the commands that load inference + dynamics).
    let mut variants: Vec<(String, String, bool)> = Vec::new();
    let mut variant = |name: &str, what: &str, edit: FilesEdit| {
        let perception = !matches!(
            name,
            "inf" | "cfg-prior" | "cfg-hidden" | "cfg-history" | "cfg-refine" | "nodyn"
        );
        variants.push((
            checkpoint_variant(dir, &ck, name, edit),
            what.to_string(),
            perception,
        ));
    };
    for (k, f) in [0.01, 0.3, 0.97].into_iter().enumerate() {
        let t = truncated(&perception, f);
        variant(
            &format!("cut{k}"),
            "truncated perception weights",
            Box::new(move |m| {
                m.insert("perception.safetensors".into(), t);
            }),
        );
    }
    let mut flipped = perception.clone();
    flipped[3] ^= 0x40;
    variant(
        "flip",
        "perception header bit flip",
        Box::new(move |m| {
            m.insert("perception.safetensors".into(), flipped);
        }),
    );
    let f16 = retensor(&perception, head, |_, shape, data| {
        let half: Vec<u8> = data
            .chunks(4)
            .flat_map(|c| {
                let v = f32::from_le_bytes([c[0], c[1], c[2], c[3]]);
                half_bits(v).to_le_bytes()
            })
            .collect();
        (safetensors::Dtype::F16, shape, half)
    });
    variant(
        "f16",
        "a weight stored as f16",
        Box::new(move |m| {
            m.insert("perception.safetensors".into(), f16);
        }),
    );
    let reshaped = retensor(&perception, head, |d, mut shape, data| {
        shape.swap(0, 1);
        (d, shape, data)
    });
    variant(
        "shape",
        "a weight of the wrong shape",
        Box::new(move |m| {
            m.insert("perception.safetensors".into(), reshaped);
        }),
    );
    let nan = retensor(&perception, head, |d, shape, mut data| {
        data[..4].copy_from_slice(&f32::NAN.to_le_bytes());
        (d, shape, data)
    });
    variant(
        "nan",
        "a NaN weight",
        Box::new(move |m| {
            m.insert("perception.safetensors".into(), nan);
        }),
    );
    let dyn_name = safetensors::SafeTensors::deserialize(&dynamics)
        .unwrap()
        .names()
        .into_iter()
        .next()
        .unwrap()
        .to_string();
    let inf = retensor(&dynamics, &dyn_name, |d, shape, mut data| {
        data[..4].copy_from_slice(&f32::INFINITY.to_le_bytes());
        (d, shape, data)
    });
    variant(
        "inf",
        "an infinite dynamics weight",
        Box::new(move |m| {
            m.insert("dynamics.safetensors".into(), inf);
        }),
    );
    let config = std::fs::read(ck.join("config.json")).unwrap();
    let cut_config = truncated(&config, 0.5);
    variant(
        "cfgcut",
        "a truncated config.json",
        Box::new(move |m| {
            m.insert("config.json".into(), cut_config);
        }),
    );
    let config_cases: [(&str, &str, JsonEdit); 6] = [
        ("cfg-invstd", "inv_std -1", |v| {
            v["perception"]["architecture"]["inv_std"] = serde_json::json!(-1.0)
        }),
        ("cfg-prior", "a prior that sums to 1.1", |v| {
            v["dynamics"]["architecture"]["prior"] = serde_json::json!([0.5, 0.3, 0.3])
        }),
        ("cfg-hidden", "hidden 0", |v| {
            v["dynamics"]["architecture"]["dynamics"]["hidden"] = serde_json::json!(0)
        }),
        ("cfg-history", "history 1", |v| {
            v["dynamics"]["architecture"]["dynamics"]["history"] = serde_json::json!(1)
        }),
        ("cfg-refine", "refinement rollout 0", |v| {
            v["dynamics"]["architecture"]["refine"] =
                serde_json::json!({"rollout": 0, "sweeps": 1, "stride": 1})
        }),
        ("cfg-keypoints", "keypoints 1000", |v| {
            v["perception"]["architecture"]["num_keypoints"] = serde_json::json!(1000)
        }),
    ];
    for (name, what, f) in config_cases {
        let c = json_edit(&config, f);
        variant(
            name,
            what,
            Box::new(move |m| {
                m.insert("config.json".into(), c);
            }),
        );
    }
    variant(
        "nodyn",
        "no dynamics weights",
        Box::new(|m| {
            m.remove("dynamics.safetensors");
        }),
    );
    for (name, what, perception) in &variants {
        let c = name.as_str();
        if *perception {
            fail(
                &[
                    "keypoints",
                    "--checkpoint",
                    c,
                    "--video",
                    "data/0",
                    "--json",
                    "k.json",
                ],
                what,
                &mut failures,
            );
        }
        fail(
            &[
                "rollout",
                "--checkpoint",
                c,
                "--video",
                "data/0",
                "--observe",
                "0..20",
                "--save",
                "r.rrd",
                "--json",
                "r.json",
            ],
            what,
            &mut failures,
        );
    }
    // A corrupt baseline is not an absent one.
    let cut_base = truncated(
        &std::fs::read(ck.join("baseline.safetensors")).unwrap(),
        0.5,
    );
    let c = checkpoint_variant(dir, &ck, "cutbase", move |m| {
        m.insert("baseline.safetensors".into(), cut_base);
    });
    fail(
        &[
            "rollout",
            "--checkpoint",
            &c,
            "--video",
            "data/0",
            "--observe",
            "0..20",
            "--json",
            "r.json",
        ],
        "a truncated baseline",
        &mut failures,
    );

    // --- Out-of-range and malformed flags, before any work.
    let sim = [
        "--checkpoint",
        "ckpt",
        "--simulate",
        "--balls",
        "3",
        "--sim-frames",
        "40",
        "--size",
        "32",
    ];
    let flag_cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["simulate", "--out", "o", "--size", "0"], "size 0"),
        (vec!["simulate", "--out", "o", "--size", "1"], "size 1"),
        (
            vec!["simulate", "--out", "o", "--size", "100000"],
            "size 100000",
        ),
        (
            vec!["simulate", "--out", "o", "--episodes", "0"],
            "0 episodes",
        ),
        (vec!["simulate", "--out", "o", "--frames", "0"], "0 frames"),
        (vec!["simulate", "--out", "o", "--balls", "1"], "1 ball"),
        (
            vec!["simulate", "--out", "o", "--balls", "500"],
            "500 balls",
        ),
        (
            vec!["simulate", "--out", "o", "--stiffness", "nan"],
            "stiffness NaN",
        ),
        (
            vec!["simulate", "--out", "o", "--stiffness", "inf"],
            "stiffness inf",
        ),
        (
            vec!["simulate", "--out", "o", "--valid-fraction", "1"],
            "valid fraction 1",
        ),
        (
            vec!["simulate", "--out", "o", "--rest-range", "5,1e9"],
            "rest range to 1e9",
        ),
        (
            vec!["simulate", "--out", "o", "--rest-range", "nan,10"],
            "rest range NaN",
        ),
        (
            vec!["simulate", "--out", "o", "--relation-probs", "0.5,0.5,0.5"],
            "probabilities summing to 1.5",
        ),
        (
            vec!["simulate", "--env", "cloth", "--out", "o", "--size", "5000"],
            "cloth size 5000",
        ),
        (
            vec![
                "render",
                "--episode",
                "data/0.json",
                "--out",
                "o",
                "--size",
                "0",
            ],
            "render size 0",
        ),
        (
            vec![
                "view",
                "--episode",
                "data/0.json",
                "--size",
                "0",
                "--save",
                "v.rrd",
            ],
            "view size 0",
        ),
        (
            vec![
                "view",
                "--episode",
                "data/0.json",
                "--size",
                "99999",
                "--save",
                "v.rrd",
            ],
            "view size 99999",
        ),
        (
            vec![
                "train",
                "perception",
                "--data",
                "data",
                "--out",
                "t",
                "--batch",
                "0",
            ],
            "batch 0",
        ),
        (
            vec![
                "train",
                "perception",
                "--data",
                "data",
                "--out",
                "t",
                "--lr",
                "0",
            ],
            "lr 0",
        ),
        (
            vec![
                "train",
                "perception",
                "--data",
                "data",
                "--out",
                "t",
                "--lr",
                "nan",
            ],
            "lr NaN",
        ),
        (
            vec![
                "train",
                "perception",
                "--data",
                "data",
                "--out",
                "t",
                "--steps",
                "0",
            ],
            "0 steps",
        ),
        (
            vec![
                "train",
                "perception",
                "--data",
                "data",
                "--out",
                "t",
                "--image-size",
                "62",
            ],
            "image size not a multiple of 4",
        ),
        (
            vec![
                "train", "dynamics", "--data", "data", "--out", "t", "--prior", "0.5,0.6",
            ],
            "a prior summing to 1.1",
        ),
        (
            vec![
                "train", "dynamics", "--data", "data", "--out", "t", "--prior", "nan,1",
            ],
            "a NaN prior",
        ),
        (
            vec![
                "train",
                "dynamics",
                "--data",
                "data",
                "--out",
                "t",
                "--param-offset",
                "-1",
            ],
            "a negative offset",
        ),
        (
            vec![
                "train", "dynamics", "--data", "data", "--out", "t", "--hidden", "0",
            ],
            "hidden 0",
        ),
        (
            vec![
                "eval",
                "--checkpoint",
                "ckpt",
                "--data",
                "data",
                "--frames",
                "0",
            ],
            "eval 0 frames",
        ),
        (vec!["bench", "simulate", "--sizes", "0"], "bench size 0"),
    ];
    for (args, what) in &flag_cases {
        fail(args, what, &mut failures);
    }
    let inspect_cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--steps", "0"], "0 steps"),
        (vec!["--history", "1"], "history 1"),
        (vec!["--observe", "0..1"], "1 observed frame"),
        (vec!["--observe", "30..10"], "an empty range"),
        (vec!["--observe", "x..y"], "a malformed range"),
        (vec!["--size", "1"], "frames of 1 pixel"),
        (vec!["--balls", "1"], "1 ball"),
        (vec!["--sim-frames", "0"], "0 frames"),
    ];
    for (extra, what) in &inspect_cases {
        let args: Vec<&str> = ["rollout"]
            .iter()
            .chain(&sim)
            .chain(extra)
            .chain(&["--save", "r.rrd"])
            .copied()
            .collect();
        fail(&args, what, &mut failures);
    }
    for edit in [
        "1-0=spring:rest=1e9",
        "1-0=spring:rest=nan",
        "1-0=spring:rest=-3",
        "1-0=rod:length=inf",
        "2-2=none",
        "9-0=rod",
        "1-0=glue",
        "1-0",
    ] {
        let args: Vec<&str> = ["counterfactual"]
            .iter()
            .chain(&sim)
            .chain(&["--edit", edit, "--save", "c.rrd"])
            .copied()
            .collect();
        fail(&args, &format!("edit {edit}"), &mut failures);
    }
    let figure_cases: Vec<(Vec<&str>, &str)> = vec![
        (vec!["--scale", "0"], "scale 0"),
        (vec!["--scale", "1000"], "scale 1000"),
        (vec!["--fps", "0"], "fps 0"),
        (vec!["--cell", "1"], "cell 1"),
        (vec!["--at", "0"], "step 0"),
        (vec!["--at", "999"], "a step beyond the horizon"),
    ];
    for (extra, what) in &figure_cases {
        let args: Vec<&str> = ["figure", "dynamics"]
            .iter()
            .chain(&sim)
            .chain(extra)
            .chain(&["--out", "f.png"])
            .copied()
            .collect();
        fail(&args, what, &mut failures);
    }

    // --- Hostile paths.
    std::fs::write(dir.join("a_file"), b"x").unwrap();
    std::fs::create_dir(dir.join("empty_dir")).unwrap();
    let path_cases: Vec<(Vec<&str>, &str)> = vec![
        (
            vec![
                "simulate",
                "--out",
                "a_file",
                "--episodes",
                "1",
                "--frames",
                "5",
            ],
            "an output folder that is a file",
        ),
        (
            vec!["simulate", "--out", "", "--episodes", "1", "--frames", "5"],
            "an empty output path",
        ),
        (
            vec![
                "simulate",
                "--out",
                "/proc/vcdn-out",
                "--episodes",
                "1",
                "--frames",
                "5",
            ],
            "an unwritable output",
        ),
        (
            vec![
                "view",
                "--episode",
                "data/0.json",
                "--save",
                "no/such/dir/v.rrd",
            ],
            "a recording in a missing folder",
        ),
        (
            vec![
                "keypoints",
                "--checkpoint",
                "ckpt",
                "--video",
                "data/0",
                "--json",
                "empty_dir",
            ],
            "JSON onto a folder",
        ),
        (
            vec!["keypoints", "--checkpoint", "ckpt", "--video", "empty_dir"],
            "a folder without frames",
        ),
        (
            vec!["keypoints", "--checkpoint", "ckpt", "--video", "/dev/null"],
            "/dev/null as a video",
        ),
        (
            vec!["keypoints", "--checkpoint", "ckpt", "--video", "no\nsuch"],
            "a path with a newline",
        ),
        (
            vec!["view", "--episode", "data", "--save", "v.rrd"],
            "a folder as an episode",
        ),
        (
            vec!["rollout", "--checkpoint", "a_file", "--video", "data/0"],
            "a file as a checkpoint folder",
        ),
        (
            vec![
                "session",
                "--checkpoint",
                "ckpt",
                "--video",
                "data/0",
                "--observe",
                "0..20",
                "--script",
                "no_such_script",
            ],
            "a missing script",
        ),
    ];
    for (args, what) in &path_cases {
        fail(args, what, &mut failures);
    }

    eprintln!("{cases} bad-input cases");
    assert!(cases >= 100, "the corpus shrank to {cases} cases");
    assert!(
        failures.is_empty(),
        "{} of {cases} cases did not fail cleanly:\n{}",
        failures.len(),
        failures.join("\n")
    );
    // The valid inputs the corpus was made from still work.
    ok(&run_in(
        dir,
        &["view", "--episode", "data/0.json", "--save", "v.rrd"],
    ));
}

/// IEEE half-precision bits of `v` (round toward zero; enough for a wrong-dtype file).
fn half_bits(v: f32) -> u16 {
    let b = v.to_bits();
    let sign = ((b >> 16) & 0x8000) as u16;
    let exp = ((b >> 23) & 0xff) as i32 - 127 + 15;
    let mant = ((b >> 13) & 0x3ff) as u16;
    match exp {
        e if e <= 0 => sign,
        e if e >= 31 => sign | 0x7c00,
        e => sign | ((e as u16) << 10) | mant,
    }
}
