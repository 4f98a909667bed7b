//! What a person sees in the viewer, checked on the decoded recordings: one view per branch
//! (re-sent as a session adds branches), a bounded number of drawn text labels per view and
//! none on relations, graph views whose nodes are spread apart in the same places for the
//! inferred and the true graph, and lean keypoint recordings.

mod common;

use common::{ok, read_layouts, run_in, view_includes, Layouts, ViewInfo};

/// The 2-D views of the last blueprint sent.
fn spatial_views(layouts: &Layouts) -> Vec<ViewInfo> {
    layouts
        .blueprints
        .last()
        .expect("a blueprint")
        .iter()
        .filter(|v| v.class == "2D")
        .cloned()
        .collect()
}

/// Asserts each branch's entities appear in exactly one 2-D view, and every view shows the
/// frame.
fn assert_one_view_per_branch(layouts: &Layouts, branches: &[&str]) {
    let views = spatial_views(layouts);
    assert_eq!(views.len(), branches.len(), "{views:?}");
    for b in branches {
        let root = format!("/world/rollout/{b}/predicted");
        let holding: Vec<&ViewInfo> = views.iter().filter(|v| view_includes(v, &root)).collect();
        assert_eq!(holding.len(), 1, "{b} in {holding:?}");
        assert!(holding[0].name.starts_with(b), "{:?}", holding[0]);
    }
    for v in &views {
        assert!(view_includes(v, "/world/frame"), "{v:?}");
    }
}

/// Asserts no default 2-D view draws more than `max` text labels, and no relation draws one.
fn assert_labels_bounded(layouts: &Layouts, max: usize) {
    assert!(
        layouts
            .drawn_labels
            .keys()
            .any(|e| e.ends_with("/keypoints")),
        "keypoint ids are not drawn: {:?}",
        layouts.drawn_labels
    );
    for (entity, n) in &layouts.drawn_labels {
        assert!(
            !(entity.contains("/inferred/")
                || entity.contains("/graph/spring")
                || entity.contains("/graph/rod")
                || entity.contains("/relations/")),
            "relation labels drawn at {entity} ({n})"
        );
    }
    for v in spatial_views(layouts) {
        let drawn: usize = layouts
            .drawn_labels
            .iter()
            .filter(|(e, _)| view_includes(&v, e))
            .map(|(_, n)| n)
            .sum();
        assert!(
            drawn <= max,
            "{} draws {drawn} labels: {:?}",
            v.name,
            layouts.drawn_labels
        );
    }
}

/// Asserts the graph views' nodes are at least `gap` units apart and the keypoints sit in
/// the same places in the inferred and the true graph.
fn assert_graphs_spread(layouts: &Layouts, nodes: usize, gap: f32) {
    let inferred = &layouts.graph_positions["/graph/inferred"];
    let truth = &layouts.graph_positions["/graph/true"];
    assert_eq!(inferred[..nodes], truth[..nodes]);
    for pts in [inferred, truth] {
        for (a, p) in pts.iter().enumerate() {
            for q in &pts[a + 1..] {
                let d = (p[0] - q[0]).hypot(p[1] - q[1]);
                assert!(d >= gap, "nodes {p:?} and {q:?} only {d} apart");
            }
        }
    }
}

#[test]
fn the_demo_shows_each_branch_in_its_own_view_with_few_labels() {
    let dir = tempfile::tempdir().unwrap();
    ok(&run_in(
        dir.path(),
        &["demo", "--seed", "3", "--out", "demo.rrd"],
    ));
    let layouts = read_layouts(&dir.path().join("demo.rrd"));
    assert_one_view_per_branch(&layouts, &["factual", "counterfactual"]);
    // Five keypoint ids while observing, five predicted ones after: never both at once.
    assert_labels_bounded(&layouts, 10);
    assert_graphs_spread(&layouts, 5, 30.0);
    // The divergence from the factual prediction is a time series of the counterfactual.
    assert!(layouts
        .components
        .contains_key("/plots/divergence/counterfactual"));
    for doc in ["/info/legend", "/info/graph", "/info/branches"] {
        assert!(layouts.components.contains_key(doc), "{doc} missing");
    }
}

#[test]
fn a_session_resends_its_layout_with_a_view_per_new_branch() {
    let dir = tempfile::tempdir().unwrap();
    std::fs::write(
        dir.path().join("s.txt"),
        "remove 1-0\nreroll 5\nset 2-1 rod length=40\nreroll 5\nbranches\n",
    )
    .unwrap();
    let out = ok(&run_in(
        dir.path(),
        &[
            "session",
            "--simulate",
            "--seed",
            "4",
            "--steps",
            "5",
            "--script",
            "s.txt",
            "--save",
            "s.rrd",
        ],
    ));
    // The printed tables: errors with the divergence, and the branch list.
    assert!(
        out.contains("| step | branch_2 | branch_2 moved |"),
        "{out}"
    );
    assert!(
        out.contains("| branch_2 | 1-0=none, 2-1=rod:length=40 |"),
        "{out}"
    );
    assert!(out.contains("| factual | - |"), "{out}");
    let layouts = read_layouts(&dir.path().join("s.rrd"));
    // One layout when the session opens, one more per re-roll, each with one more view.
    let counts: Vec<usize> = layouts
        .blueprints
        .iter()
        .map(|b| b.iter().filter(|v| v.class == "2D").count())
        .collect();
    assert_eq!(counts.last(), Some(&3), "{counts:?}");
    assert!(counts.windows(2).all(|w| w[1] >= w[0]), "{counts:?}");
    assert!(
        counts.contains(&2),
        "no layout for the first re-roll: {counts:?}"
    );
    assert_one_view_per_branch(&layouts, &["factual", "branch_1", "branch_2"]);
    assert_labels_bounded(&layouts, 10);
    assert_graphs_spread(&layouts, 5, 30.0);
}

#[test]
fn keypoint_recordings_log_the_frame_files_not_decoded_pixels() {
    let dir = tempfile::tempdir().unwrap();
    ok(&run_in(
        dir.path(),
        &[
            "simulate",
            "--episodes",
            "1",
            "--frames",
            "30",
            "--seed",
            "2",
            "--out",
            "data",
        ],
    ));
    ok(&run_in(
        dir.path(),
        &["keypoints", "--video", "data/0", "--save", "k.rrd"],
    ));
    let layouts = read_layouts(&dir.path().join("k.rrd"));
    let frame = &layouts.components["/world/frame"];
    assert!(frame.contains("EncodedImage:blob"), "{frame:?}");
    assert!(!frame.contains("Image:buffer"), "{frame:?}");
    assert!(layouts.components["/world/heatmaps"].contains("EncodedImage:blob"));
    assert!(layouts.components["/reconstruction"].contains("EncodedImage:blob"));
    // The recording is smaller than the frames decoded to raw RGB would be alone.
    let frames: u64 = std::fs::read_dir(dir.path().join("data/0"))
        .unwrap()
        .map(|e| e.unwrap().metadata().unwrap().len())
        .sum();
    let raw = 30 * 110 * 110 * 3;
    let size = std::fs::metadata(dir.path().join("k.rrd")).unwrap().len();
    assert!(
        size < raw,
        "{size} bytes against {raw} of raw frames ({frames} of files)"
    );
    // Keypoint ids are the only labels drawn.
    assert_labels_bounded(&layouts, 5);
}

#[test]
fn a_video_files_frames_go_in_as_images_under_the_heatmaps() {
    if std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_err()
    {
        eprintln!("NOTICE: skipping the video-file check: ffmpeg is not installed");
        return;
    }
    let dir = tempfile::tempdir().unwrap();
    ok(&run_in(
        dir.path(),
        &[
            "simulate",
            "--episodes",
            "1",
            "--frames",
            "30",
            "--seed",
            "2",
            "--out",
            "data",
        ],
    ));
    let enc = std::process::Command::new("ffmpeg")
        .args(["-v", "error", "-framerate", "25", "-i", "data/0/fig_%d.png"])
        .args(["-c:v", "libx264", "-pix_fmt", "yuv420p", "v.mp4"])
        .current_dir(dir.path())
        .output()
        .unwrap();
    assert!(
        enc.status.success(),
        "{}",
        String::from_utf8_lossy(&enc.stderr)
    );
    ok(&run_in(
        dir.path(),
        &["keypoints", "--video", "v.mp4", "--save", "v.rrd"],
    ));
    let layouts = read_layouts(&dir.path().join("v.rrd"));
    // Not a video asset: the viewer draws a video frame black under the heatmaps' layer.
    let frame = &layouts.components["/world/frame"];
    assert!(frame.contains("EncodedImage:blob"), "{frame:?}");
    assert!(!frame.contains("AssetVideo:blob"), "{frame:?}");
    assert!(layouts.components["/world/heatmaps"].contains("EncodedImage:draw_order"));
    // JPEG frames: well under the raw frames' bytes (110 x 110 x 3 each).
    let rrd = std::fs::metadata(dir.path().join("v.rrd")).unwrap().len();
    assert!(rrd < 30 * 20_000, "{rrd} bytes for 30 frames");
}
