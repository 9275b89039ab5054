//! Build-script helper shared by the crates that link libtorch.
//!
//! `tch` links against the libtorch shipped inside the PyPI `torch` wheel
//! (`LIBTORCH_USE_PYTORCH=1`). The wheel's `torch/lib` is not on the loader's
//! search path, so every binary and test of a crate that calls [`emit`] from
//! its build script gets an rpath to it.

use std::path::{Path, PathBuf};
use std::process::Command;

/// Prints the cargo directives that add an rpath to libtorch's directory.
///
/// The directory comes from `LIBTORCH` (`$LIBTORCH/lib`) when set, otherwise
/// from asking the project's `.venv` Python (or `PYTHON`) where `torch` lives.
pub fn emit(manifest_dir: &str) {
    println!("cargo:rerun-if-env-changed=LIBTORCH");
    println!("cargo:rerun-if-env-changed=PYTHON");
    match torch_lib_dir(Path::new(manifest_dir)) {
        Some(dir) => println!("cargo:rustc-link-arg=-Wl,-rpath,{}", dir.display()),
        None => println!(
            "cargo:warning=libtorch not found (set LIBTORCH or run scripts/setup.sh); binaries will need LD_LIBRARY_PATH"
        ),
    }
}

fn torch_lib_dir(manifest_dir: &Path) -> Option<PathBuf> {
    if let Ok(root) = std::env::var("LIBTORCH") {
        return Some(PathBuf::from(root).join("lib"));
    }
    let python = std::env::var("PYTHON").map(PathBuf::from).unwrap_or_else(|_| {
        manifest_dir
            .ancestors()
            .map(|dir| dir.join(".venv/bin/python"))
            .find(|candidate| candidate.exists())
            .unwrap_or_else(|| PathBuf::from("python3"))
    });
    let output = Command::new(python)
        .args(["-c", "import os, torch; print(os.path.join(os.path.dirname(torch.__file__), 'lib'))"])
        .output()
        .ok()?;
    if !output.status.success() {
        return None;
    }
    let dir = PathBuf::from(String::from_utf8(output.stdout).ok()?.trim());
    dir.is_dir().then_some(dir)
}
