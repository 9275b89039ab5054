"""Fixtures: live env-server subprocesses on loopback and client sessions connected to them.

Every wait has a timeout, multicast scouting is off on both sides, and each server logs to a
file (a pipe nobody reads would block the server once it filled up)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import pytest
import zenoh

from autombpo_env_server.client import EnvClient, wait_for_server
from autombpo_env_server.server import zenoh_config

SERVER_SCRIPT = Path(sys.executable).parent / "autombpo-env-server"
STARTUP_TIMEOUT_S = 60.0
EXIT_TIMEOUT_S = 20.0


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_for_port(port: int, proc: subprocess.Popen, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"env server exited with {proc.returncode} before listening")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"env server did not listen on port {port} within {timeout} s")


@dataclass
class LiveServer:
    proc: subprocess.Popen
    server_id: str
    endpoint: str
    log_path: Path
    session: zenoh.Session
    client: EnvClient

    def log_text(self) -> str:
        return self.log_path.read_text(errors="replace")

    def terminate(self) -> int:
        """SIGTERM and wait; returns the exit status (kills after the timeout)."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=EXIT_TIMEOUT_S)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=EXIT_TIMEOUT_S)
                raise
        return self.proc.returncode


def start_server(log_dir: Path, server_id: str, *extra: str) -> LiveServer:
    assert SERVER_SCRIPT.exists(), f"{SERVER_SCRIPT} missing: pip install -e py-env-server[test]"
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    log_path = log_dir / f"{server_id}.log"
    with open(log_path, "wb") as log_file:
        proc = subprocess.Popen(
            [str(SERVER_SCRIPT), "--listen", endpoint, "--id", server_id, *extra],
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
    try:
        wait_for_port(port, proc, STARTUP_TIMEOUT_S)
        session = zenoh.open(zenoh_config("peer", [], [endpoint], scouting=False))
        wait_for_server(session, server_id, timeout=STARTUP_TIMEOUT_S)
    except BaseException:
        proc.kill()
        proc.wait(timeout=EXIT_TIMEOUT_S)
        raise
    return LiveServer(proc, server_id, endpoint, log_path, session, EnvClient(session, server_id, timeout=30.0))


def stop_server(srv: LiveServer) -> None:
    try:
        srv.client.undeclare()
        srv.session.close()
    finally:
        if srv.proc.poll() is None:
            srv.terminate()


@pytest.fixture(scope="session")
def live(tmp_path_factory) -> LiveServer:
    """The shared server: default limits."""
    srv = start_server(tmp_path_factory.mktemp("srv"), f"test-main-{os.getpid()}")
    yield srv
    stop_server(srv)


@pytest.fixture(scope="session")
def small(tmp_path_factory) -> LiveServer:
    """A server with tight limits, for Full and TooLarge."""
    srv = start_server(
        tmp_path_factory.mktemp("srv-small"),
        f"test-small-{os.getpid()}",
        "--max-envs",
        "2",
        "--max-payload-bytes",
        "4096",
    )
    yield srv
    stop_server(srv)
