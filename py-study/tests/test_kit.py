"""A training run's kit (autombpo_study.unit): which trajectories a fresh machine needs to
resume a run, on a run dir of empty files, and a kit that restores into an empty run dir."""

import json
from pathlib import Path

import pytest

from autombpo_study import unit


def kit_trajectories(run: Path, kit: Path) -> set[str]:
    unit.kit_trajectories(run, kit)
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


def test_a_kit_without_trajectories_keeps_no_folder_for_them(tmp_path: Path) -> None:
    run, kit = run_dir(tmp_path, "ppo", stage=2), tmp_path / "kit"
    assert kit_trajectories(run, kit) == set() and not (kit / "trajectories").exists()


def test_a_kit_restores_into_an_empty_run_dir_but_never_over_one(tmp_path: Path) -> None:
    run, kit, baseline = tmp_path / "run", tmp_path / "kit", tmp_path / "baseline.json"
    (kit / "checkpoints").mkdir(parents=True)
    (kit / "state.json").write_text(json.dumps({"stage": 1, "finished": False}))
    (kit / "config.toml").write_text("[learner]\n")
    (kit / "checkpoints" / "best.ot").write_bytes(b"b")
    (kit / "episodes.jsonl").write_text("")
    baseline.write_text("{}")
    unit.kit_restore(run, kit, baseline)
    assert sorted(p.name for p in run.iterdir()) == ["baseline.json", "checkpoints", "config.toml", "state.json"]
    (run / "state.json").write_text(json.dumps({"stage": 3, "finished": False}))
    unit.kit_restore(run, kit, baseline)
    assert json.loads((run / "state.json").read_text())["stage"] == 3
    assert not unit.finished(run)
