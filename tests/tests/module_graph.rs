//! No circle of files in any crate of the workspace (issue 30): within a crate, file A naming
//! `crate::b::...` (or `super::b::...`) looks down at file B, and no file may be looked down
//! at by a file it looks down at, directly or through others. The crate roots (`lib.rs`,
//! `main.rs`) are left out: they declare and re-export every module, and modules take the
//! crate's constants from them.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

type Module = Vec<String>;

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for e in std::fs::read_dir(dir).unwrap() {
        let p = e.unwrap().path();
        if p.is_dir() {
            rust_files(&p, out);
        } else if p.extension().is_some_and(|x| x == "rs") {
            out.push(p);
        }
    }
}

/// `src/a/b.rs` and `src/a/b/mod.rs` -> `[a, b]`; the root -> `[]`.
fn module_of(src: &Path, file: &Path) -> Module {
    let rel = file.strip_prefix(src).unwrap().with_extension("");
    let mut parts: Module = rel
        .components()
        .map(|c| c.as_os_str().to_string_lossy().into_owned())
        .collect();
    if matches!(
        parts.last().map(String::as_str),
        Some("lib" | "main" | "mod")
    ) {
        parts.pop();
    }
    parts
}

/// The text without `//` comments (doc links name modules without using them).
fn code(text: &str) -> String {
    text.lines()
        .map(|l| l.split("//").next().unwrap_or(""))
        .collect::<Vec<_>>()
        .join("\n")
}

/// The paths after `prefix` (`crate::` or `super::`), as module segments.
fn paths_after<'a>(text: &'a str, prefix: &str) -> Vec<Vec<&'a str>> {
    let mut out = Vec::new();
    let mut from = 0;
    while let Some(i) = text[from..].find(prefix).map(|i| from + i) {
        let start = i + prefix.len();
        let end = text[start..]
            .find(|c: char| !(c.is_alphanumeric() || c == '_' || c == ':'))
            .map_or(text.len(), |e| start + e);
        from = end.max(start);
        // Not the tail of another path (`x::crate::`, `a_super::`).
        if text[..i]
            .chars()
            .last()
            .is_some_and(|c| c.is_alphanumeric() || c == '_' || c == ':')
        {
            continue;
        }
        out.push(
            text[start..end]
                .split("::")
                .filter(|s| !s.is_empty())
                .collect(),
        );
    }
    out
}

/// Module -> the modules it names (the longest declared prefix of each path).
fn graph(src: &Path) -> BTreeMap<Module, BTreeSet<Module>> {
    let mut files = Vec::new();
    rust_files(src, &mut files);
    let modules: BTreeMap<Module, PathBuf> = files
        .iter()
        .map(|f| (module_of(src, f), f.clone()))
        .collect();
    let mut edges = BTreeMap::new();
    for (m, f) in &modules {
        let text = code(&std::fs::read_to_string(f).unwrap());
        let mut named = BTreeSet::new();
        let mut add = |base: Module, path: &[&str]| {
            let full: Module = base
                .into_iter()
                .chain(path.iter().map(|s| s.to_string()))
                .collect();
            if let Some(k) = (1..=full.len())
                .rev()
                .find(|&k| modules.contains_key(&full[..k]))
            {
                named.insert(full[..k].to_vec());
            }
        };
        for p in paths_after(&text, "crate::") {
            add(Vec::new(), &p);
        }
        for p in paths_after(&text, "super::") {
            // `super` of `a/b.rs` and of `a/b/mod.rs` (both module a::b) is `a`; each further
            // `super` one more up.
            let ups = 1 + p.iter().take_while(|s| **s == "super").count();
            add(m[..m.len().saturating_sub(ups)].to_vec(), &p[ups - 1..]);
        }
        named.remove(m);
        named.retain(|n| !n.is_empty());
        edges.insert(m.clone(), named);
    }
    edges.retain(|m, _| !m.is_empty());
    edges
}

/// One circle of `edges`, if any (depth-first search with colours).
fn circle(edges: &BTreeMap<Module, BTreeSet<Module>>) -> Option<Vec<Module>> {
    fn visit(
        m: &Module,
        edges: &BTreeMap<Module, BTreeSet<Module>>,
        state: &mut BTreeMap<Module, u8>,
        stack: &mut Vec<Module>,
    ) -> Option<Vec<Module>> {
        state.insert(m.clone(), 1);
        stack.push(m.clone());
        for n in edges.get(m).into_iter().flatten() {
            match state.get(n).copied().unwrap_or(0) {
                1 => {
                    let i = stack.iter().position(|s| s == n).unwrap();
                    let mut c = stack[i..].to_vec();
                    c.push(n.clone());
                    return Some(c);
                }
                0 => {
                    if let Some(c) = visit(n, edges, state, stack) {
                        return Some(c);
                    }
                }
                _ => {}
            }
        }
        stack.pop();
        state.insert(m.clone(), 2);
        None
    }
    let mut state = BTreeMap::new();
    for m in edges.keys() {
        if state.get(m).copied().unwrap_or(0) == 0 {
            if let Some(c) = visit(m, edges, &mut state, &mut Vec::new()) {
                return Some(c);
            }
        }
    }
    None
}

/// The checker itself finds a circle it is shown, by hand: a -> b -> c -> a, and d -> a.
#[test]
fn the_checker_finds_a_circle_of_three_files() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("src");
    std::fs::create_dir_all(src.join("c")).unwrap();
    std::fs::write(src.join("lib.rs"), "mod a; mod b; mod c; mod d;").unwrap();
    std::fs::write(
        src.join("a.rs"),
        "use crate::b::B; // crate::d is only a comment",
    )
    .unwrap();
    std::fs::write(src.join("b.rs"), "fn f() { crate::c::inner::g(); }").unwrap();
    std::fs::write(src.join("c/mod.rs"), "pub mod inner;").unwrap();
    std::fs::write(src.join("c/inner.rs"), "use super::super::a::A;").unwrap();
    std::fs::write(src.join("d.rs"), "use crate::a::A;").unwrap();
    let g = graph(&src);
    let m = |s: &str| s.split("::").map(String::from).collect::<Module>();
    assert_eq!(g[&m("a")], BTreeSet::from([m("b")]));
    assert_eq!(g[&m("b")], BTreeSet::from([m("c::inner")]));
    assert_eq!(g[&m("c::inner")], BTreeSet::from([m("a")]));
    let c = circle(&g).expect("a circle");
    assert_eq!(c.len(), 4, "{c:?}");
    assert_eq!(c.first(), c.last());
    // Without the edge back there is none.
    std::fs::write(src.join("c/inner.rs"), "fn g() {}").unwrap();
    assert_eq!(circle(&graph(&src)), None);
}

#[test]
fn no_crate_has_a_circle_of_files() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap();
    let mut srcs = Vec::new();
    for e in std::fs::read_dir(root).unwrap() {
        let p = e.unwrap().path();
        for src in [p.join("src"), p.join("libfuzzer/src")] {
            if p.join("Cargo.toml").is_file() && src.is_dir() {
                srcs.push(src);
            }
        }
    }
    assert!(srcs.len() >= 10, "{srcs:?}");
    for src in srcs {
        if let Some(c) = circle(&graph(&src)) {
            let names: Vec<String> = c.iter().map(|m| m.join("::")).collect();
            panic!(
                "{}: a circle of files: {}",
                src.display(),
                names.join(" -> ")
            );
        }
    }
}
