"""deploy/slurm/study.sbatch runs each unit of scripts/study.sh under the phase that holds it:
a unit under another phase matches nothing there, and its task ends without running it."""

import subprocess
from pathlib import Path

SBATCH = Path(__file__).resolve().parents[2] / "deploy" / "slurm" / "study.sbatch"

# One unit of each kind scripts/study.sh names (STUDY_LIST), and the phase that runs it.
UNITS = {
    "baseline": "baseline",
    "grid-b0.05-g20-m25": "grid",
    "train-s2": "train",
    "train-ror": "ror",
    "ror/c1": "ror",
    "mbpo/c0": "arms",
    "best-fixed/c3": "arms",
    "autombpo-s1/c2": "arms",
    "untrained-s3/c0": "arms",
    "long-mbpo/c1": "long",
    "long-autombpo-s2/c0": "long",
    "pbt/c3": "pbt",
    "p2/mbpo/c0": "p2",
    "p2/argmax-s1/c1": "p2",
    "p2/sample-s3/c0": "p2",
}


def phase_of(unit: str) -> str:
    text = SBATCH.read_text()
    block = text[text.index('case "$unit" in'):text.index("esac", text.index('case "$unit" in')) + 4]
    out = subprocess.run(["bash", "-c", f'unit="$1"; {block}; echo "$phase"', "-", unit],
                         capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_every_kind_of_unit_runs_under_its_own_phase() -> None:
    assert {unit: phase_of(unit) for unit in UNITS} == UNITS
