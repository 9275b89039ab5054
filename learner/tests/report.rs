//! The report renders from a recorded smoke run dir (`fixtures/smoke-run`, made by `make demo`).

use std::path::PathBuf;

#[test]
fn report_renders_every_plot_and_the_summary() {
    let fixture = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/smoke-run");
    let out = std::env::temp_dir().join(format!("autombpo-report-{}", std::process::id()));
    let report = autombpo_learner::report::render(&fixture, Some(&out)).unwrap();
    let names: Vec<String> =
        report.plots.iter().map(|p| p.file_name().unwrap().to_string_lossy().into_owned()).collect();
    for plot in ["learning_curves", "schedules", "model_error", "stage_returns"] {
        for ext in ["png", "svg"] {
            assert!(names.contains(&format!("{plot}.{ext}")), "{plot}.{ext} missing from {names:?}");
        }
    }
    for path in &report.plots {
        let bytes = std::fs::read(path).unwrap();
        // A blank canvas compresses to well under 5 kB; curves, text and grid do not.
        assert!(bytes.len() > 5_000, "{} is only {} bytes", path.display(), bytes.len());
        if path.extension().unwrap() == "png" {
            assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "{} is not a PNG", path.display());
        } else {
            let text = String::from_utf8(bytes).unwrap();
            assert!(text.contains("<svg") && text.contains("<polyline"), "{} has no curves", path.display());
        }
    }
    let summary = std::fs::read_to_string(&report.summary).unwrap();
    assert!(summary.contains("| 1 | [2, 3] |") && summary.contains("Welch"), "{summary}");
    std::fs::remove_dir_all(out).unwrap();
}
