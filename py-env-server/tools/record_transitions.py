"""Record real transitions of the six paper envs as JSON fixtures for the worker's tests (its
Rust termination functions must agree with the environments on them).

Writes <out>/<Env>.json:
  {"env": name, "obs_dim": n, "act_dim": m,
   "transitions": [{"obs": [...], "act": [...], "next_obs": [...], "terminated": bool}, ...]}
Values are the float32 numbers the server would send, written so that parsing the decimal as
f64 and rounding to f32 (what serde_json does) gives back the identical float32.

Episodes alternate between styles so that the fixture holds falls and ordinary steps: random
actions; a constant random bias plus noise per episode (the walkers fall forwards or
backwards); for Ant, a bouncing gait that leaves its healthy z range.  Episodes that do not end
by termination are cut after a few dozen steps, so one fixture spans many episodes.

  python tools/record_transitions.py [--out worker/tests/fixtures/transitions] [--n 300]
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

from autombpo_env_server.envs import PAPER_ENVS, make_env

REPO = Path(__file__).resolve().parents[2]
DEFAULT_OUT = REPO / "worker" / "tests" / "fixtures" / "transitions"
EPISODE_CAP = 60


def f32_json(x: np.float32) -> str:
    s = str(x)  # numpy's shortest repr that reads back as this float32
    if np.float32(float(s)) != x:
        s = repr(float(x))  # the exact decimal of the float32: always reads back exactly
    return s


def array_json(arr: np.ndarray) -> str:
    assert np.isfinite(arr).all(), "JSON has no NaN or infinity"
    return "[" + ",".join(f32_json(x) for x in arr.astype(np.float32)) + "]"


def policy(style: str, t: int, rng: np.random.Generator, bias: np.ndarray, low: np.ndarray, high: np.ndarray) -> np.ndarray:
    if style == "random":
        a = rng.uniform(low, high)
    elif style == "biased":
        a = bias + rng.normal(0.0, 0.3, low.shape) * (high - low) / 2
    elif style == "bounce":
        sign = 1.0 if (t // 3) % 2 == 0 else -1.0
        a = sign * np.array([1, 1, -1, -1, 1, 1, -1, -1], dtype=np.float64) * high
    else:
        raise ValueError(style)
    return np.clip(a, low, high).astype(np.float32)


def styles_for(name: str) -> list[str]:
    if name == "Ant":
        return ["random", "bounce", "biased", "bounce"]
    return ["random", "biased", "biased"]


def terminated_by_known_rules(name: str, o: np.ndarray) -> bool:
    """The termination functions of docs/ARCHITECTURE.md §3, as the worker writes them (a self-check)."""
    finite = bool(np.isfinite(o).all())
    if name == "Hopper":
        return not (finite and np.all(np.abs(o[1:]) < 100) and o[0] > 0.7 and abs(o[1]) < 0.2)
    if name == "Ant":
        return not (finite and 0.2 <= o[0] <= 1.0)
    if name == "Humanoid":
        return not (1.0 < o[0] < 2.0)
    if name in ("HopperBullet", "Walker2dBullet"):
        return not (np.float32(o[0]) + np.float32(1.25) > np.float32(0.8) and abs(o[7]) < np.float32(1.0))
    if name == "HalfCheetahBullet":
        return not finite
    raise ValueError(name)


def record(name: str, n: int, seed: int) -> tuple[dict, list[str]]:
    env = make_env(name, seed)
    rng = np.random.default_rng(seed)
    low, high = env.act_low.astype(np.float64), env.act_high.astype(np.float64)
    rows: list[str] = []
    transitions = []
    episode = 0
    try:
        while len(transitions) < n:
            style = styles_for(name)[episode % len(styles_for(name))]
            bias = rng.uniform(low, high)
            obs = env.reset()
            for t in range(EPISODE_CAP):
                act = policy(style, t, rng, bias, low, high)
                next_obs, _, terminated, truncated = env.step(act)
                transitions.append((obs, act, next_obs, terminated))
                rows.append(
                    f'{{"obs":{array_json(obs)},"act":{array_json(act)},'
                    f'"next_obs":{array_json(next_obs)},"terminated":{"true" if terminated else "false"}}}'
                )
                obs = next_obs
                if terminated or truncated or len(transitions) == n:
                    break
            episode += 1
    finally:
        env.close()
    text = (
        f'{{"env":{json.dumps(name)},"obs_dim":{env.obs_dim},"act_dim":{env.act_dim},"transitions":[\n'
        + ",\n".join(rows)
        + "\n]}\n"
    )
    problems = []
    doc = json.loads(text)
    for (obs, act, next_obs, terminated), row in zip(transitions, doc["transitions"]):
        for key, arr in (("obs", obs), ("act", act), ("next_obs", next_obs)):
            if np.array(row[key], dtype=np.float64).astype(np.float32).tobytes() != arr.tobytes():
                problems.append(f"{name}: {key} does not read back exactly")
        if terminated_by_known_rules(name, next_obs) != terminated:
            problems.append(f"{name}: termination rule disagrees with the env at next_obs={next_obs.tolist()}")
    n_term = sum(t[3] for t in transitions)
    if name != "HalfCheetahBullet" and n_term < 3:
        problems.append(f"{name}: only {n_term} terminal transitions")
    stats = {"env": name, "transitions": len(transitions), "terminated": n_term, "episodes": episode, "text": text}
    return stats, problems


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, default=DEFAULT_OUT)
    p.add_argument("--n", type=int, default=300, help="transitions per env")
    p.add_argument("--seed", type=int, default=2021)
    p.add_argument("--envs", nargs="+", default=list(PAPER_ENVS))
    args = p.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    all_problems = []
    for i, name in enumerate(args.envs):
        stats, problems = record(name, args.n, args.seed + i)
        all_problems += problems
        path = args.out / f"{name}.json"
        path.write_text(stats.pop("text"))
        print(json.dumps({**stats, "file": str(path)}))
    for line in all_problems:
        print("PROBLEM:", line, file=sys.stderr)
    return 1 if all_problems else 0


if __name__ == "__main__":
    sys.exit(main())
