"""The transition recorder (tools/record_transitions.py) and the fixtures it wrote for the
worker: real transitions, falls included, whose terminations the worker's rules reproduce."""

from __future__ import annotations

import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest

from autombpo_env_server.envs import PAPER_ENVS

TOOL = Path(__file__).resolve().parents[1] / "tools" / "record_transitions.py"
_spec = importlib.util.spec_from_file_location("record_transitions", TOOL)
recorder = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(recorder)


@pytest.mark.parametrize("name", list(PAPER_ENVS))
def test_recorder_output_reads_back_and_agrees_with_the_rules(name):
    stats, problems = recorder.record(name, 300, seed=99)
    assert problems == []
    doc = json.loads(stats["text"])
    assert doc["env"] == name and len(doc["transitions"]) == 300
    assert (stats["terminated"] == 0) == (name == "HalfCheetahBullet")


def test_f32_json_reads_back_exactly():
    rng = np.random.default_rng(0)
    xs = np.concatenate([rng.standard_normal(2000), 10.0 ** rng.uniform(-40, 38, 2000)]).astype(np.float32)
    xs = np.concatenate([xs, -xs, np.array([0.0, -0.0, 1e-45, 3.4028235e38], np.float32)])
    for x in xs:
        s = recorder.f32_json(x)
        assert np.float32(float(json.loads(s))).tobytes() == x.tobytes(), s


@pytest.mark.parametrize("name", list(PAPER_ENVS))
def test_committed_fixture_is_consistent(name):
    path = recorder.DEFAULT_OUT / f"{name}.json"
    assert path.is_file(), f"{path} missing: run tools/record_transitions.py"
    doc = json.loads(path.read_text())
    paper = PAPER_ENVS[name]
    assert (doc["env"], doc["obs_dim"], doc["act_dim"]) == (name, paper.obs_dim, paper.act_dim)
    assert len(doc["transitions"]) >= 250
    terminated = 0
    for t in doc["transitions"]:
        obs, act, nxt = (np.array(t[k], np.float32) for k in ("obs", "act", "next_obs"))
        assert obs.shape == nxt.shape == (paper.obs_dim,) and act.shape == (paper.act_dim,)
        assert recorder.terminated_by_known_rules(name, nxt) == t["terminated"]
        terminated += t["terminated"]
    assert (terminated > 0) == (name != "HalfCheetahBullet")
