//! Ground-truth recordings: what `simulate --save` and `view --save` write.

mod common;

use common::{read_rrd, run_in};
use vcdn::viz::paths;

fn assert_ground_truth_tree(rrd: &common::RrdContents, with_frames: bool) {
    let mut expected = vec![
        paths::BALLS.to_string(),
        paths::TRAILS.to_string(),
        paths::GRAPH_TRUE.to_string(),
        paths::INFO_RELATIONS.to_string(),
        paths::INFO_EPISODE.to_string(),
        paths::speed(0),
        paths::speed(4),
    ];
    if with_frames {
        expected.push(paths::FRAME.to_string());
    }
    for path in expected {
        assert!(
            rrd.entity_paths.contains(&format!("/{path}")),
            "missing /{path} in {:?}",
            rrd.entity_paths
        );
    }
    assert!(
        rrd.entity_paths
            .contains(&format!("/{}", paths::RELATIONS_SPRING))
            || rrd
                .entity_paths
                .contains(&format!("/{}", paths::RELATIONS_ROD)),
        "no relation overlay in {:?}",
        rrd.entity_paths
    );
    assert!(
        rrd.timelines.contains(paths::TIMELINE_FRAME)
            && rrd.timelines.contains(paths::TIMELINE_SIM_TIME)
    );
    assert!(rrd.has_blueprint, "recording carries no blueprint");
}

#[test]
fn simulate_save_records_the_documented_entity_tree() {
    let dir = tempfile::tempdir().unwrap();
    let out = run_in(
        dir.path(),
        &[
            "simulate",
            "--episodes",
            "2",
            "--frames",
            "30",
            "--size",
            "64",
            "--seed",
            "2",
            "--out",
            "data",
            "--record-episode",
            "1",
            "--save",
            "gt.rrd",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let rrd = read_rrd(&dir.path().join("gt.rrd"));
    assert_ground_truth_tree(&rrd, true);
    // No temporary recording is left beside it.
    assert!(std::fs::read_dir(dir.path()).unwrap().all(|e| !e
        .unwrap()
        .file_name()
        .to_string_lossy()
        .contains("partial")));
}

#[test]
fn view_records_reference_episodes_with_and_without_frames() {
    let Some(reference) = common::reference_dir("view of a reference episode") else {
        return;
    };
    let dir = tempfile::tempdir().unwrap();
    // The reference JSON has its frame folder beside it; the HDF5 copy elsewhere has none.
    let json = reference.join("ball/demo/3.json");
    let out = run_in(
        dir.path(),
        &[
            "view",
            "--episode",
            json.to_str().unwrap(),
            "--save",
            "ref.rrd",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_ground_truth_tree(&read_rrd(&dir.path().join("ref.rrd")), true);
    std::fs::copy(reference.join("ball/demo/3.h5"), dir.path().join("3.h5")).unwrap();
    let out = run_in(
        dir.path(),
        &[
            "view",
            "--episode",
            "3.h5",
            "--size",
            "64",
            "--save",
            "h5.rrd",
        ],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert_ground_truth_tree(&read_rrd(&dir.path().join("h5.rrd")), true);
    std::fs::remove_file(dir.path().join("3.h5")).unwrap();
}

#[test]
fn a_recording_into_a_missing_folder_fails_cleanly() {
    let dir = tempfile::tempdir().unwrap();
    assert!(run_in(
        dir.path(),
        &["simulate", "--frames", "5", "--size", "32", "--out", "data"]
    )
    .status
    .success());
    let out = run_in(
        dir.path(),
        &[
            "view",
            "--episode",
            "data/0.json",
            "--save",
            "nowhere/x.rrd",
        ],
    );
    common::assert_clean_failure(&out, "nowhere");
}
