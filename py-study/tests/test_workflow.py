"""The study's workflow (workflow/Snakefile) over its protocol files, against the committed
results: the protocols are what the committed results hold, Snakemake finds nothing to do on
them, and a missing unit reruns that unit and what is derived from it, nothing else."""

import json
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import yaml

from autombpo_study import unit
from autombpo_study.results import runs_of
from autombpo_study.workflow import Study

ROOT = Path(__file__).resolve().parents[2]
CONFIG = yaml.safe_load((ROOT / "workflow" / "study.yaml").read_text())


def study(**overrides) -> Study:
    return Study({**CONFIG, **overrides}, ROOT)


def dry_run(*args: str) -> dict[str, int]:
    """Rule -> jobs Snakemake would run."""
    out = subprocess.run([sys.executable, "-m", "snakemake", "-s", "workflow/Snakefile", "--cores", "2", "--dry-run",
                          *args], cwd=ROOT, capture_output=True, text=True)
    assert out.returncode == 0, out.stdout + out.stderr
    if "Nothing to be done" in out.stdout + out.stderr:
        return {}
    stats = out.stdout[out.stdout.index("Job stats:"):].split("\n\n")[0]
    return {m[1]: int(m[2]) for m in re.finditer(r"^(\w+)\s+(\d+)$", stats, flags=re.M) if m[1] != "total"}


@pytest.fixture
def copy(tmp_path: Path) -> Path:
    """The committed study in a folder of its own, to remove files from, every file of the same
    time (a checkout's times are the order git wrote the files in)."""
    shutil.copytree(ROOT / "docs" / "study", tmp_path / "study")
    for f in (tmp_path / "study").rglob("*"):
        os.utime(f, (1e9, 1e9))
    return tmp_path / "study"


def test_every_committed_result_is_a_unit_of_its_protocol_on_its_seeds() -> None:
    s = study()
    chunks = {(c.protocol, c.arm, c.k): c for c in s.chunks()}
    committed = sorted((ROOT / "docs" / "study").glob("protocol-*/results/*/c*.json"))
    assert len(committed) == len(chunks) == 66
    for path in committed:
        c = chunks[(path.parents[2].name, path.parent.name, int(path.stem[1:]))]
        assert sorted(runs_of(json.loads(path.read_text()))) == c.seeds, path


def test_the_committed_study_has_nothing_left_to_do(copy: Path) -> None:
    assert dry_run("--config", f"study={copy}") == {}


def test_no_unit_reruns_for_the_checkouts_file_times() -> None:
    """Only what is derived may run again for file times (and it writes the same bytes:
    test_committed.py)."""
    assert set(dry_run()) <= {"tables", "report", "grid", "all"}


def test_a_missing_result_reruns_its_unit_its_protocols_tables_and_the_report(copy: Path) -> None:
    (copy / "protocol-2" / "results" / "mbpo" / "c1.json").unlink()
    assert dry_run("--config", f"study={copy}") == {"chunk": 1, "tables": 1, "report": 1, "all": 1}


def test_a_missing_training_record_reruns_the_run_and_its_controllers_chunks(copy: Path) -> None:
    (copy / "protocol-1" / "units" / "train-s2.json").unlink()
    # autombpo-s2 and untrained-s2 (4 chunks each), long-autombpo-s2 (2), protocol 2's argmax-s2
    # and sample-s2 (2 each).
    assert dry_run("--config", f"study={copy}") == {"train": 1, "chunk": 14, "tables": 2, "report": 1, "all": 1}


def test_make_study_eval_reevaluates_the_shipped_controllers_committed_chunks() -> None:
    assert dry_run("reeval") == {"reeval_chunk": 18, "reeval": 1}


def test_the_shared_tables_derive_from_the_units_records_as_committed(copy: Path) -> None:
    s = study(study=str(copy))
    for protocol in s.protocols:
        for table in ("machines.tsv", "durations.tsv"):
            (copy / protocol / table).unlink()
        unit.tables(s, protocol)
        for table in ("machines.tsv", "durations.tsv"):
            assert (copy / protocol / table).read_text() == (ROOT / "docs" / "study" / protocol / table).read_text()


def test_a_unit_lands_its_file_whole_by_rename(tmp_path: Path) -> None:
    path = tmp_path / "results" / "mbpo" / "c0.json"
    unit.write_atomic(path, "{}\n")
    unit.write_record(tmp_path / "units" / "mbpo" / "c0.json", ["abc"], [12])
    assert path.read_text() == "{}\n"
    assert json.loads((tmp_path / "units" / "mbpo" / "c0.json").read_text()) == {"machines": ["abc"], "seconds": [12]}
    assert not list(tmp_path.rglob(".*.tmp"))


def test_the_smoke_check_runs_one_chunk_of_every_arm() -> None:
    check = yaml.safe_load((ROOT / "workflow" / "check.yaml").read_text())
    s = study(**check)
    assert {c.k for c in s.chunks()} == {0} and len(s.chunks()) == 15 + 8
    assert not s.grid and s.study == ROOT / "target" / "study-check" / "study"


def test_the_slurm_profile_runs_the_same_workflow(copy: Path) -> None:
    """make test-cluster runs it on a cluster; here, its units' time limits and whole nodes."""
    assert dry_run("--profile", "workflow/profiles/slurm", "--config", f"study={copy}") == {}
    (copy / "protocol-1" / "results" / "pbt" / "c2.json").unlink()
    out = subprocess.run([sys.executable, "-m", "snakemake", "-s", "workflow/Snakefile", "--profile",
                          "workflow/profiles/slurm", "--dry-run", "--config", f"study={copy}"],
                         cwd=ROOT, capture_output=True, text=True, check=True).stdout
    chunk = out[out.index("rule chunk:"):].split("\n\n")[0]
    assert "runtime=180" in chunk and "slurm_extra=--exclusive" in chunk
