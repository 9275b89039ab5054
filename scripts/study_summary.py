"""The summary of `make study`: the report's summary.json (controller against MBPO on the
held-out seeds, the training fifths) with the study's wall time and this machine added.

    python3 scripts/study_summary.py study-results > docs/study/summary.json
"""

import json
import os
import platform
import sys
from pathlib import Path


def machine() -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    memory = ""
    try:
        kb = int(Path("/proc/meminfo").read_text().split()[1])
        memory = f", {kb / 2**20:.0f} GiB"
    except (OSError, ValueError, IndexError):
        pass
    return f"{os.cpu_count()} vCPU {model}{memory}, {platform.system()} {platform.release()}"


def main() -> None:
    out = Path(sys.argv[1])
    summary = json.loads((out / "report" / "summary.json").read_text())
    # Paths relative to the repository, so the committed summary names no machine's folders.
    root = out.resolve().parent
    for key in ("run_dir", "training_run"):
        if summary.get(key):
            summary[key] = os.path.relpath(summary[key], root)
    seconds = {}
    durations = out / "durations.tsv"
    if durations.exists():
        for line in durations.read_text().splitlines():
            name, secs = line.split("\t")
            seconds[name] = seconds.get(name, 0) + int(secs)
    summary["hours"] = round(sum(seconds.values()) / 3600, 3)
    summary["hours_by_phase"] = {k: round(v / 3600, 3) for k, v in seconds.items()}
    summary["machine"] = machine()
    print(json.dumps(summary, indent=2))


if __name__ == "__main__":
    main()
