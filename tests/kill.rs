//! Killing a run at any point leaves nothing half-written once one normal run follows:
//! SIGTERM and SIGKILL at (seeded) random moments of `simulate`, `train perception` and
//! `rollout --save` (and SIGTERM in `train dynamics`). SIGTERM stops cleanly (training writes
//! its final checkpoint) and exits with 143; a SIGKILL's staging is removed by the next run
//! into the same destination.

mod common;

use std::path::Path;
use std::process::{Child, Command};
use std::time::Duration;

use rand::{Rng, SeedableRng};

/// The hidden staging files and folders (`.NAME.partial-PID`) under `dir`.
fn staging(dir: &Path) -> Vec<String> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            if name.contains(".partial-") {
                out.push(p.display().to_string());
            }
            if p.is_dir() {
                stack.push(p);
            }
        }
    }
    out
}

fn spawn(dir: &Path, args: &[&str]) -> Child {
    Command::new(assert_cmd::cargo::cargo_bin("vcdn"))
        .current_dir(dir)
        .args(args)
        .stdout(std::process::Stdio::null())
        .stderr(std::process::Stdio::null())
        .spawn()
        .expect("vcdn starts")
}

/// Runs `args`, sends `signal` after `delay`, and returns the exit code (None: killed by the
/// signal itself).
fn kill_after(dir: &Path, args: &[&str], delay: Duration, signal: i32) -> Option<i32> {
    let mut child = spawn(dir, args);
    std::thread::sleep(delay);
    // SAFETY: signalling a child process this test started.
    unsafe {
        libc::kill(child.id() as libc::pid_t, signal);
    }
    child.wait().expect("vcdn exits").code()
}

/// After SIGTERM, the process stopped cleanly (143) or had already finished (0).
fn assert_terminated(code: Option<i32>, what: &str) {
    assert!(
        matches!(code, Some(143) | Some(0)),
        "{what}: SIGTERM gave exit {code:?}, expected 143 (or 0 when it finished first)"
    );
}

#[test]
fn killed_simulations_leave_nothing_after_the_next_run() {
    let tmp = tempfile::tempdir().unwrap();
    let dir = tmp.path();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let args = [
        "simulate",
        "--episodes",
        "40",
        "--frames",
        "150",
        "--size",
        "64",
        "--out",
        "data",
        "--overwrite",
    ];
    for round in 0..4 {
        let delay = Duration::from_millis(rng.random_range(30..400));
        let signal = if round % 2 == 0 {
            libc::SIGTERM
        } else {
            libc::SIGKILL
        };
        let code = kill_after(dir, &args, delay, signal);
        if signal == libc::SIGTERM {
            assert_terminated(code, "simulate");
            assert!(staging(dir).is_empty(), "SIGTERM left {:?}", staging(dir));
        }
        common::ok(&common::run_in(dir, &args));
        assert!(staging(dir).is_empty(), "round {round}: {:?}", staging(dir));
        assert!(dir.join("data/manifest.json").is_file());
        assert_eq!(std::fs::read_dir(dir.join("data")).unwrap().count(), 81);
    }
}

#[test]
fn killed_training_keeps_a_loadable_checkpoint() {
    let tmp = common::tiny_inspection_checkpoint();
    let dir = tmp.path();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(2);
    let train = |extra: &[&'static str]| -> Vec<&'static str> {
        let mut a = vec![
            "train",
            "perception",
            "--data",
            "data",
            "--out",
            "kp",
            "--steps",
            "300",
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
            "3",
            "--valid-pairs",
            "2",
        ];
        a.extend_from_slice(extra);
        a
    };
    let load = |what: &str| {
        let ck = vcdn::model::checkpoint::Checkpoint::Folder(dir.join("kp"));
        vcdn::model::checkpoint::load_perception(&ck, &candle_core::Device::Cpu)
            .unwrap_or_else(|e| panic!("{what}: the checkpoint does not load: {e}"));
    };
    for round in 0..4 {
        let _ = std::fs::remove_dir_all(dir.join("kp"));
        let delay = Duration::from_millis(rng.random_range(200..1500));
        let signal = if round % 2 == 0 {
            libc::SIGTERM
        } else {
            libc::SIGKILL
        };
        let code = kill_after(dir, &train(&[]), delay, signal);
        let started = dir.join("kp/perception.safetensors").is_file();
        if signal == libc::SIGTERM {
            assert_terminated(code, "train perception");
            assert!(staging(dir).is_empty(), "SIGTERM left {:?}", staging(dir));
            if started {
                load("after SIGTERM");
            }
        }
        // The normal run after the kill: a resume of what was saved, or a fresh run.
        let finished = code == Some(0);
        if !finished {
            let args = if started {
                train(&["--resume"])
            } else {
                train(&[])
            };
            common::ok(&common::run_in(dir, &args));
        }
        assert!(staging(dir).is_empty(), "round {round}: {:?}", staging(dir));
        load("after the next run");
    }
}

#[test]
fn sigterm_during_dynamics_validation_saves_the_steps_done() {
    // Validating every step, the signal lands in a validation (or a save) nearly every time:
    // the run must still write its final checkpoint, not stop with the error of the graph
    // refinement the signal also interrupted.
    let tmp = common::tiny_inspection_checkpoint();
    let dir = tmp.path();
    let mut args = vec![
        "train",
        "dynamics",
        "--data",
        "data",
        "--out",
        "dyn",
        "--keypoints",
        "ground-truth",
        "--steps",
        "1000000",
        "--valid-every",
        "1",
        "--checkpoint-every",
        "0",
    ];
    args.extend_from_slice(&common::TINY_DYNAMICS);
    let code = kill_after(dir, &args, Duration::from_millis(2500), libc::SIGTERM);
    assert_eq!(code, Some(143), "train dynamics after SIGTERM");
    assert!(staging(dir).is_empty(), "SIGTERM left {:?}", staging(dir));
    let cfg: serde_json::Value =
        serde_json::from_slice(&std::fs::read(dir.join("dyn/config.json")).unwrap()).unwrap();
    let summary = &cfg["dynamics"]["summary"];
    assert_eq!(summary["interrupted"], true, "{summary}");
    assert!(summary["steps_done"].as_u64().unwrap() > 0, "{summary}");
    let ck = vcdn::model::checkpoint::Checkpoint::Folder(dir.join("dyn"));
    let full = vcdn::model::discovery::Variant::Full;
    vcdn::model::discovery::load_causal(&ck, full, &candle_core::Device::Cpu)
        .unwrap_or_else(|e| panic!("the checkpoint does not load after SIGTERM: {e}"));
}

#[test]
fn killed_recordings_leave_nothing_after_the_next_run() {
    let tmp = common::tiny_inspection_checkpoint();
    let dir = tmp.path();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let args = [
        "rollout",
        "--checkpoint",
        "ckpt",
        "--simulate",
        "--balls",
        "3",
        "--sim-frames",
        "400",
        "--size",
        "32",
        "--observe",
        "0..300",
        "--steps",
        "90",
        "--save",
        "r.rrd",
    ];
    for round in 0..4 {
        let _ = std::fs::remove_file(dir.join("r.rrd"));
        let delay = Duration::from_millis(rng.random_range(100..1200));
        let signal = if round % 2 == 0 {
            libc::SIGTERM
        } else {
            libc::SIGKILL
        };
        let code = kill_after(dir, &args, delay, signal);
        if signal == libc::SIGTERM {
            assert!(
                matches!(code, Some(143) | Some(0)),
                "rollout: SIGTERM gave exit {code:?}"
            );
            assert!(staging(dir).is_empty(), "SIGTERM left {:?}", staging(dir));
        }
        common::ok(&common::run_in(dir, &args));
        assert!(staging(dir).is_empty(), "round {round}: {:?}", staging(dir));
        assert!(common::read_rrd(&dir.join("r.rrd")).has_blueprint);
    }
}
