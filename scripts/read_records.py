"""Reads a run's records back as their users' tools do and prints what they hold, as JSON.

    .venv/bin/python scripts/read_records.py RUN_DIR

TensorBoard's own reader (the `tensorboard` package's EventAccumulator) loads every run under
RUN_DIR/tensorboard, and the csv module every file under RUN_DIR/csv:

    {"tensorboard": {"<run>": {"<tag>": [step, ...]}}, "csv": {"<file>": {"columns": [...], "rows": N}}}
"""

import csv
import json
import sys
from pathlib import Path

from tensorboard.backend.event_processing import event_accumulator


def tensorboard_runs(root: Path) -> dict:
    runs = {}
    for events in sorted(root.rglob("events.out.tfevents.*")):
        run = events.parent.relative_to(root).as_posix()
        if run in runs:
            continue
        # Every scalar, not TensorBoard's default sample of 10 000 a tag.
        acc = event_accumulator.EventAccumulator(str(events.parent), size_guidance={event_accumulator.SCALARS: 0})
        acc.Reload()
        runs[run] = {tag: [e.step for e in acc.Scalars(tag)] for tag in acc.Tags()["scalars"]}
    return runs


def csv_tables(root: Path) -> dict:
    tables = {}
    for path in sorted(root.glob("*.csv")):
        with path.open(newline="") as f:
            reader = csv.DictReader(f)
            rows = list(reader)
        tables[path.name] = {"columns": reader.fieldnames or [], "rows": len(rows)}
    return tables


def main() -> None:
    if len(sys.argv) != 2:
        sys.exit(__doc__)
    run_dir = Path(sys.argv[1])
    print(json.dumps({"tensorboard": tensorboard_runs(run_dir / "tensorboard"), "csv": csv_tables(run_dir / "csv")}))


if __name__ == "__main__":
    main()
