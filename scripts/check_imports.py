#!/usr/bin/env python3
"""No import circles between source files, no crate depending on a crate filed above it.

Two checks over the Cargo workspace whose root is given (default: this repository):

- **Files.** Every `.rs` file of a crate target (library, binaries, build script, integration
  tests, examples, benches) is a node; an edge A -> B is a path in A's code (a `use` tree, or a
  `crate::`/`super::`/`self::`/child-module path in an expression) that names an item of B. A
  path through a re-export (`pub use x::Y`, also a glob `pub use x::*`) is followed to the file
  that defines the item, so a facade such as `lib.rs` is no hub; the re-export itself is an edge
  of the file that writes it. Test-only code (`#[cfg(test)]` items, test modules) is left out:
  a unit test's `use super::*` is how Rust tests reach their module. A method call names no
  path, so an `impl` of a parent's type in a child file (`ppo.rs`'s `impl HyperController`)
  counts as the child using the parent only. Every strongly connected set of more than one file
  is reported, with the lines that close it.
- **Crates.** `[workspace.metadata.layers]` in the root Cargo.toml files every member into a
  layer, bottom up; a dependency of any kind (normal, dev, build) on a workspace crate must point
  to a lower layer. An unfiled member is an error too.

Circles still to break are listed, each as its set of files, in
`[workspace.metadata.imports] allowed_circles`; a listed circle that is no longer found is an
error, so the list only shrinks.

Exit status 0 when both hold, 1 with the findings on stdout otherwise.
"""

from __future__ import annotations

import argparse
import fnmatch
import re
import sys
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

ITEM = re.compile(
    r"\b(?:pub(?:\s*\([^)]*\))?\s+)?(?:async\s+|const\s+|unsafe\s+|extern\s+)*"
    r"(struct|enum|fn|const|static|type|trait|union|macro_rules!)\s+(\w+)"
)
USE = re.compile(r"\b(pub(?:\s*\([^)]*\))?\s+)?use\s+([^;]+);")
MOD = re.compile(r"\b(?:pub(?:\s*\([^)]*\))?\s+)?mod\s+(\w+)\s*([;{])")
PATH = re.compile(r"(?<![\w:])(\w+)((?:\s*::\s*\w+)+)")
CFG_TEST = re.compile(r"#\[cfg\(test\)\]")


def strip(text: str) -> str:
    """The code with comments, string and char literals blanked (newlines kept, so offsets
    and line numbers stay)."""
    out = list(text)
    i, n = 0, len(text)

    def blank(a: int, b: int) -> None:
        for k in range(a, b):
            if out[k] != "\n":
                out[k] = " "

    while i < n:
        c = text[i]
        if text.startswith("//", i):
            j = text.find("\n", i)
            j = n if j < 0 else j
            blank(i, j)
            i = j
        elif text.startswith("/*", i):
            depth, j = 1, i + 2
            while j < n and depth:
                if text.startswith("/*", j):
                    depth, j = depth + 1, j + 2
                elif text.startswith("*/", j):
                    depth, j = depth - 1, j + 2
                else:
                    j += 1
            blank(i, j)
            i = j
        elif (m := re.match(r'b?r(#*)"', text[i:])) and (i == 0 or not (text[i - 1].isalnum() or text[i - 1] == "_")):
            end = '"' + m.group(1)
            j = text.find(end, i + m.end())
            j = n if j < 0 else j + len(end)
            blank(i, j)
            i = j
        elif c == '"':
            j = i + 1
            while j < n and text[j] != '"':
                j += 2 if text[j] == "\\" else 1
            blank(i, j + 1)
            i = j + 1
        elif c == "'":
            m = re.match(r"'(\\.[^']*|[^'\\])'", text[i:])
            if m:
                blank(i, i + m.end())
                i += m.end()
            else:
                i += 1  # a lifetime
        else:
            i += 1
    return "".join(out)


def matching(text: str, open_at: int) -> int:
    """The offset just past the brace that closes the one at `open_at`."""
    depth = 0
    for k in range(open_at, len(text)):
        if text[k] == "{":
            depth += 1
        elif text[k] == "}":
            depth -= 1
            if depth == 0:
                return k + 1
    return len(text)


def item_end(text: str, start: int) -> int:
    """The end of the item starting at `start`: its `;` at depth 0, or its closing brace."""
    depth = 0
    for k in range(start, len(text)):
        ch = text[k]
        if ch in "([":
            depth += 1
        elif ch in ")]":
            depth -= 1
        elif ch == ";" and depth == 0:
            return k + 1
        elif ch == "{" and depth == 0:
            return matching(text, k)
    return len(text)


def drop_test_code(text: str) -> tuple[str, set[str]]:
    """The code without `#[cfg(test)]` items, and the names of the test-only `mod x;` files."""
    test_mods: set[str] = set()
    out = list(text)
    for m in CFG_TEST.finditer(text):
        start = m.end()
        while (a := re.match(r"\s*#\[[^\]]*\]", text[start:])) is not None:
            start += a.end()
        end = item_end(text, start)
        if (mod := re.match(r"\s*(?:pub(?:\s*\([^)]*\))?\s+)?mod\s+(\w+)\s*;", text[start:end])) is not None:
            test_mods.add(mod.group(1))
        for k in range(m.start(), end):
            if out[k] != "\n":
                out[k] = " "
    return "".join(out), test_mods


def use_leaves(tree: str) -> list[tuple[list[str], str | None]]:
    """The paths of a `use` tree, each with the name it binds (None for a glob)."""
    tree = re.sub(r"\s+", "", tree)

    def split_top(s: str) -> list[str]:
        parts, depth, cur = [], 0, ""
        for ch in s:
            if ch == "," and depth == 0:
                parts.append(cur)
                cur = ""
                continue
            depth += ch == "{"
            depth -= ch == "}"
            cur += ch
        if cur:
            parts.append(cur)
        return parts

    def walk(prefix: list[str], s: str) -> list[tuple[list[str], str | None]]:
        if "{" in s:
            head, rest = s.split("{", 1)
            base = prefix + [p for p in head.split("::") if p]
            leaves = []
            for part in split_top(rest[: rest.rindex("}")]):
                leaves += walk(base, part)
            return leaves
        full = prefix + [p for p in s.split("::") if p]
        if full and full[-1] == "*":
            return [(full[:-1], None)]
        if full and full[-1] == "self":
            full = full[:-1]
        return [(full, full[-1] if full else None)]

    return walk([], tree)


def squeeze_aliases(tree: str) -> tuple[str, dict[str, str]]:
    """`use` tree text with each `x as y` replaced by `x`, and the aliases y -> x."""
    aliases: dict[str, str] = {}

    def sub(m: re.Match) -> str:
        aliases[m.group(2)] = m.group(1)
        return m.group(1)

    return re.sub(r"(\w+)\s+as\s+(\w+)", sub, tree), aliases


@dataclass
class Module:
    file: Path
    path: tuple[str, ...]
    spans: list[tuple[int, int]]  # where its own code is in the file's text
    children: dict[str, "Module"] = field(default_factory=dict)
    defines: set[str] = field(default_factory=set)
    binds: dict[str, tuple[str, ...]] = field(default_factory=dict)  # name -> the absolute path it names
    globs: list[tuple[str, ...]] = field(default_factory=list)


@dataclass
class Edge:
    src: Path
    dst: Path
    line: int
    text: str


class Crate:
    """One target's module tree, from its root file."""

    def __init__(self, root: Path):
        self.root_file = root
        self.texts: dict[Path, str] = {}
        self.raw: dict[Path, str] = {}
        self.root = self.load(root, (), is_dir_owner=True)

    def load(self, file: Path, path: tuple[str, ...], is_dir_owner: bool) -> Module:
        raw = file.read_text()
        text, test_mods = drop_test_code(strip(raw))
        self.raw[file], self.texts[file] = raw, text
        child_dir = file.parent if is_dir_owner else file.parent / file.stem
        return self.module(file, path, text, 0, len(text), child_dir, test_mods)

    def module(self, file, path, text, start, end, child_dir, test_mods) -> Module:
        mod = Module(file, path, [])
        own, pos = [], start
        k = start
        while (m := MOD.search(text, k, end)) is not None:
            name = m.group(1)
            if m.group(2) == "{":
                open_at = m.end() - 1
                close = matching(text, open_at)
                own.append((pos, m.start()))
                pos = k = close
                mod.children[name] = self.module(file, path + (name,), text, open_at + 1, close - 1, child_dir / name, set())
            else:
                k = m.end()
                if name in test_mods:
                    continue
                for cand, owner in ((child_dir / f"{name}.rs", False), (child_dir / name / "mod.rs", True)):
                    if cand.is_file():
                        mod.children[name] = self.load(cand, path + (name,), owner)
                        break
        own.append((pos, end))
        mod.spans = own
        for a, b in own:
            depth_text = text[a:b]
            for it in ITEM.finditer(depth_text):
                if depth_at(depth_text, it.start()) == 0:
                    mod.defines.add(it.group(2))
        mod.defines |= set(mod.children)
        return mod

    def modules(self, mod: Module | None = None):
        mod = mod or self.root
        yield mod
        for child in mod.children.values():
            yield from self.modules(child)

    def absolute(self, mod: Module, segs: list[str]) -> tuple[str, ...] | None:
        """A path written in `mod` as a path from the crate root, or None (another crate, a local
        name)."""
        if not segs:
            return None
        head, rest = segs[0], segs[1:]
        if head == "crate":
            return tuple(rest)
        if head in ("super", "self"):
            base = list(mod.path)
            while segs and segs[0] in ("super", "self"):
                if segs[0] == "super":
                    if not base:
                        return None
                    base.pop()
                segs = segs[1:]
            return tuple(base + segs)
        if head in mod.children:
            return mod.path + tuple(segs)
        if head in mod.binds and len(segs) > 1:
            return mod.binds[head] + tuple(rest)
        return None

    def locate(self, segs: tuple[str, ...], seen: int = 0) -> Module | None:
        """The module whose file defines the item at absolute path `segs`, re-exports followed."""
        mod = self.root
        i = 0
        while i < len(segs) and segs[i] in mod.children:
            mod = mod.children[segs[i]]
            i += 1
        rest = segs[i:]
        if not rest or seen > 16:
            return mod
        name = rest[0]
        if name in mod.defines:
            return mod
        if name in mod.binds:
            target = mod.binds[name]
            if target and target != segs:
                found = self.locate(target + rest[1:], seen + 1)
                return found if found is not None else mod
            return mod
        for glob in mod.globs:
            source = self.module_at(glob)
            if source is not None and (name in source.defines or name in source.binds):
                return self.locate(glob + rest, seen + 1)
        return mod

    def module_at(self, segs: tuple[str, ...]) -> Module | None:
        mod = self.root
        for seg in segs:
            if seg not in mod.children:
                return None
            mod = mod.children[seg]
        return mod

    def bind_uses(self) -> None:
        for mod in self.modules():
            text = self.texts[mod.file]
            for a, b in mod.spans:
                for m in USE.finditer(text, a, b):
                    tree, aliases = squeeze_aliases(m.group(2))
                    reverse = {v: k for k, v in aliases.items()}
                    for segs, name in use_leaves(tree):
                        target = self.absolute(mod, segs)
                        if target is None:
                            continue
                        if name is None:
                            mod.globs.append(target)
                        else:
                            mod.binds[reverse.get(name, name)] = target

    def edges(self) -> list[Edge]:
        self.bind_uses()
        found: list[Edge] = []
        for mod in self.modules():
            text = self.texts[mod.file]
            for a, b in mod.spans:
                uses = [(m.start(), m.end()) for m in USE.finditer(text, a, b)]
                for m in USE.finditer(text, a, b):
                    tree, _ = squeeze_aliases(m.group(2))
                    for segs, _name in use_leaves(tree):
                        self.add(found, mod, segs, m.start())
                for m in PATH.finditer(text, a, b):
                    if any(s <= m.start() < e for s, e in uses):
                        continue
                    segs = [m.group(1)] + re.findall(r"\w+", m.group(2))
                    self.add(found, mod, segs, m.start())
        return found

    def add(self, found: list[Edge], mod: Module, segs: list[str], at: int) -> None:
        target = self.absolute(mod, segs)
        if target is None:
            return
        dst = self.locate(target)
        if dst is None or dst.file == mod.file:
            return
        line = self.texts[mod.file].count("\n", 0, at) + 1
        text = self.raw[mod.file].splitlines()[line - 1].strip()
        found.append(Edge(mod.file, dst.file, line, text))


def depth_at(text: str, at: int) -> int:
    return text.count("{", 0, at) - text.count("}", 0, at)


def targets(crate_dir: Path, manifest: dict) -> list[Path]:
    """The root files of a package's targets."""
    roots: list[Path] = []
    src = crate_dir / "src"
    lib = manifest.get("lib", {}).get("path")
    roots.append(crate_dir / lib if lib else src / "lib.rs")
    roots.append(src / "main.rs")
    roots += [crate_dir / b["path"] for b in manifest.get("bin", []) if "path" in b]
    roots += sorted((src / "bin").glob("*.rs")) if (src / "bin").is_dir() else []
    build = manifest.get("package", {}).get("build", "build.rs")
    if build:
        roots.append(crate_dir / build)
    for folder in ("tests", "examples", "benches"):
        if (crate_dir / folder).is_dir():
            roots += sorted((crate_dir / folder).glob("*.rs"))
            roots += sorted(p for p in (crate_dir / folder).glob("*/main.rs"))
    seen: list[Path] = []
    for r in roots:
        if r.is_file() and r.resolve() not in seen:
            seen.append(r.resolve())
    return seen


def cycles(edges: list[Edge]) -> list[list[Path]]:
    """The strongly connected sets of more than one file (Tarjan)."""
    graph: dict[Path, set[Path]] = {}
    for e in edges:
        graph.setdefault(e.src, set()).add(e.dst)
        graph.setdefault(e.dst, set())
    index: dict[Path, int] = {}
    low: dict[Path, int] = {}
    stack: list[Path] = []
    on: set[Path] = set()
    out: list[list[Path]] = []
    counter = [0]

    def visit(v: Path) -> None:
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on.add(v)
        for w in sorted(graph[v]):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                out.append(sorted(comp))

    sys.setrecursionlimit(10000)
    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def layer_findings(root: Path, workspace: dict) -> tuple[list[str], list[Path]]:
    """Dependencies on a crate of the same or a higher layer; the members' directories."""
    members: list[Path] = []
    for pattern in workspace["workspace"]["members"]:
        members += sorted(p for p in root.glob(pattern) if (p / "Cargo.toml").is_file())
    layers = workspace["workspace"].get("metadata", {}).get("layers", {}).get("order")
    findings: list[str] = []
    if not layers:
        return ["Cargo.toml: no [workspace.metadata.layers] order"], members

    def layer_of(member: Path) -> int | None:
        rel = member.resolve().relative_to(root).as_posix()
        for i, globs in enumerate(layers):
            if any(fnmatch.fnmatch(rel, g) for g in globs):
                return i
        return None

    ws_paths = {
        name: (root / spec["path"]).resolve()
        for name, spec in workspace["workspace"].get("dependencies", {}).items()
        if isinstance(spec, dict) and "path" in spec
    }
    for member in members:
        manifest = tomllib.loads((member / "Cargo.toml").read_text())
        mine = layer_of(member)
        rel = member.relative_to(root).as_posix()
        if mine is None:
            findings.append(f"{rel}: filed in no layer of [workspace.metadata.layers]")
            continue
        for section in ("dependencies", "dev-dependencies", "build-dependencies"):
            for name, spec in manifest.get(section, {}).items():
                path = None
                if isinstance(spec, dict) and spec.get("workspace"):
                    path = ws_paths.get(name)
                elif isinstance(spec, dict) and "path" in spec:
                    path = (member / spec["path"]).resolve()
                if path is None:
                    continue
                theirs = layer_of(path)
                if theirs is None or theirs >= mine:
                    findings.append(
                        f"{rel}/Cargo.toml [{section}] {name}: layer {theirs} is not below {rel}'s layer {mine}"
                    )
    return findings, members


def check(root: Path) -> list[str]:
    root = root.resolve()
    workspace = tomllib.loads((root / "Cargo.toml").read_text())
    findings, members = layer_findings(root, workspace)
    edges: list[Edge] = []
    for member in members:
        manifest = tomllib.loads((member / "Cargo.toml").read_text())
        for file in targets(member, manifest):
            edges += Crate(file).edges()
    allowed = {
        frozenset(c)
        for c in workspace["workspace"].get("metadata", {}).get("imports", {}).get("allowed_circles", [])
    }
    found = set()
    for comp in cycles(edges):
        inside = set(comp)
        rel = [p.relative_to(root).as_posix() for p in comp]
        found.add(frozenset(rel))
        if frozenset(rel) in allowed:
            continue
        findings.append(f"import circle of {len(comp)} files: {', '.join(rel)}")
        shown = set()
        for e in edges:
            if e.src in inside and e.dst in inside and (e.src, e.dst) not in shown:
                shown.add((e.src, e.dst))
                src, dst = e.src.relative_to(root).as_posix(), e.dst.relative_to(root).as_posix()
                findings.append(f"    {src}:{e.line} -> {dst}: {e.text}")
    for gone in sorted(sorted(c) for c in allowed - found):
        findings.append(f"allowed circle no longer found (remove or update it): {', '.join(gone)}")
    return findings


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("root", nargs="?", type=Path, default=Path(__file__).resolve().parents[1])
    args = parser.parse_args(argv)
    findings = check(args.root)
    for f in findings:
        print(f)
    return 1 if findings else 0


if __name__ == "__main__":
    sys.exit(main())
