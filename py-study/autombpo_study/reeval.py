"""make study-eval's checks: a re-evaluated chunk against its committed result, bit for bit
where the machine that made it runs it again, and otherwise how far the re-evaluated returns are
from the committed ones (Welch and paired by seed).
"""

from __future__ import annotations

import json
import math
import sys
from pathlib import Path

from .results import runs_of
from .stats import describe, fmt, tests


def same(committed: Path, new: Path) -> bool:
    """Whether the two results hold the same seeds with bit-identical returns (says where not)."""
    a, b = runs_of(json.loads(committed.read_text())), runs_of(json.loads(new.read_text()))
    if a != b:
        diff = sorted(s for s in set(a) | set(b) if a.get(s) != b.get(s))
        print(f"{new}: returns differ from {committed} on seeds {diff}", file=sys.stderr)
        return False
    return True


def compare(docs: Path, reeval: Path, arms: list[str] | None = None) -> dict:
    """Per re-evaluated arm (those named, else every one in REEVAL): the committed and the
    re-evaluated final returns on the same seeds, described, and tested (Welch, paired by seed,
    Mann-Whitney; a test of identical samples gives None)."""
    out = {}
    for arm_dir in sorted(p for p in reeval.iterdir() if p.is_dir() and (not arms or p.name in arms)):
        new, old = {}, {}
        for chunk in sorted(arm_dir.glob("c*/eval.json")):
            committed = docs / "results" / arm_dir.name / f"{chunk.parent.name}.json"
            if committed.exists():
                new.update(runs_of(json.loads(chunk.read_text())))
                old.update(runs_of(json.loads(committed.read_text())))
        seeds = sorted(set(new) & set(old))
        if not seeds:
            continue
        identical = sum(new[s] == old[s] for s in seeds)
        out[arm_dir.name] = {
            "seeds": len(seeds),
            "identical": identical,
            "committed": describe(old, seeds),
            "reevaluated": describe(new, seeds),
            "tests": {k: None if isinstance(v, float) and math.isnan(v) else v
                      for k, v in tests({s: new[s][-1] for s in seeds}, {s: old[s][-1] for s in seeds}).items()},
        }
    return out


def interval(d: dict) -> str:
    return f"{fmt(d.get('final_mean'))} ± {fmt(d.get('final_ci95'))}" if d.get("final_ci95") is not None else "—"


def compare_table(result: dict) -> str:
    lines = ["| arm | seeds | same bits | committed final | re-evaluated final | Welch p | paired p |",
             "| --- | --- | --- | --- | --- | --- | --- |"]
    for arm, d in result.items():
        t = d["tests"]
        lines.append(f"| {arm} | {d['seeds']} | {d['identical']} | {interval(d['committed'])} | "
                     f"{interval(d['reevaluated'])} | {fmt(t.get('welch_p'), 3)} | {fmt(t.get('paired_p'), 3)} |")
    return "\n".join(lines)
