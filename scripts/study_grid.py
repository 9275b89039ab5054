"""The headroom grid of `make study` as a markdown table: per fixed schedule, the final-epoch
evaluation return over its seeds (mean, standard deviation, each seed), best first, beside
MBPO's own scaled schedule (the reward baseline's runs).

    python3 scripts/study_grid.py study-results/grid study-results/train/baseline.json
"""

import json
import statistics
import sys
from pathlib import Path


def row(name: str, runs: list[list[float]]) -> tuple[float, str]:
    finals = [r[-1] for r in runs if r]
    mean = statistics.fmean(finals) if finals else float("nan")
    std = statistics.stdev(finals) if len(finals) > 1 else float("nan")
    seeds = ", ".join(f"{x:.0f}" for x in finals)
    return mean, f"| {name} | {len(finals)} | {mean:.1f} | {std:.1f} | {seeds} |"


def main() -> None:
    grid, baseline = Path(sys.argv[1]), Path(sys.argv[2])
    rows = []
    for path in sorted(grid.glob("*/baseline.json")):
        rows.append(row(path.parent.name, json.loads(path.read_text())["runs"]))
    missing = sorted(p.name for p in grid.iterdir() if p.is_dir() and not (p / "baseline.json").exists()) if grid.is_dir() else []
    if baseline.exists():
        rows.append(row("MBPO's schedule (b0.05-g20-m50)", json.loads(baseline.read_text())["runs"]))
    rows.sort(key=lambda r: -r[0] if r[0] == r[0] else float("inf"))
    print("| schedule (β, G, model every) | seeds | final mean | std | per seed |")
    print("| --- | --- | --- | --- | --- |")
    for _, line in rows:
        print(line)
    if missing:
        print(f"\nNot finished: {', '.join(missing)}")


if __name__ == "__main__":
    main()
