//! Tidy checks of the core's own rules, run as a test (as rust-analyzer keeps one): every
//! source file opens with a `//!` header saying what it is, and no module imports from a
//! layer above its own. The layers, bottom up: `linalg` (numerics that know no robot),
//! `model`, `control`, `analysis`, `estimate`, `sim` (which may use everything).
//! Test code (`#[cfg(test)]` onwards, or a whole file under `#![cfg(test)]`) may use any
//! layer, for fixtures.

// Reading the sources is what this test is for; the core itself never touches files.
#![allow(clippy::disallowed_methods)]

use std::path::{Path, PathBuf};

const LAYERS: [&str; 6] = ["linalg", "model", "control", "analysis", "estimate", "sim"];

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

fn layer(name: &str) -> Option<usize> {
    LAYERS.iter().position(|l| *l == name)
}

/// The `crate::<layer>` paths a line names, outside comments.
fn named_layers(line: &str) -> Vec<usize> {
    let code = line.split("//").next().unwrap_or("");
    code.match_indices("crate::")
        .filter_map(|(i, _)| {
            let rest = &code[i + "crate::".len()..];
            let name: String = rest
                .chars()
                .take_while(|c| c.is_alphanumeric() || *c == '_')
                .collect();
            layer(&name)
        })
        .collect()
}

#[test]
fn every_core_file_has_a_header_and_imports_only_from_its_layer_or_below() {
    let src = Path::new(env!("CARGO_MANIFEST_DIR")).join("src");
    let mut files = Vec::new();
    sources(&src, &mut files);
    files.sort();
    assert!(
        files.len() > 30,
        "{} files found under {}",
        files.len(),
        src.display()
    );
    let mut problems = Vec::new();
    for path in &files {
        let text = std::fs::read_to_string(path).unwrap();
        let rel = path.strip_prefix(&src).unwrap();
        if !text.trim_start().starts_with("//!") {
            problems.push(format!("{}: no `//!` header", rel.display()));
        }
        let top = rel
            .components()
            .next()
            .unwrap()
            .as_os_str()
            .to_string_lossy();
        let Some(own) = layer(top.trim_end_matches(".rs")) else {
            continue; // lib.rs
        };
        for (n, line) in text.lines().enumerate() {
            let l = line.trim_start();
            if l.starts_with("#[cfg(test)]") || l.starts_with("#![cfg(test)]") {
                break;
            }
            for l in named_layers(line) {
                if l > own {
                    problems.push(format!(
                        "{}:{}: `{}` is above `{}`: {}",
                        rel.display(),
                        n + 1,
                        LAYERS[l],
                        LAYERS[own],
                        line.trim()
                    ));
                }
            }
        }
    }
    assert!(problems.is_empty(), "{}", problems.join("\n"));
}

#[test]
fn the_layer_check_sees_a_path_above_and_not_one_in_a_comment() {
    assert_eq!(named_layers("use crate::sim::scenario::X;"), [5]);
    assert_eq!(
        named_layers("    x: crate::model::Robot, // crate::sim"),
        [1]
    );
    assert!(named_layers("/// see [`crate::sim`]").is_empty());
}
