"""Env stepping through the env server over Zenoh against a plain in-process Python loop.

For each env, in interleaved rounds (the machines are noisy, so the figures of one round are
measured back to back):
  in_process        make_env + a Python loop of env.step with random actions
  server_step       the same through the server, one EnvStepRequest per step, Python client
  server_step_many  N envs on the server stepped by one EnvStepManyRequest per call
Resets after terminated/truncated are part of every loop.  Prints one JSON line per figure
(median over the rounds) with its ratio to in_process.

  python bench/bench_stepping.py [--envs Hopper HopperBullet] [--steps 2000] [--rounds 5]
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import zenoh

from autombpo_env_server.client import EnvClient, wait_for_server
from autombpo_env_server.envs import make_env
from autombpo_env_server.server import zenoh_config


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def start_server(port: int, server_id: str, log_path: Path) -> subprocess.Popen:
    script = Path(sys.executable).parent / "autombpo-env-server"
    cmd = [str(script)] if script.exists() else [sys.executable, "-m", "autombpo_env_server"]
    with open(log_path, "wb") as log:
        proc = subprocess.Popen(
            cmd + ["--listen", f"tcp/127.0.0.1:{port}", "--id", server_id, "--log-level", "WARNING"],
            stdout=log,
            stderr=subprocess.STDOUT,
        )
    deadline = time.monotonic() + 60
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"env server exited with {proc.returncode}; see {log_path}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.2):
                return proc
        except OSError:
            time.sleep(0.05)
    proc.kill()
    raise TimeoutError("env server did not start listening")


def in_process(name: str, steps: int, seed: int) -> float:
    env = make_env(name, seed)
    rng = np.random.default_rng(seed)
    low, high, dim = env.act_low, env.act_high, env.act_dim
    env.reset()
    t0 = time.perf_counter()
    for _ in range(steps):
        _, _, terminated, truncated = env.step(rng.uniform(low, high, dim).astype(np.float32))
        if terminated or truncated:
            env.reset()
    rate = steps / (time.perf_counter() - t0)
    env.close()
    return rate


def server_step(client: EnvClient, name: str, steps: int, seed: int) -> float:
    made = client.make(name, seed=seed, client="bench")
    h, low, high, dim = made.handle, made.act_low, made.act_high, made.act_dim
    rng = np.random.default_rng(seed)
    client.reset(h)
    t0 = time.perf_counter()
    for _ in range(steps):
        r = client.step(h, rng.uniform(low, high, dim).astype(np.float32))
        if r.terminated or r.truncated:
            client.reset(h)
    rate = steps / (time.perf_counter() - t0)
    client.close(h)
    return rate


def server_step_many(client: EnvClient, name: str, steps: int, seed: int, n_envs: int) -> float:
    made = [client.make(name, seed=seed + i, client="bench") for i in range(n_envs)]
    handles = [m.handle for m in made]
    low, high, dim = made[0].act_low, made[0].act_high, made[0].act_dim
    rng = np.random.default_rng(seed)
    for h in handles:
        client.reset(h)
    calls = max(1, steps // n_envs)
    t0 = time.perf_counter()
    for _ in range(calls):
        actions = rng.uniform(low, high, (n_envs, dim)).astype(np.float32)
        results = client.step_many(list(zip(handles, actions)))
        for h, r in zip(handles, results):
            if r.terminated or r.truncated:
                client.reset(h)
    rate = calls * n_envs / (time.perf_counter() - t0)
    for h in handles:
        client.close(h)
    return rate


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--envs", nargs="+", default=["Hopper", "HopperBullet"])
    p.add_argument("--steps", type=int, default=2000, help="env steps per figure per round")
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--many", type=int, default=10, help="envs per step_many call")
    p.add_argument("--connect", default=None, help="use a running server at this endpoint (needs --server-id)")
    p.add_argument("--server-id", default=None)
    args = p.parse_args()

    proc = None
    if args.connect:
        if not args.server_id:
            p.error("--connect needs --server-id")
        endpoint, server_id = args.connect, args.server_id
    else:
        port = free_port()
        endpoint, server_id = f"tcp/127.0.0.1:{port}", f"bench-{os.getpid()}"
        proc = start_server(port, server_id, Path(os.environ.get("TMPDIR", "/tmp")) / f"{server_id}.log")
    session = zenoh.open(zenoh_config("peer", [], [endpoint], scouting=False))
    try:
        wait_for_server(session, server_id, timeout=60)
        client = EnvClient(session, server_id, timeout=30)
        rates: dict[tuple[str, str], list[float]] = {}
        for name in args.envs:
            # Warm-up: the first make of a kind imports and loads its assets.
            in_process(name, 50, 0)
            server_step(client, name, 50, 0)
        for rnd in range(args.rounds):
            for name in args.envs:
                seed = 1000 * rnd
                for figure, fn in [
                    ("in_process", lambda: in_process(name, args.steps, seed)),
                    ("server_step", lambda: server_step(client, name, args.steps, seed)),
                    (f"server_step_many{args.many}", lambda: server_step_many(client, name, args.steps, seed, args.many)),
                ]:
                    rates.setdefault((name, figure), []).append(fn())
        for name in args.envs:
            base = statistics.median(rates[(name, "in_process")])
            for (env, figure), values in rates.items():
                if env != name:
                    continue
                med = statistics.median(values)
                print(
                    json.dumps(
                        {
                            "env": name,
                            "figure": figure,
                            "steps_per_s": round(med, 1),
                            "us_per_step": round(1e6 / med, 1),
                            "ratio_vs_in_process": round(med / base, 3),
                            "rounds": [round(v, 1) for v in values],
                            "steps_per_round": args.steps,
                        }
                    ),
                    flush=True,
                )
        client.undeclare()
    finally:
        session.close()
        if proc is not None:
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=20)
    return 0


if __name__ == "__main__":
    sys.exit(main())
