//! docs/METRICS.md names every metric the code can publish: each string literal of the form
//! `charts/…`, `losses/…`, `perf/…` or `pbt/…` in the learner, the worker and the protocol.

use std::path::{Path, PathBuf};

use autombpo_tests::root;

const NAMESPACES: &[&str] = &["charts/", "losses/", "perf/", "pbt/"];

fn rust_files(dir: &Path, out: &mut Vec<PathBuf>) {
    for entry in std::fs::read_dir(dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display())) {
        let path = entry.unwrap().path();
        if path.is_dir() {
            rust_files(&path, out);
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
}

/// The contents of every `"…"` on a line that is a metric name.
fn metric_literals(text: &str) -> Vec<String> {
    let mut names = Vec::new();
    for line in text.lines() {
        let parts: Vec<&str> = line.split('"').collect();
        // Odd-numbered parts lie between quotes.
        for literal in parts.iter().skip(1).step_by(2) {
            let is_name = NAMESPACES.iter().any(|ns| {
                literal.strip_prefix(ns).is_some_and(|rest| {
                    !rest.is_empty() && rest.chars().all(|c| c.is_ascii_lowercase() || c.is_ascii_digit() || c == '_')
                })
            });
            if is_name {
                names.push(literal.to_string());
            }
        }
    }
    names
}

#[test]
fn every_published_metric_name_is_documented() {
    let doc = std::fs::read_to_string(root().join("docs/METRICS.md")).unwrap();
    let mut files = Vec::new();
    for crate_dir in ["learner/src", "worker/src", "proto/src"] {
        rust_files(&root().join(crate_dir), &mut files);
    }
    let mut names: Vec<(String, PathBuf)> = files
        .iter()
        .flat_map(|f| metric_literals(&std::fs::read_to_string(f).unwrap()).into_iter().map(move |n| (n, f.clone())))
        .collect();
    names.sort();
    names.dedup_by(|a, b| a.0 == b.0);
    assert!(names.len() >= 40, "the scan found only {} names: {names:?}", names.len());
    let missing: Vec<String> = names
        .iter()
        .filter(|(name, _)| !doc.contains(&format!("`{name}`")))
        .map(|(name, file)| format!("{name} ({})", file.strip_prefix(root()).unwrap_or(file).display()))
        .collect();
    assert!(missing.is_empty(), "docs/METRICS.md does not list: {missing:?}");
}

#[test]
fn the_scan_finds_names_and_nothing_else() {
    let text = r#"r.value("charts/eval_return", x).value("losses/q", q); let s = "charts/"; let t = "perf/X";"#;
    assert_eq!(metric_literals(text), vec!["charts/eval_return", "losses/q"]);
}
