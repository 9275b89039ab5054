"""scripts/check_imports.py on small workspaces written here: circles between files (direct,
around a ring, through a re-export) are reported with the lines that close them; test code,
comments and strings are not imports; a dependency on a crate filed at or above its own layer
is reported; listed circles pass only while they exist."""

import importlib.util
import sys
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "check_imports.py"
spec = importlib.util.spec_from_file_location("check_imports", SCRIPT)
check_imports = importlib.util.module_from_spec(spec)
sys.modules["check_imports"] = check_imports
spec.loader.exec_module(check_imports)

LAYERS = '[workspace.metadata.layers]\norder = [["helpers/*"], ["low"], ["high"]]\n'


def workspace(root: Path, files: dict[str, str], extra: str = "") -> Path:
    members = sorted({name.split("/src/")[0].split("/build.rs")[0] for name in files if "Cargo.toml" not in name})
    root.mkdir(parents=True, exist_ok=True)
    (root / "Cargo.toml").write_text(
        f"[workspace]\nmembers = {members!r}\n\n{LAYERS}{extra}\n"
        '[workspace.dependencies]\nlow = { path = "low" }\nhigh = { path = "high" }\nh = { path = "helpers/h" }\n'
    )
    for member in members:
        manifest = files.get(f"{member}/Cargo.toml", "")
        (root / member).mkdir(parents=True, exist_ok=True)
        (root / member / "Cargo.toml").write_text(f'[package]\nname = "{member.split("/")[-1]}"\n{manifest}')
    for name, text in files.items():
        if not name.endswith("Cargo.toml"):
            path = root / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
    return root


# Two files that import each other, one through a `use`, one through a path in a signature.
CIRCLE = {
    "low/src/lib.rs": "mod x;\nmod y;\n",
    "low/src/x.rs": "use super::y::Y;\npub struct X(Y);\n",
    "low/src/y.rs": "pub struct Y;\nfn f() -> crate::x::X { todo!() }\n",
}

# Two crates and a build helper, each below the next; test code, a comment and a string that
# name `crate::x` are no imports.
LAYERED = {
    "low/src/lib.rs": "mod x;\nmod y;\npub use x::X;\n",
    "low/src/x.rs": "use super::y::Y;\npub struct X(Y);\n",
    "low/src/y.rs": (
        "pub struct Y;\n"
        "// crate::x::X in a comment\n"
        'const S: &str = "crate::x::X";\n'
        "#[cfg(test)]\nmod tests {\n    use super::*;\n    use crate::x::X;\n}\n"
    ),
    "high/Cargo.toml": "[dependencies]\nlow.workspace = true\n[build-dependencies]\nh.workspace = true\n",
    "high/src/lib.rs": "use low::X;\n",
    "high/build.rs": "fn main() { h::emit(); }\n",
    "helpers/h/src/lib.rs": "pub fn emit() {}\n",
}


def test_a_two_file_circle_is_reported_with_its_lines(tmp_path):
    findings = check_imports.check(workspace(tmp_path, CIRCLE))
    assert findings[0] == "import circle of 2 files: low/src/x.rs, low/src/y.rs"
    assert "    low/src/x.rs:1 -> low/src/y.rs: use super::y::Y;" in findings
    assert "    low/src/y.rs:2 -> low/src/x.rs: fn f() -> crate::x::X { todo!() }" in findings


def test_a_ring_through_a_parent_and_a_re_export_is_one_circle(tmp_path):
    root = workspace(
        tmp_path,
        {
            "low/src/lib.rs": "pub mod config;\npub use config::Run;\n",
            "low/src/config/mod.rs": "mod env;\nmod check;\npub use env::Env;\npub struct Run { env: Env }\n",
            "low/src/config/env.rs": "use super::check::{require, positive};\npub struct Env;\n",
            "low/src/config/check.rs": "use crate::Run;\npub fn require() {}\npub fn positive() {}\n",
        },
    )
    findings = check_imports.check(root)
    assert findings[0] == (
        "import circle of 3 files: low/src/config/check.rs, low/src/config/env.rs, low/src/config/mod.rs"
    ), findings
    # `crate::Run` is followed through lib.rs's re-export to config/mod.rs: lib.rs is no hub.
    assert "    low/src/config/check.rs:1 -> low/src/config/mod.rs: use crate::Run;" in findings


def test_a_layered_tree_with_tests_comments_and_strings_passes(tmp_path):
    assert check_imports.check(workspace(tmp_path, LAYERED)) == []


def test_the_exit_status_is_1_on_a_finding_else_0(tmp_path):
    assert check_imports.main([str(workspace(tmp_path / "circle", CIRCLE))]) == 1
    assert check_imports.main([str(workspace(tmp_path / "layered", LAYERED))]) == 0


def test_a_dependency_on_a_crate_filed_above_is_reported(tmp_path):
    root = workspace(
        tmp_path,
        {
            "low/Cargo.toml": "[build-dependencies]\nhigh.workspace = true\n",
            "low/src/lib.rs": "",
            "low/build.rs": "fn main() {}\n",
            "high/src/lib.rs": "",
            "stray/src/lib.rs": "",
        },
    )
    findings = check_imports.check(root)
    assert "low/Cargo.toml [build-dependencies] high: layer 2 is not below low's layer 1" in findings
    assert "stray: filed in no layer of [workspace.metadata.layers]" in findings


def test_a_listed_circle_passes_and_a_stale_listing_fails(tmp_path):
    files = {
        "low/src/lib.rs": "mod x;\nmod y;\n",
        "low/src/x.rs": "use super::y::Y;\npub struct X;\n",
        "low/src/y.rs": "use super::x::X;\npub struct Y;\n",
    }
    listed = '[workspace.metadata.imports]\nallowed_circles = [["low/src/x.rs", "low/src/y.rs"]]\n'
    assert check_imports.check(workspace(tmp_path / "a", files, listed)) == []
    files["low/src/y.rs"] = "pub struct Y;\n"
    assert check_imports.check(workspace(tmp_path / "b", files, listed)) == [
        "allowed circle no longer found (remove or update it): low/src/x.rs, low/src/y.rs"
    ]
