//! The import rules of ARCHITECTURE.md, checked on the source: layers import only layers
//! below them, no two files (or folders) import each other, subcommands do not import each
//! other, and no module merely re-exports another.
//!
//! Imports are read from every `crate::...` and `super::...` path outside comments and outside
//! `#[cfg(test)]` modules (tests may build fixtures from any layer).

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The top-level modules, lowest first. A module may import only modules of a lower rank;
/// modules of one rank never import each other.
const RANKS: &[(&str, usize)] = &[
    ("error", 0),
    ("io", 1),
    ("interrupt", 1),
    ("data", 2),
    ("stats", 3),
    ("sim", 4),
    ("model", 4),
    ("train", 5),
    ("eval", 5),
    ("inspect", 6),
    ("bench", 7),
    ("viz", 7),
    ("cli", 8),
];

fn rank(module: &str) -> usize {
    RANKS
        .iter()
        .find(|(m, _)| *m == module)
        .unwrap_or_else(|| panic!("top-level module {module} is not in RANKS: give it a layer"))
        .1
}

/// A source file and its module path (`src/model/dynamics.rs` -> `["model", "dynamics"]`).
struct SourceFile {
    path: PathBuf,
    module: Vec<String>,
    code: String,
}

fn source_files(root: &Path) -> Vec<SourceFile> {
    let mut out = Vec::new();
    let mut stack = vec![root.to_path_buf()];
    while let Some(dir) = stack.pop() {
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.is_dir() {
                stack.push(path);
            } else if path.extension().is_some_and(|e| e == "rs") {
                let rel = path.strip_prefix(root).unwrap();
                let mut module: Vec<String> = rel
                    .with_extension("")
                    .components()
                    .map(|c| c.as_os_str().to_string_lossy().into_owned())
                    .collect();
                if matches!(
                    module.last().map(String::as_str),
                    Some("mod" | "lib" | "main")
                ) {
                    module.pop();
                }
                let text = std::fs::read_to_string(&path).unwrap();
                out.push(SourceFile {
                    path: path.clone(),
                    module,
                    code: code_of(&text),
                });
            }
        }
    }
    out
}

/// The text without comments and without `#[cfg(test)]` items (tests sit at the end of a file).
fn code_of(text: &str) -> String {
    let mut out = String::new();
    for line in text.lines() {
        let t = line.trim_start();
        if t.starts_with("#[cfg(test)]") {
            break;
        }
        if t.starts_with("//") {
            continue;
        }
        out.push_str(line.split(" //").next().unwrap_or(line));
        out.push('\n');
    }
    out
}

/// Every `prefix::a::b` path in `code`, as its segments after the prefix (groups expanded
/// one level: `crate::data::{edit, relation::X}` gives `[data, edit]` and `[data, relation]`).
fn paths_after(code: &str, prefix: &str) -> Vec<Vec<String>> {
    let mut out = Vec::new();
    let bytes = code.as_bytes();
    let mut from = 0;
    while let Some(i) = code[from..].find(prefix) {
        let start = from + i;
        from = start + prefix.len();
        let before = |n: usize| start >= n && &code[start - n..start] == "::";
        if start > 0 && (bytes[start - 1].is_ascii_alphanumeric() || bytes[start - 1] == b'_')
            || before(2)
        {
            continue;
        }
        let mut segs = Vec::new();
        let mut rest = &code[from..];
        loop {
            let name: String = rest
                .chars()
                .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                .collect();
            if name.is_empty() {
                if let Some(group) = rest.strip_prefix('{') {
                    let inner = &group[..group.find('}').unwrap_or(group.len())];
                    for item in inner.split(',') {
                        let head: String = item
                            .trim()
                            .chars()
                            .take_while(|c| c.is_ascii_alphanumeric() || *c == '_')
                            .collect();
                        if !head.is_empty() && head != "self" {
                            let mut p = segs.clone();
                            p.push(head);
                            out.push(p);
                        }
                    }
                    segs.clear();
                }
                break;
            }
            rest = &rest[name.len()..];
            segs.push(name);
            match rest.strip_prefix("::") {
                Some(r) => rest = r,
                None => break,
            }
        }
        if !segs.is_empty() {
            out.push(segs);
        }
    }
    out
}

/// The file a module path names: the longest prefix of `segs` that is a module.
fn resolve(modules: &BTreeMap<Vec<String>, usize>, segs: &[String]) -> Option<usize> {
    (1..=segs.len())
        .rev()
        .find_map(|n| modules.get(&segs[..n].to_vec()).copied())
}

/// File-level imports: `edges[a]` holds the files file `a` imports.
fn import_graph(files: &[SourceFile]) -> Vec<BTreeSet<usize>> {
    let modules: BTreeMap<Vec<String>, usize> = files
        .iter()
        .enumerate()
        .map(|(i, f)| (f.module.clone(), i))
        .collect();
    files
        .iter()
        .enumerate()
        .map(|(i, f)| {
            let mut targets = BTreeSet::new();
            for segs in paths_after(&f.code, "crate::") {
                if let Some(t) = resolve(&modules, &segs) {
                    targets.insert(t);
                }
            }
            // `super::x` from a file is its parent module's `x` (a mod.rs is its folder's
            // module, so its `super` is the folder above).
            let parent: Vec<String> = f.module[..f.module.len().saturating_sub(1)].to_vec();
            for segs in paths_after(&f.code, "super::") {
                if segs.first().is_some_and(|s| s == "super") {
                    let grand = &parent[..parent.len().saturating_sub(1)];
                    let full: Vec<String> = grand
                        .iter()
                        .cloned()
                        .chain(segs[1..].iter().cloned())
                        .collect();
                    if let Some(t) = resolve(&modules, &full) {
                        targets.insert(t);
                    }
                    continue;
                }
                let full: Vec<String> = parent.iter().cloned().chain(segs).collect();
                if let Some(t) = resolve(&modules, &full) {
                    targets.insert(t);
                }
            }
            targets.remove(&i);
            targets
        })
        .collect()
}

fn files() -> Vec<SourceFile> {
    source_files(&Path::new(env!("CARGO_MANIFEST_DIR")).join("src"))
}

fn name(f: &SourceFile) -> String {
    f.path
        .strip_prefix(env!("CARGO_MANIFEST_DIR"))
        .unwrap_or(&f.path)
        .display()
        .to_string()
}

#[test]
fn layers_import_only_layers_below() {
    let files = files();
    let graph = import_graph(&files);
    let mut bad = Vec::new();
    for (i, targets) in graph.iter().enumerate() {
        let Some(top) = files[i].module.first() else {
            continue; // lib.rs and main.rs declare and wire the layers
        };
        for &t in targets {
            let Some(other) = files[t].module.first() else {
                continue;
            };
            if other != top && rank(other) >= rank(top) {
                bad.push(format!("{} imports {}", name(&files[i]), name(&files[t])));
            }
        }
    }
    assert!(
        bad.is_empty(),
        "imports against the layering:\n{}",
        bad.join("\n")
    );
}

#[test]
fn no_files_or_folders_import_each_other() {
    let files = files();
    let graph = import_graph(&files);
    // Any cycle among files: a depth-first search for a back edge.
    fn visit(
        v: usize,
        graph: &[BTreeSet<usize>],
        state: &mut [u8],
        stack: &mut Vec<usize>,
    ) -> Option<Vec<usize>> {
        state[v] = 1;
        stack.push(v);
        for &w in &graph[v] {
            if state[w] == 1 {
                let at = stack.iter().position(|&x| x == w).unwrap();
                return Some(stack[at..].to_vec());
            }
            if state[w] == 0 {
                if let Some(c) = visit(w, graph, state, stack) {
                    return Some(c);
                }
            }
        }
        stack.pop();
        state[v] = 2;
        None
    }
    let mut state = vec![0u8; files.len()];
    for v in 0..files.len() {
        if state[v] == 0 {
            if let Some(cycle) = visit(v, &graph, &mut state, &mut Vec::new()) {
                let names: Vec<String> = cycle.iter().map(|&i| name(&files[i])).collect();
                panic!("files import each other: {}", names.join(" -> "));
            }
        }
    }
    // Folders: within each top-level layer, its sub-folders (e.g. viz/figure) must not import
    // each other either.
    let folder = |f: &SourceFile| f.module.iter().take(2).cloned().collect::<Vec<_>>();
    let mut folder_edges: BTreeSet<(Vec<String>, Vec<String>)> = BTreeSet::new();
    for (i, targets) in graph.iter().enumerate() {
        for &t in targets {
            let (a, b) = (folder(&files[i]), folder(&files[t]));
            if a != b && a.len() == 2 && b.len() == 2 && a[0] == b[0] {
                folder_edges.insert((a, b));
            }
        }
    }
    for (a, b) in &folder_edges {
        assert!(
            !folder_edges.contains(&(b.clone(), a.clone())),
            "{} and {} import each other",
            a.join("/"),
            b.join("/")
        );
    }
}

#[test]
fn subcommands_do_not_import_each_other() {
    let files = files();
    let graph = import_graph(&files);
    for (i, targets) in graph.iter().enumerate() {
        let f = &files[i];
        if f.module.first().map(String::as_str) != Some("cli") || f.module.len() < 2 {
            continue;
        }
        for &t in targets {
            let g = &files[t];
            let shared = g.module == ["cli", "common"];
            let own_child = g.module.starts_with(&f.module) && g.module.len() > f.module.len();
            if g.module.first().map(String::as_str) == Some("cli") && !shared && !own_child {
                panic!("{} imports another subcommand, {}", name(f), name(g));
            }
        }
        assert!(
            !f.code.contains("crate::cli::"),
            "{} names crate::cli:: (subcommands use super::common)",
            name(f)
        );
    }
}

#[test]
fn no_module_re_exports_another() {
    for f in files() {
        let shim = f.code.lines().any(|l| {
            l.trim_start().starts_with("pub use crate::")
                || l.trim_start().starts_with("pub use super::")
        });
        assert!(!shim, "{} re-exports another module (pub use)", name(&f));
    }
}

/// The checker itself: it sees grouped, nested and `super` imports.
#[test]
fn the_checker_reads_imports() {
    let code = "use crate::data::{edit::Edit, relation};\nlet x = crate::model::graph::one_hot;\nuse super::super::common::X;";
    let p = paths_after(code, "crate::");
    assert!(
        p.contains(&vec!["data".to_string(), "edit".to_string()]),
        "{p:?}"
    );
    assert!(
        p.contains(&vec!["data".to_string(), "relation".to_string()]),
        "{p:?}"
    );
    assert!(
        p.contains(&vec!["model".into(), "graph".into(), "one_hot".into()]),
        "{p:?}"
    );
    let s = paths_after(code, "super::");
    assert!(
        s.contains(&vec!["super".to_string(), "common".into(), "X".into()]),
        "{s:?}"
    );
    assert_eq!(
        code_of("use a;\n// use b;\n#[cfg(test)]\nuse c;"),
        "use a;\n"
    );
}
