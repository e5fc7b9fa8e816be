//! The house's floors, read from the source: every module of `server/` imports only from
//! floors below its own (world → brain → mission → eval, record → train → bench → store →
//! jobs → api → the command line), and no two modules under one parent import each other, directly or
//! round a longer circle. A module may use its ancestors' items (a parent's re-exports) and
//! its own children. Paths are read as written in code (`crate::…`, `super::…`,
//! `mapswarm::…`), comments left out.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// The library's top-level modules, lowest floor first; a module may import from its own
/// floor's index or below. `cli` is the binary's.
const FLOORS: [&[&str]; 10] = [
    &["assets", "machine", "world"],
    &["brain"],
    &["mission"],
    &["eval", "record"],
    &["train"],
    &["bench"],
    &["store"],
    &["jobs"],
    &["api"],
    &["cli"],
];

type ModPath = Vec<String>;

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// `server/brain/host/mod.rs` → `[brain, host]`; `lib.rs` and `main.rs` → `[]`.
fn module_of(root: &Path, file: &Path) -> ModPath {
    let rel = file.strip_prefix(root).unwrap().with_extension("");
    let mut parts: ModPath = rel.iter().map(|p| p.to_string_lossy().into_owned()).collect();
    if matches!(parts.last().map(String::as_str), Some("mod" | "lib" | "main")) {
        parts.pop();
    }
    parts
}

/// The lowercase paths a line names after `crate::`, `super::` or `mapswarm::`, resolved
/// against the file's module.
fn paths_named(line: &str, here: &ModPath, is_mod_rs: bool) -> Vec<ModPath> {
    let mut out = Vec::new();
    for (start, _) in line.match_indices("::") {
        let before = &line[..start];
        let word_start = before.rfind(|c: char| !(c.is_alphanumeric() || c == '_')).map_or(0, |i| i + 1);
        let head = &before[word_start..];
        if word_start > 1 && before[..word_start].ends_with("::") {
            continue; // the middle of a longer path
        }
        let mut path: ModPath = match head {
            "crate" | "mapswarm" => Vec::new(),
            "super" => {
                let mut p = here.clone();
                if !is_mod_rs {
                    p.pop();
                }
                p.pop();
                p
            }
            _ => continue,
        };
        for seg in line[start + 2..].split("::") {
            let name: String = seg.chars().take_while(|c| c.is_alphanumeric() || *c == '_').collect();
            if name.is_empty() || !name.starts_with(|c: char| c.is_ascii_lowercase()) || name == "super" {
                break;
            }
            path.push(name);
        }
        out.push(path);
    }
    out
}

/// Every module's imports of other modules (the longest known module each path names).
fn imports() -> BTreeMap<ModPath, BTreeSet<ModPath>> {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("server");
    let mut files = Vec::new();
    rust_files(&root, &mut files);
    let modules: BTreeSet<ModPath> = files.iter().map(|f| module_of(&root, f)).collect();
    let mut graph: BTreeMap<ModPath, BTreeSet<ModPath>> = BTreeMap::new();
    for file in &files {
        let here = module_of(&root, file);
        let is_mod_rs = file.file_name().is_some_and(|n| n == "mod.rs" || n == "lib.rs" || n == "main.rs");
        let text = std::fs::read_to_string(file).unwrap();
        let code = text.lines().filter(|l| !l.trim_start().starts_with("//"));
        for line in code {
            for mut path in paths_named(line, &here, is_mod_rs) {
                while !modules.contains(&path) {
                    path.pop();
                }
                graph.entry(here.clone()).or_default().insert(path);
            }
        }
    }
    graph
}

fn floor(top: &str) -> usize {
    FLOORS
        .iter()
        .position(|f| f.contains(&top))
        .unwrap_or_else(|| panic!("module {top} has no floor in FLOORS"))
}

#[test]
fn no_module_imports_from_a_floor_above_its_own() {
    let mut upward = Vec::new();
    for (from, tos) in imports() {
        let Some(top) = from.first() else { continue };
        for to in tos.iter().filter_map(|t| t.first()) {
            if to != top && floor(to) > floor(top) {
                upward.push(format!("{} → {to}", from.join("::")));
            }
        }
    }
    assert!(upward.is_empty(), "imports from a higher floor: {upward:#?}");
}

/// The edges between siblings: an import from `a::b::x` of `a::c::y` is `a::b → a::c`.
fn sibling_edges(graph: &BTreeMap<ModPath, BTreeSet<ModPath>>) -> BTreeMap<ModPath, BTreeSet<ModPath>> {
    let mut edges: BTreeMap<ModPath, BTreeSet<ModPath>> = BTreeMap::new();
    for (from, tos) in graph {
        for to in tos {
            let common = from.iter().zip(to).take_while(|(a, b)| a == b).count();
            if common == from.len() || common == to.len() {
                continue; // an ancestor or a descendant
            }
            edges.entry(from[..=common].to_vec()).or_default().insert(to[..=common].to_vec());
        }
    }
    edges
}

#[test]
fn no_modules_under_one_parent_import_each_other_round_a_circle() {
    let edges = sibling_edges(&imports());
    fn visit(
        node: &ModPath,
        edges: &BTreeMap<ModPath, BTreeSet<ModPath>>,
        stack: &mut Vec<ModPath>,
        done: &mut BTreeSet<ModPath>,
    ) -> Option<Vec<ModPath>> {
        if let Some(at) = stack.iter().position(|n| n == node) {
            return Some(stack[at..].to_vec());
        }
        if !done.insert(node.clone()) {
            return None;
        }
        stack.push(node.clone());
        for next in edges.get(node).into_iter().flatten() {
            if let Some(circle) = visit(next, edges, stack, done) {
                return Some(circle);
            }
        }
        stack.pop();
        None
    }
    let mut done = BTreeSet::new();
    for node in edges.keys() {
        let circle = visit(node, &edges, &mut Vec::new(), &mut done);
        assert!(
            circle.is_none(),
            "an import circle: {:?}",
            circle.unwrap().iter().map(|p| p.join("::")).collect::<Vec<_>>()
        );
    }
}

/// The check itself: a planted upward import and a planted circle are found.
#[test]
fn the_floor_and_circle_checks_see_what_they_look_for() {
    let here: ModPath = vec!["brain".into(), "host".into()];
    let named = paths_named("use crate::train::TrainOptions; use super::mind::Mind;", &here, true);
    assert_eq!(
        named,
        vec![vec!["train".to_string()], vec!["brain".to_string(), "mind".to_string()]]
    );
    assert!(floor("train") > floor("brain"));
    let mut graph = BTreeMap::new();
    let (a, b): (ModPath, ModPath) = (vec!["x".into(), "a".into()], vec!["x".into(), "b".into(), "c".into()]);
    graph.insert(a.clone(), BTreeSet::from([b.clone()]));
    graph.insert(b, BTreeSet::from([a.clone()]));
    let edges = sibling_edges(&graph);
    assert!(edges[&a].contains(&vec!["x".to_string(), "b".to_string()]));
    assert!(edges[&vec!["x".to_string(), "b".to_string()]].contains(&a));
}
