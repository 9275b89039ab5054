"""The study's secure router (autombpo_study.router): the bundles it makes, the router it starts
and starts again, and the units that will not run in a Slurm job without it. The units behind it
on a real Slurm are make test-cluster's `study` test."""

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
import yaml

from autombpo_study import router, unit
from autombpo_study.workflow import Study

ROOT = Path(__file__).resolve().parents[2]
BIN = ROOT / "target" / "debug"
SLOWDOWN = float(os.environ.get("AUTOMBPO_TEST_SLOWDOWN", "1"))


@pytest.fixture
def secrets(tmp_path: Path) -> Path:
    out = tmp_path / "secrets"
    subprocess.run([str(ROOT / "deploy" / "zenohd" / "make-test-certs.sh"), str(out), "localhost"], check=True,
                   capture_output=True)
    return out


def add_learner_line(secrets: Path) -> None:
    with (secrets / "credentials.txt").open("a") as f:
        f.write("learner:0123456789abcdef\n")


def test_its_config_item_joins_the_given_config_and_stays_before_the_targets():
    item = "router_bundles=/b"
    assert router.with_config(["--cores", "2"], item) == ["--cores", "2", "--config", item]
    assert router.with_config(["--config", "a=1", "b=2", "--", "t"], item) == ["--config", item, "a=1", "b=2", "--", "t"]
    assert router.with_config(["-n", "--", "t1", "t2"], item) == ["-n", "--config", item, "--", "t1", "t2"]


def test_secrets_without_a_learner_line_are_refused_by_name(secrets: Path, tmp_path: Path):
    with pytest.raises(router.RouterError, match="no 'learner' line"):
        router.make_bundles(secrets, "quic/localhost:7447", tmp_path / "zenoh")
    assert not (tmp_path / "zenoh").exists()


def test_a_router_that_dies_serves_again_on_its_port(secrets: Path, tmp_path: Path):
    add_learner_line(secrets)
    port = router.free_udp_port()
    router.make_bundles(secrets, f"quic/localhost:{port}", tmp_path / "zenoh")
    assert (tmp_path / "zenoh" / "learner" / "learner.json5").is_file()
    r = router.Router(BIN / "autombpo-learner", tmp_path / "zenoh" / "router" / "router.json5", tmp_path / "router.log")
    r.start()
    first = r.proc.pid
    supervisor = threading.Thread(target=r.supervise, daemon=True)
    supervisor.start()
    try:
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 60 * SLOWDOWN
        while (tmp_path / "router.log").read_text().count("router serving") < 2:
            assert time.monotonic() < deadline, f"not serving again: {r.tail()}"
            time.sleep(0.2)
        assert r.restarts == 1 and r.proc.pid != first
        assert f"quic/0.0.0.0:{port}" in (tmp_path / "router.log").read_text().splitlines()[-1]
    finally:
        r.stop()
        supervisor.join()
    assert r.proc.poll() is not None


def test_a_router_config_that_is_not_a_router_is_refused(secrets: Path, tmp_path: Path):
    add_learner_line(secrets)
    router.make_bundles(secrets, "quic/localhost:7447", tmp_path / "zenoh")
    r = router.Router(BIN / "autombpo-learner", tmp_path / "zenoh" / "learner" / "learner.json5", tmp_path / "router.log")
    with pytest.raises(router.RouterError, match='mode is "client", not "router"'):
        r.start()


def test_a_unit_in_a_slurm_job_will_not_listen_without_credentials(monkeypatch, tmp_path: Path):
    config = yaml.safe_load((ROOT / "workflow" / "check.yaml").read_text())
    config.update(study=str(tmp_path / "study"), out=str(tmp_path / "out"), bin=str(BIN), slots=1,
                  protocols=[], runtime={})
    monkeypatch.setenv("SLURM_JOB_ID", "1")
    runner = unit.Runner(Study(config, ROOT))
    with pytest.raises(SystemExit, match="needs the study's secure router"):
        runner.run("t", ["baseline", "--preset", "smoke"])
    assert not (tmp_path / "out" / "logs").exists()
