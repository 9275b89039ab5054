"""Reading what `make study` commits (docs/study/PROTOCOL.md, "Results"): the per-run results
under protocol-N/results/ARM/cK.json, the training kits under protocol-1/train-sS/, and the
bookkeeping beside them (durations.tsv, machines.tsv, the commit that added a protocol file).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import re
import subprocess
import tomllib
from pathlib import Path

import numpy as np


def runs_of(result: dict) -> dict[int, list[float]]:
    """Seed -> per-epoch returns of one chunk file (a baseline, an eval or a PBT result)."""
    if "controller_runs" in result:
        return {r["seed"]: r["returns"] for r in result["controller_runs"]}
    if "trajectories" in result:
        return {t["seed"]: t["returns"] for t in result["trajectories"]}
    seeds = result.get("seeds") or []
    if len(seeds) != len(result["runs"]):
        raise ValueError("a baseline result without its seeds")
    return dict(zip(seeds, result["runs"]))


def load_results(results: Path) -> tuple[dict[str, dict[int, list[float]]], dict[str, dict[int, dict]]]:
    """Each chunk file read once: arm -> seed -> per-epoch returns, and arm -> seed -> the
    per-hyper-step schedule a controller chose and how it acted (evaluation results only)."""
    arms: dict[str, dict[int, list[float]]] = {}
    chosen: dict[str, dict[int, dict]] = {}
    for arm_dir in sorted(p for p in results.iterdir() if p.is_dir()):
        runs: dict[int, list[float]] = {}
        for chunk in sorted(arm_dir.glob("c*.json")):
            result = json.loads(chunk.read_text())
            runs.update(runs_of(result))
            for run in result.get("controller_runs", []):
                if run.get("schedule"):
                    chosen.setdefault(arm_dir.name, {})[run["seed"]] = {
                        **run["schedule"], "returns": run["returns"], "acting": result.get("acting")}
        arms[arm_dir.name] = runs
    return arms, chosen


def finite(values) -> bool:
    return all(isinstance(v, (int, float)) and math.isfinite(v) for v in values)


def finals(arms: dict, name: str, seeds: list[int]) -> dict[int, float]:
    """Seed -> final-epoch return of the named arm's finished runs on `seeds`."""
    return {s: r[-1] for s, r in arms.get(name, {}).items() if s in seeds and r and finite(r)}


def curves(arms: dict, names: list[str], seeds: list[int]) -> np.ndarray:
    """The named arms' finished runs on `seeds` as a (runs, epochs) matrix; a failed run (a
    non-finite return) is left out, as the tables leave it out."""
    rows = [arms[a][s] for a in names for s in sorted(arms.get(a, {}))
            if s in seeds and arms[a][s] and finite(arms[a][s])]
    # An arm without a finished run is an empty matrix that still has a final column to take.
    return np.array(rows, dtype=float) if rows else np.empty((0, 1))


TRAJECTORY_FILE = re.compile(r"^ep(\d{6})-([0-9a-f]{16})\.bin$")


def csv_returns(path: Path, attempt: int) -> list[float]:
    """Per-epoch evaluation returns of one attempt in a hyper-episode's CSV record."""
    if not path.exists():
        return []
    by_epoch = {}
    with path.open(newline="") as f:
        for row in csv.DictReader(f):
            if row.get("attempt") == str(attempt) and row.get("charts/eval_return"):
                by_epoch[int(row["epoch"])] = float(row["charts/eval_return"])
    return [by_epoch[e] for e in sorted(by_epoch)]


def training_episodes(run_dir: Path, out: Path) -> int:
    """Adds to OUT (JSON lines) the per-epoch returns of every complete hyper-episode of a
    training run dir that OUT lacks, from the CSV rows of the attempt that counted (the one its
    trajectory file names). A training kit keeps them, since it drops the trajectories of finished
    stages. Returns the number of episodes OUT holds."""
    known: dict[int, dict] = {}
    if out.exists():
        for line in out.read_text().splitlines():
            record = json.loads(line)
            known[record["episode"]] = record
    n_epochs = tomllib.loads((run_dir / "config.toml").read_text())["mbpo"]["n_epochs"]
    for path in sorted((run_dir / "trajectories").glob("ep*.bin")):
        match = TRAJECTORY_FILE.match(path.name)
        if not match or int(match[1]) in known:
            continue
        episode, attempt = int(match[1]), int(match[2], 16)
        returns = csv_returns(run_dir / "csv" / f"train-episode-{episode:04}.csv", attempt)
        if len(returns) == n_epochs:
            known[episode] = {"episode": episode, "attempt": attempt, "returns": returns}
    out.write_text("".join(json.dumps(known[e]) + "\n" for e in sorted(known)))
    return len(known)


def read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def training(docs: Path) -> dict:
    """Per training kit: its learner seed, the stage means (mean over a stage's hyper-episodes of
    their mean return over epochs, what `best` is chosen on), the final-epoch mean of each stage
    where the kit holds all its episodes' returns, and the best stage."""
    out = {}
    for kit in sorted(p for p in docs.glob("train-*") if (p / "state.json").exists()):
        state = json.loads((kit / "state.json").read_text())
        episodes = {r["episode"]: r["returns"] for r in read_jsonl(kit / "episodes.jsonl")}
        stages = []
        for record in read_jsonl(kit / "stages.jsonl"):
            finals_ = [episodes[e][-1] for e in record["episodes"] if e in episodes]
            stages.append({
                "stage": record["stage"],
                "episodes": len(record["episodes"]),
                "mean_return": record["mean_return"],
                "final_mean": float(np.mean(finals_)) if len(finals_) == len(record["episodes"]) else None,
                "ppo_loss": record.get("ppo_loss"),
                "clip_fraction": record.get("clip_fraction"),
            })
        out[kit.name] = {
            "learner_seed": state.get("seed"),
            "finished": bool(state.get("finished")),
            "best_stage": state.get("best_stage"),
            "best_return": state.get("best_return"),
            "stages": stages,
        }
    return out


def protocol_commit(docs: Path, name: str = "PROTOCOL.md") -> str | None:
    """The commit that added the protocol file `name` beside the protocol's folder `docs`."""
    protocol = (docs.parent / name).resolve()
    try:
        out = subprocess.run(
            ["git", "log", "--diff-filter=A", "--format=%H", "--", str(protocol)],
            capture_output=True, text=True, check=True, cwd=protocol.parent,
        )
    except (OSError, subprocess.CalledProcessError):
        return None
    commits = out.stdout.split()
    return commits[-1] if commits else None


def hours_by_phase(durations: Path) -> dict[str, float]:
    """Lines "name<TAB>seconds" summed by name, in hours."""
    seconds: dict[str, int] = {}
    for line in durations.read_text().splitlines():
        name, secs = line.split("\t")
        seconds[name] = seconds.get(name, 0) + int(secs)
    return {k: round(v / 3600, 3) for k, v in sorted(seconds.items())}


def machine_tags(docs: Path) -> dict[str, str]:
    """Unit -> the machine that made its result (DOCS/machines.tsv; a unit's last line counts)."""
    path = docs / "machines.tsv"
    tags = {}
    if path.exists():
        for line in path.read_text().splitlines():
            unit, _, ident = line.partition("\t")
            tags[unit] = ident
    return tags


def machines_by_chunk(docs: Path) -> dict[str, dict[str, str | None]]:
    """Arm -> chunk -> the machine that made it (None where none was recorded)."""
    tags = machine_tags(docs)
    out: dict[str, dict[str, str | None]] = {}
    for chunk in sorted((docs / "results").glob("*/c*.json")):
        out.setdefault(chunk.parent.name, {})[chunk.stem] = tags.get(f"{chunk.parent.name}/{chunk.stem}")
    return out


def report_main(report, table, folder: str) -> None:
    """A protocol report's command line: its docs folder (`folder`, e.g. docs/study/protocol-2)
    and `--durations`; writes the summary with its plots, prints the table and the decision."""
    parser = argparse.ArgumentParser()
    parser.add_argument("docs", type=Path, help=f"the protocol's folder ({folder})")
    parser.add_argument("--durations", type=Path)
    args = parser.parse_args()
    summary = report(args.docs, args.durations, draw=True)
    print(table(summary))
    print(json.dumps(summary["decision"]))
