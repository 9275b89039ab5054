"""The study's units behind one secure router: QUIC with TLS, a password per role and the ACL of
deploy/zenohd/router.json5, as deploy/slurm/autombpo.sbatch's run has, for the whole workflow.
On Slurm, units share nodes (each a job of its own cores), so none may listen on a node's
loopback without credentials; here every unit's learner logs in as a client learner, its
worker and monitor with their roles' bundles, and its env server serves its worker over an
owner-only unix socket (autombpo_study.unit).

    python -m autombpo_study.router --secrets DIR --host HOST [--port N] [--bundles DIR]
                                    [--bin DIR] -- SNAKEMAKE_ARGS...

makes the role bundles from the secrets (deploy/zenohd/make-bundles.sh; the secrets'
credentials.txt needs a `learner` line), starts the router where this runs, runs snakemake with
the bundles in its config, and stops the router when snakemake ends. A router that dies is
started again on the same port (its clients reconnect by themselves); the units' processes
reach it as HOST, which the router certificate must name.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
# How long a router has to bind its listeners before the workflow is given up.
READY_SECS = 60


class RouterError(Exception):
    pass


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("", 0))
        return s.getsockname()[1]


def make_bundles(secrets: Path, endpoint: str, bundles: Path) -> None:
    credentials = secrets / "credentials.txt"
    if not credentials.is_file():
        raise RouterError(f"{credentials} is missing (deploy/zenohd/make-test-certs.sh makes a test set)")
    roles = {line.split(":", 1)[0] for line in credentials.read_text().splitlines() if ":" in line}
    for role in ("learner", "worker"):
        if role not in roles:
            raise RouterError(f"{credentials} has no '{role}' line: the units' learners log in as client "
                              f"learners and their workers as plain workers (deploy/README.md, \"The study on Slurm\")")
    made = subprocess.run([str(ROOT / "deploy" / "zenohd" / "make-bundles.sh"), str(secrets), endpoint, str(bundles)],
                          capture_output=True, text=True)
    if made.returncode != 0:
        raise RouterError(made.stderr.strip() or f"make-bundles.sh exited {made.returncode}")


class Router:
    """The router process, restarted on the same port whenever it exits until stopped."""

    def __init__(self, learner: Path, config: Path, log: Path):
        self.cmd = [str(learner), "router", "--zenoh-config", str(config)]
        self.log = log
        self.proc: subprocess.Popen | None = None
        self.stopping = threading.Event()
        self.restarts = 0

    def start(self) -> None:
        """Starts the router and returns once it serves (its `router serving` line)."""
        offset = self.log.stat().st_size if self.log.exists() else 0
        with self.log.open("a") as out:
            self.proc = subprocess.Popen(self.cmd, stdout=out, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + READY_SECS
        while True:
            with self.log.open() as f:
                f.seek(offset)
                if "router serving" in f.read():
                    return
            if self.proc.poll() is not None:
                raise RouterError(f"the router exited {self.proc.returncode} before serving: {self.tail()}")
            if time.monotonic() > deadline:
                raise RouterError(f"the router did not serve within {READY_SECS} s: {self.tail()}")
            time.sleep(0.2)

    def supervise(self) -> None:
        while not self.stopping.is_set():
            if self.proc is not None and self.proc.poll() is not None and not self.stopping.is_set():
                self.restarts += 1
                print(f"study-router: the router exited {self.proc.returncode}; starting it again "
                      f"(restart {self.restarts})", file=sys.stderr, flush=True)
                try:
                    self.start()
                except RouterError as e:
                    print(f"study-router: {e}", file=sys.stderr, flush=True)
                    time.sleep(1)
            self.stopping.wait(0.5)

    def stop(self) -> None:
        self.stopping.set()
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()

    def tail(self) -> str:
        """The log's last lines, or its error line where a backtrace follows it (RUST_BACKTRACE)."""
        lines = self.log.read_text().splitlines() if self.log.exists() else ["no log"]
        errors = [line for line in lines if line.startswith("Error: ")]
        return errors[-1] if errors else " | ".join(lines[-5:])


def with_config(args: list[str], item: str) -> list[str]:
    """snakemake's arguments with `item` among its --config values: a second --config would
    replace the first's, and after a bare `--` come the targets."""
    if "--config" in args:
        at = args.index("--config") + 1
        return [*args[:at], item, *args[at:]]
    at = args.index("--") if "--" in args else len(args)
    return [*args[:at], "--config", item, *args[at:]]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m autombpo_study.router", description=__doc__.split("\n\n")[0])
    p.add_argument("--secrets", type=Path, required=True, help="tls/ca.crt, tls/router.{crt,key}, credentials.txt")
    p.add_argument("--host", required=True, help="this host's name as the units' nodes reach it (the router certificate names it)")
    p.add_argument("--port", type=int, default=0, help="the router's UDP port (default: a free one)")
    p.add_argument("--bundles", type=Path, default=Path("study-router"), help="where the role bundles go, on a filesystem every node sees (default ./study-router)")
    p.add_argument("--bin", type=Path, default=ROOT / "target" / "release", help="the built binaries (default target/release)")
    p.add_argument("snakemake", nargs=argparse.REMAINDER, help="-- then snakemake's arguments")
    args = p.parse_args(argv)
    rest = args.snakemake[1:] if args.snakemake[:1] == ["--"] else args.snakemake
    bundles = args.bundles.resolve()
    endpoint = f"quic/{args.host}:{args.port or free_udp_port()}"
    try:
        make_bundles(args.secrets, endpoint, bundles)
        router = Router(args.bin.resolve() / "autombpo-learner", bundles / "router" / "router.json5", bundles / "router.log")
        router.start()
    except RouterError as e:
        print(f"study-router: {e}", file=sys.stderr)
        return 1
    print(f"study-router: serving the units on {endpoint} (bundles in {bundles})", flush=True)
    supervisor = threading.Thread(target=router.supervise, daemon=True)
    supervisor.start()
    snakemake = Path(sys.executable).with_name("snakemake")
    try:
        rc = subprocess.run([str(snakemake), "-s", str(ROOT / "workflow" / "Snakefile"),
                             *with_config(rest, f"router_bundles={bundles}")]).returncode
    finally:
        router.stop()
        supervisor.join()
    return rc


if __name__ == "__main__":
    sys.exit(main())
