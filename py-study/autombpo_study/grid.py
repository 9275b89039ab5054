"""The headroom grid as docs/study/grid.md: per fixed schedule, the final-epoch evaluation
return over its seeds (mean, standard deviation, each seed), best first, beside MBPO's own
schedule (the reward baseline's runs), from the recorded runs in docs/study/record/.
"""

from __future__ import annotations

import json
import statistics
from pathlib import Path


def row(name: str, runs: list[list[float]]) -> tuple[float, str]:
    finals = [r[-1] for r in runs if r]
    mean = statistics.fmean(finals) if finals else float("nan")
    std = statistics.stdev(finals) if len(finals) > 1 else float("nan")
    seeds = ", ".join(f"{x:.0f}" for x in finals)
    return mean, f"| {name} | {len(finals)} | {mean:.1f} | {std:.1f} | {seeds} |"


def table(record: Path) -> str:
    rows = [row(p.stem.removeprefix("grid-"), json.loads(p.read_text())["runs"]) for p in sorted(record.glob("grid-*.json"))]
    rows.append(row("MBPO's schedule (b0.05-g20-m50)", json.loads((record / "baseline.json").read_text())["runs"]))
    # A schedule without a finished run (a NaN mean) goes last.
    rows.sort(key=lambda r: -r[0] if r[0] == r[0] else float("inf"))
    lines = ["| schedule (β, G, model every) | seeds | final mean | std | per seed |", "| --- | --- | --- | --- | --- |"]
    return "\n".join(lines + [line for _, line in rows]) + "\n"
