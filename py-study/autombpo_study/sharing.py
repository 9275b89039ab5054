"""Which of protocol 3's paired runs ran on one machine (PROTOCOL-3.md, "How it runs"). The arms
of a seed within a phase share a machine by construction (a phase chunk runs on one); across
phases they may not, and an evaluation's bits are its machine's, so each comparison across
phases reports how many of its pairs do. A landed chunk file names its machine under `landed`
(autombpo_study.unit's phase chunk); a file without one is a run of a machine not recorded.
"""

from __future__ import annotations

import json
from pathlib import Path

from .results import runs_of


def run_machines(results: Path) -> dict[str, dict[int, str | None]]:
    """Arm -> seed -> the machine that made that run (None where its file names none); a PBT
    file's every member seed is its population's machine."""
    out: dict[str, dict[int, str | None]] = {}
    for path in sorted(results.glob("*/c*.json")):
        result = json.loads(path.read_text())
        machine = (result.get("landed") or {}).get("machine")
        out.setdefault(path.parent.name, {}).update({s: machine for s in runs_of(result)})
    return out


def on_one_machine(machines: dict[str, dict[int, str | None]], x: list[str], y: list[str], seeds: list[int]) -> dict:
    """Of the pairs on `seeds` (side x's runs against side y's, a pooled side by all its arms'
    runs of the seed), how many ran on one machine, and how many name no machine for a run."""
    same = unknown = 0
    for s in seeds:
        made = [machines.get(a, {}).get(s) for a in (*x, *y)]
        if None in made:
            unknown += 1
        elif len(set(made)) == 1:
            same += 1
    return {"pairs": len(seeds), "one_machine": same, "machine_unknown": unknown}
