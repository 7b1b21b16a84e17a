//! Tidy checks of the service shell's structure, run as a test like the core's
//! (crates/flexstate-core/tests/tidy.rs): no import cycle between the top-level modules of
//! `src/` (a module is a room: a file `src/x.rs` or a folder `src/x/`), so each room can be
//! read, tested and moved knowing only what is below it. An import is a `crate::room` path
//! in code (comments and test code are left out: from `#[cfg(test)]` on, and the test
//! modules in files of their own, `tests.rs` and `*_tests.rs`). `lib.rs` and `main.rs` are
//! the building, not rooms.
//!
//! The checker is a function of the sources it reads; the second test shows that it sees a
//! cycle made by a probe import and by a pair of probe files.

use std::collections::{BTreeMap, BTreeSet};
use std::path::{Path, PathBuf};

/// Every room's imports: room → (room it imports → the first place it does, `file:line`).
type Graph = BTreeMap<String, BTreeMap<String, String>>;

fn sources(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.is_dir() {
            sources(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The `crate::<name>` paths a line of code names, outside comments.
fn named_rooms(line: &str) -> Vec<String> {
    let code = line.split("//").next().unwrap_or("");
    code.match_indices("crate::")
        .filter(|(i, _)| {
            // `flexstate_core::…` is another crate; `$crate::` a macro's.
            let before = code[..*i].chars().next_back();
            !before.is_some_and(|c| c.is_alphanumeric() || c == '_' || c == '$')
        })
        .map(|(i, _)| {
            code[i + "crate::".len()..]
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect()
        })
        .filter(|n: &String| !n.is_empty())
        .collect()
}

/// The imports between the rooms of the source tree under `src`.
fn graph(src: &Path) -> Graph {
    let mut files = Vec::new();
    sources(src, &mut files);
    files.sort();
    let mut g = Graph::new();
    for path in &files {
        let rel = path.strip_prefix(src).unwrap();
        let room = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy()
            .trim_end_matches(".rs")
            .to_owned();
        let stem = path.file_stem().unwrap().to_string_lossy();
        if room == "lib" || room == "main" || stem.ends_with("tests") {
            continue;
        }
        let text = std::fs::read_to_string(path).unwrap();
        let edges = g.entry(room.clone()).or_default();
        for (n, line) in text.lines().enumerate() {
            let l = line.trim_start();
            if l.starts_with("#[cfg(test)]") || l.starts_with("#![cfg(test)]") {
                break;
            }
            for to in named_rooms(line) {
                if to != room {
                    edges
                        .entry(to)
                        .or_insert_with(|| format!("{}:{}", rel.display(), n + 1));
                }
            }
        }
    }
    g
}

/// Every cycle's rooms (the strongly connected components of more than one room), each
/// with the imports that close it.
fn cycles(g: &Graph) -> Vec<String> {
    // Rooms that reach each other: a path both ways (the graphs here are small).
    let reach = |from: &str| -> BTreeSet<String> {
        let mut seen = BTreeSet::new();
        let mut todo = vec![from.to_owned()];
        while let Some(r) = todo.pop() {
            for to in g.get(&r).map(|e| e.keys()).into_iter().flatten() {
                if seen.insert(to.clone()) {
                    todo.push(to.clone());
                }
            }
        }
        seen
    };
    let reaches: BTreeMap<&String, BTreeSet<String>> = g.keys().map(|r| (r, reach(r))).collect();
    let mut done = BTreeSet::new();
    let mut out = Vec::new();
    for r in g.keys() {
        if done.contains(r) || !reaches[r].contains(r) {
            continue;
        }
        let circle: BTreeSet<&String> = g
            .keys()
            .filter(|o| reaches[r].contains(*o) && reaches[*o].contains(r))
            .collect();
        let mut lines = Vec::new();
        for a in &circle {
            for (b, at) in &g[*a] {
                if circle.contains(b) {
                    lines.push(format!("  {a} -> {b} ({at})"));
                }
            }
            done.insert((*a).clone());
        }
        let names: Vec<&str> = circle.iter().map(|s| s.as_str()).collect();
        out.push(format!("{}:\n{}", names.join(", "), lines.join("\n")));
    }
    out
}

#[test]
fn the_top_level_modules_of_the_shell_import_each_other_in_no_cycle() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let g = graph(&src);
    assert!(
        g.len() > 15,
        "{} rooms found under {}",
        g.len(),
        src.display()
    );
    let found = cycles(&g);
    assert!(
        found.is_empty(),
        "import cycles between the rooms of src/:\n{}",
        found.join("\n")
    );
}

#[test]
fn the_cycle_check_sees_a_probe_import_and_a_pair_of_probe_files() {
    // A probe import into today's graph: the store naming the REST edge.
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut g = graph(&src);
    g.get_mut("store")
        .unwrap()
        .insert("rest".into(), "probe.rs:1".into());
    let found = cycles(&g);
    assert!(
        found
            .iter()
            .any(|c| c.contains("store -> rest (probe.rs:1)")),
        "{found:?}"
    );
    // Two probe files that import each other, one through a folder room.
    let dir = std::env::temp_dir().join(format!("flexstate-tidy-probe-{}", std::process::id()));
    let _ = std::fs::remove_dir_all(&dir);
    std::fs::create_dir_all(dir.join("b")).unwrap();
    std::fs::write(
        dir.join("a.rs"),
        "//! a\nuse crate::b::thing; // crate::c\n",
    )
    .unwrap();
    std::fs::write(
        dir.join("b/mod.rs"),
        "//! b\n/// [`crate::c`]\npub fn f() { crate::a::g() }\n#[cfg(test)]\nmod t { use crate::c; }\n",
    )
    .unwrap();
    std::fs::write(dir.join("c.rs"), "//! c\nuse flexstate_core::x;\n").unwrap();
    let g = graph(&dir);
    std::fs::remove_dir_all(&dir).unwrap();
    assert_eq!(
        cycles(&g),
        ["a, b:\n  a -> b (a.rs:2)\n  b -> a (b/mod.rs:3)"]
    );
    assert!(
        !g["b"].contains_key("c"),
        "a doc comment and test code are not imports"
    );
    assert!(g["c"].is_empty(), "another crate's path is not an import");
}
