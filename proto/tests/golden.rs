//! Golden byte vectors for the Python codec (`proto/golden/`).
//!
//! The test fails when the files differ from what the code encodes today;
//! `UPDATE_GOLDEN=1 cargo test -p autombpo-proto --test golden` rewrites them.

mod samples;

use std::path::PathBuf;

use autombpo_proto::codec::KINDS;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("golden")
}

fn index() -> serde_json::Value {
    let entries: Vec<serde_json::Value> = samples::all()
        .iter()
        .map(|s| {
            serde_json::json!({
                "name": s.name,
                "file": format!("{}.bin", s.name),
                "kind": s.kind,
                "value": s.json,
            })
        })
        .collect();
    serde_json::Value::Array(entries)
}

#[test]
fn golden_vectors_are_current() {
    let dir = golden_dir();
    let index_text = serde_json::to_string_pretty(&index()).unwrap() + "\n";
    if std::env::var_os("UPDATE_GOLDEN").is_some() {
        std::fs::create_dir_all(&dir).unwrap();
        for entry in std::fs::read_dir(&dir).unwrap() {
            let path = entry.unwrap().path();
            if path.extension().is_some_and(|e| e == "bin") {
                std::fs::remove_file(path).unwrap();
            }
        }
        for s in samples::all() {
            std::fs::write(dir.join(format!("{}.bin", s.name)), &s.frame).unwrap();
        }
        std::fs::write(dir.join("index.json"), &index_text).unwrap();
    }
    let on_disk = std::fs::read_to_string(dir.join("index.json"))
        .expect("proto/golden/index.json missing: run UPDATE_GOLDEN=1 cargo test -p autombpo-proto --test golden");
    assert_eq!(on_disk, index_text, "golden index is stale: run with UPDATE_GOLDEN=1 and commit proto/golden");
    for s in samples::all() {
        let bytes = std::fs::read(dir.join(format!("{}.bin", s.name))).unwrap();
        assert_eq!(bytes, s.frame, "{} is stale: run with UPDATE_GOLDEN=1", s.name);
        assert_eq!((s.reencode)(&bytes).unwrap(), bytes, "{} does not re-encode identically", s.name);
    }
}

#[test]
fn every_message_kind_has_a_golden_vector() {
    let samples = samples::all();
    for (kind, name) in KINDS {
        assert!(samples.iter().any(|s| s.kind == *kind), "no golden sample for {name} (kind {kind})");
    }
}
