"""scripts/study.sh's training kit: which trajectories a fresh machine needs to resume a run.

The shell function runs as it is in the script (extracted by name), on a run dir of empty files.
"""

import subprocess
from pathlib import Path

import pytest

STUDY = Path(__file__).resolve().parents[1] / "study.sh"


def kit_trajectories(run: Path, kit: Path) -> set[str]:
    script = f"""
set -euo pipefail
eval "$(sed -n '/^kit_trajectories() {{/,/^}}/p' '{STUDY}')"
kit_trajectories '{run}' '{kit}'
"""
    subprocess.run(["bash", "-c", script], check=True)
    folder = kit / "trajectories"
    return {p.name for p in folder.iterdir()} if folder.is_dir() else set()


def run_dir(tmp_path: Path, algorithm: str, stage: int) -> Path:
    run = tmp_path / "run"
    (run / "trajectories").mkdir(parents=True)
    (run / "state.json").write_text(f'{{\n  "run": "r",\n  "stage": {stage},\n  "finished": false\n}}\n')
    (run / "config.toml").write_text(f'[learner]\nepisodes_per_stage = 20\nalgorithm = "{algorithm}"\n')
    for name in ["ep000003-00000000000000aa.bin", "ep000021-00000000000000bb.bin", "ep000022-00000000000000cc-incomplete.bin"]:
        (run / "trajectories" / name).write_bytes(b"")
    return run


def test_a_ppo_kit_keeps_only_the_finished_episodes_of_the_stage_in_progress(tmp_path: Path) -> None:
    run, kit = run_dir(tmp_path, "ppo", stage=1), tmp_path / "kit"
    (kit / "trajectories").mkdir(parents=True)
    (kit / "trajectories" / "ep000003-00000000000000aa.bin").write_bytes(b"")
    assert kit_trajectories(run, kit) == {"ep000021-00000000000000bb.bin"}


@pytest.mark.parametrize("stage", [1, 4])
def test_a_ror_kit_keeps_every_earlier_stage_for_its_replay_memory(tmp_path: Path, stage: int) -> None:
    run, kit = run_dir(tmp_path, "ror", stage=stage), tmp_path / "kit"
    assert kit_trajectories(run, kit) == {"ep000003-00000000000000aa.bin", "ep000021-00000000000000bb.bin"}
