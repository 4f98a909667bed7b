//! Shared test harness: the real binary in a fresh temporary directory, and the reference data.
#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::Output;

/// The `vcdn` binary under test.
pub fn vcdn() -> assert_cmd::Command {
    assert_cmd::Command::cargo_bin("vcdn").expect("vcdn binary is built")
}

/// Runs `vcdn args...` in `dir` and returns its output.
pub fn run_in(dir: &Path, args: &[&str]) -> Output {
    vcdn()
        .current_dir(dir)
        .args(args)
        .output()
        .expect("vcdn runs")
}

/// Asserts a failed run printed exactly one `error:` line and no panic.
pub fn assert_clean_failure(out: &Output, needle: &str) {
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "expected failure, got success; stderr: {stderr}"
    );
    assert!(!stderr.contains("panicked"), "panicked: {stderr}");
    let lines: Vec<&str> = stderr.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "expected one error line, got: {stderr}");
    assert!(lines[0].starts_with("error:"), "{stderr}");
    assert!(
        lines[0].to_lowercase().contains(&needle.to_lowercase()),
        "error line should mention '{needle}': {stderr}"
    );
}

/// `../shared/reference` beside the checkout, or `None` with a printed notice; under CI
/// (`CI=true`) its absence fails the test instead, so that a CI run never passes by skipping.
pub fn reference_dir(what: &str) -> Option<PathBuf> {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../shared/reference");
    if dir.is_dir() {
        Some(dir)
    } else if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("{what}: ../shared/reference is absent, and CI=true requires it");
    } else {
        eprintln!("NOTICE: skipping {what}: ../shared/reference is absent");
        None
    }
}

/// Every file under `dir` with its bytes, by relative path.
pub fn tree_bytes(dir: &Path) -> std::collections::BTreeMap<PathBuf, Vec<u8>> {
    let mut out = std::collections::BTreeMap::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap() {
            let p = e.unwrap().path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.insert(
                    p.strip_prefix(dir).unwrap().to_path_buf(),
                    std::fs::read(&p).unwrap(),
                );
            }
        }
    }
    out
}

/// What a recording holds: entity paths and timeline names of its data (not blueprint) chunks.
#[derive(Debug, Default)]
pub struct RrdContents {
    pub entity_paths: std::collections::BTreeSet<String>,
    pub timelines: std::collections::BTreeSet<String>,
    pub num_chunks: usize,
    pub has_blueprint: bool,
}

/// Decodes an `.rrd` file with Rerun's own decoder; where the `rerun` CLI of rerun-sdk is
/// installed (CI installs it), also requires `rerun rrd verify` to pass.
pub fn read_rrd(path: &Path) -> RrdContents {
    match std::process::Command::new("rerun")
        .args(["rrd", "verify"])
        .arg(path)
        .output()
    {
        Ok(out) => assert!(
            out.status.success(),
            "rerun rrd verify failed on {}: {}",
            path.display(),
            String::from_utf8_lossy(&out.stderr)
        ),
        Err(_) => eprintln!(
            "NOTICE: `rerun` CLI not installed; checking {} with the Rust decoder only",
            path.display()
        ),
    }
    let file = std::fs::File::open(path).expect("recording exists");
    let decoder = re_log_encoding::Decoder::<re_log_types::LogMsg>::decode_eager(
        std::io::BufReader::new(file),
    )
    .expect("valid rrd header");
    let mut out = RrdContents::default();
    for msg in decoder {
        let msg = msg.expect("decodable message");
        if let re_log_types::LogMsg::ArrowMsg(store, arrow) = &msg {
            if !store.is_recording() {
                out.has_blueprint = true;
                continue;
            }
            let chunk = re_chunk::Chunk::from_arrow_msg(arrow).expect("decodable chunk");
            out.entity_paths.insert(chunk.entity_path().to_string());
            out.timelines
                .extend(chunk.timelines().keys().map(|t| t.to_string()));
            out.num_chunks += 1;
        }
    }
    out
}

/// One view of a recording's blueprint: its entity in the blueprint store, name, origin and
/// content queries (`+ /world/frame/**`, ...).
#[derive(Debug, Default, Clone)]
pub struct ViewInfo {
    pub name: String,
    pub class: String,
    pub origin: String,
    pub queries: Vec<String>,
}

/// The blueprints of a recording, in the order they were sent, each with its views.
#[derive(Debug, Default)]
pub struct Layouts {
    pub blueprints: Vec<Vec<ViewInfo>>,
    /// Per data entity: the most text labels one of its rows carries that views draw
    /// (labels whose entity's `show_labels` is false are not counted).
    pub drawn_labels: std::collections::BTreeMap<String, usize>,
    /// Per data entity: the node positions of graph views (`GraphNodes`).
    pub graph_positions: std::collections::BTreeMap<String, Vec<[f32; 2]>>,
    /// Per data entity: the components logged to it (`EncodedImage:blob`, ...).
    pub components: std::collections::BTreeMap<String, std::collections::BTreeSet<String>>,
}

fn utf8_values(col: &re_chunk::external::arrow::array::ListArray) -> Vec<Vec<String>> {
    use re_chunk::external::arrow::array::{Array, AsArray};
    (0..col.len())
        .map(|r| {
            if col.is_null(r) {
                return Vec::new();
            }
            let v = col.value(r);
            match v.as_string_opt::<i32>() {
                Some(a) => (0..a.len()).map(|i| a.value(i).to_string()).collect(),
                None => Vec::new(),
            }
        })
        .collect()
}

/// Reads the blueprints and the drawn text labels of an `.rrd` file.
pub fn read_layouts(path: &Path) -> Layouts {
    use re_chunk::external::arrow::array::{Array, AsArray};
    let file = std::fs::File::open(path).expect("recording exists");
    let decoder = re_log_encoding::Decoder::<re_log_types::LogMsg>::decode_eager(
        std::io::BufReader::new(file),
    )
    .expect("valid rrd header");
    // Views by blueprint store, then by view entity.
    let mut stores: Vec<(String, std::collections::BTreeMap<String, ViewInfo>)> = Vec::new();
    let mut labels: std::collections::BTreeMap<String, (usize, bool)> = Default::default();
    let mut out = Layouts::default();
    for msg in decoder {
        let msg = msg.expect("decodable message");
        let re_log_types::LogMsg::ArrowMsg(store, arrow) = &msg else {
            continue;
        };
        let chunk = re_chunk::Chunk::from_arrow_msg(arrow).expect("decodable chunk");
        let entity = chunk.entity_path().to_string();
        if !store.is_recording() {
            let id = format!("{store:?}");
            if stores.last().is_none_or(|(s, _)| *s != id) {
                stores.push((id, Default::default()));
            }
            let views = &mut stores.last_mut().unwrap().1;
            for col in chunk.components().values() {
                let name = col.descriptor.component.to_string();
                let values: Vec<String> = utf8_values(&col.list_array).concat();
                // View contents live in a child entity of the view.
                let view_entity = entity
                    .strip_suffix("/ViewContents")
                    .unwrap_or(&entity)
                    .to_string();
                if !view_entity.starts_with("/view/") {
                    continue;
                }
                let v = views.entry(view_entity).or_default();
                match name.as_str() {
                    "ViewBlueprint:space_origin" => v.origin = values.concat(),
                    "ViewBlueprint:class_identifier" => v.class = values.concat(),
                    "ViewBlueprint:display_name" => v.name = values.concat(),
                    "ViewContents:query" => v.queries = values,
                    _ => {}
                }
            }
            continue;
        }
        for col in chunk.components().values() {
            let name = col.descriptor.component.to_string();
            out.components
                .entry(entity.clone())
                .or_default()
                .insert(name.clone());
            if name.ends_with(":labels") {
                let most = utf8_values(&col.list_array)
                    .iter()
                    .map(Vec::len)
                    .max()
                    .unwrap_or(0);
                let e = labels.entry(entity.clone()).or_insert((0, true));
                e.0 = e.0.max(most);
            } else if name.ends_with(":show_labels") {
                let arr = &col.list_array;
                for r in 0..arr.len() {
                    if let Some(b) = arr.value(r).as_boolean_opt() {
                        if !b.is_empty() && !b.value(0) {
                            labels.entry(entity.clone()).or_insert((0, true)).1 = false;
                        }
                    }
                }
            } else if name == "GraphNodes:positions" {
                let arr = &col.list_array;
                let mut pts = Vec::new();
                for r in 0..arr.len() {
                    let v = arr.value(r);
                    let Some(fixed) = v.as_fixed_size_list_opt() else {
                        continue;
                    };
                    let flat = fixed.values();
                    let f = flat
                        .as_primitive_opt::<re_chunk::external::arrow::datatypes::Float32Type>()
                        .expect("f32 positions");
                    pts = (0..fixed.len())
                        .map(|i| [f.value(2 * i), f.value(2 * i + 1)])
                        .collect();
                }
                out.graph_positions.insert(entity.clone(), pts);
            }
        }
    }
    out.blueprints = stores
        .into_iter()
        .map(|(_, views)| {
            views
                .into_values()
                .filter(|v| !v.class.is_empty())
                .collect()
        })
        .collect();
    out.drawn_labels = labels
        .into_iter()
        .filter(|(_, (_, shown))| *shown)
        .map(|(e, (n, _))| (e, n))
        .collect();
    out
}

/// Whether a view's content queries include `entity` (Rerun's `+ PATH`, `+ PATH/**` and
/// `- ...` rules; the last matching rule wins, as in the viewer).
pub fn view_includes(view: &ViewInfo, entity: &str) -> bool {
    let mut included = false;
    for q in &view.queries {
        for rule in q.lines().map(str::trim).filter(|l| !l.is_empty()) {
            let (plus, pattern) = match rule.split_once(' ') {
                Some(("+", p)) => (true, p.trim()),
                Some(("-", p)) => (false, p.trim()),
                _ => (true, rule),
            };
            let pattern = pattern.replace("$origin", &view.origin);
            let hit = match pattern.strip_suffix("/**") {
                Some(prefix) => entity == prefix || entity.starts_with(&format!("{prefix}/")),
                None => entity == pattern,
            };
            if hit {
                included = plus;
            }
        }
    }
    included
}

/// Asserts a run succeeded and returns its stdout.
pub fn ok(out: &std::process::Output) -> String {
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    String::from_utf8_lossy(&out.stdout).into_owned()
}

/// A temporary folder with `data` (6 simulated 3-ball episodes of 40 frames at 32 px) and a
/// tiny checkpoint `ckpt` (3 keypoints) with inference + dynamics and baseline weights: a
/// fresh copy of a fixture that is built once per `vcdn` binary (see [`tiny_fixture`]).
pub fn tiny_inspection_checkpoint() -> tempfile::TempDir {
    let tmp = tempfile::tempdir().unwrap();
    copy_tree(tiny_fixture(), tmp.path());
    tmp
}

/// The tiny fixture, built at most once per build of the binary: in this test process (a
/// `OnceLock`) and across test binaries (a folder in Cargo's target-tmp directory keyed by
/// the binary's size and modification time, built under a staging name and renamed into
/// place when complete, so that a concurrent or interrupted build never leaves half of it).
pub fn tiny_fixture() -> &'static Path {
    static DIR: std::sync::OnceLock<PathBuf> = std::sync::OnceLock::new();
    DIR.get_or_init(|| {
        let bin = assert_cmd::cargo::cargo_bin("vcdn");
        let meta = std::fs::metadata(&bin).expect("vcdn binary is built");
        let stamp = meta
            .modified()
            .unwrap()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_nanos();
        let root = Path::new(env!("CARGO_TARGET_TMPDIR")).join("fixtures");
        std::fs::create_dir_all(&root).unwrap();
        let dir = root.join(format!("tiny-inspection-{}-{stamp}", meta.len()));
        if dir.is_dir() {
            return dir;
        }
        let staging = tempfile::tempdir_in(&root).unwrap();
        build_tiny_fixture(staging.path());
        let staged = staging.keep();
        if std::fs::rename(&staged, &dir).is_err() {
            // Another test binary finished the same fixture first.
            let _ = std::fs::remove_dir_all(&staged);
        }
        assert!(dir.is_dir(), "fixture {} was not built", dir.display());
        dir
    })
}

/// Copies the files under `from` into `to` (which exists).
pub fn copy_tree(from: &Path, to: &Path) {
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.file_type().unwrap().is_dir() {
            std::fs::create_dir_all(&target).unwrap();
            copy_tree(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

/// The sizes of the tiny fixture's dynamics (`train dynamics` options).
pub const TINY_DYNAMICS: [&str; 8] = [
    "--batch",
    "2",
    "--hidden",
    "8",
    "--rollout",
    "2",
    "--min-observed",
    "10",
];

/// Simulates the tiny dataset and trains the tiny checkpoint into `dir`.
fn build_tiny_fixture(dir: &Path) {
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
            "30",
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
        ],
    ));
    for variant in ["full", "baseline"] {
        let mut args = vec![
            "train", "dynamics", "--data", "data", "--out", "ckpt", "--steps", "3",
        ];
        args.extend_from_slice(&TINY_DYNAMICS);
        args.extend_from_slice(&[
            "--valid-every",
            "0",
            "--checkpoint-every",
            "0",
            "--variant",
            variant,
        ]);
        ok(&run_in(dir, &args));
    }
    // The keypoint cache belongs to the run that filled it; copies start without one.
    let _ = std::fs::remove_dir_all(dir.join("data/.vcdn-cache"));
}
