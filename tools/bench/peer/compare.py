"""Rust MBPO hot loops against mbrl-lib's, side by side, as ratios (docs/ARCHITECTURE.md §8).

Runs the Rust bench (``autombpo-bench mbpo``, or the test harness that calls the same code)
and ``mbrl_peer.py`` alternately, ``--rounds`` times per figure, at the same shapes and thread
count, and prints per figure the best (minimum) ms/op of each side over the rounds and the
ratio mbrl-lib ms / Rust ms (> 1: Rust is faster). Alternating and taking the minimum keeps a
noisy shared machine from favouring either side.

    python3 tools/bench/peer/compare.py --threads 1 --rounds 3

Needs ``.bench-venv`` (see README.md beside this script) and a release build of the worker.
"""

import argparse
import json
import os
import pathlib
import subprocess
import sys

ROOT = pathlib.Path(__file__).resolve().parents[3]
PEER = pathlib.Path(__file__).resolve().parent / "mbrl_peer.py"
FIGURES = ["sac-update", "ensemble-train", "rollout"]


def rust_cmd(args, extra):
    binary = ROOT / "target" / "release" / "autombpo-bench"
    if args.rust_binary or (binary.exists() and not args.test_harness):
        return [args.rust_binary or str(binary), "mbpo"] + extra, None
    env = dict(os.environ, BENCH_ARGS=" ".join(extra), LIBTORCH_USE_PYTORCH="1")
    cmd = ["cargo", "test", "--release", "-q", "-p", "autombpo-bench", "--test", "mbpo", "--", "--ignored",
           "--nocapture", "hot_loops"]
    return cmd, env


def lines(cmd, env=None):
    out = subprocess.run(cmd, cwd=ROOT, env=env, check=True, capture_output=True, text=True).stdout
    return [json.loads(l) for l in out.splitlines() if l.startswith("{")]


def main():
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--figures", default=",".join(FIGURES))
    p.add_argument("--iters", type=int, default=100)
    p.add_argument("--python", default=str(ROOT / ".bench-venv" / "bin" / "python"))
    p.add_argument("--rust-binary", help="the autombpo-bench binary (default: target/release, else the test harness)")
    p.add_argument("--test-harness", action="store_true", help="time through the bench test harness")
    p.add_argument("--kernels", default="libtorch", help="the Rust side's kernels: libtorch or own (autombpo-bench --kernels)")
    args = p.parse_args()
    best = {}
    for _ in range(args.rounds):
        for fig in args.figures.split(","):
            extra = ["--threads", str(args.threads), "--figures", fig, "--iters", str(args.iters)]
            cmd, env = rust_cmd(args, extra + ["--kernels", args.kernels])
            for side, result in (("rust", lines(cmd, env)), ("mbrl", lines([args.python, str(PEER)] + extra))):
                for r in result:
                    key = (r["figure"], side)
                    best[key] = min(best.get(key, float("inf")), r["ms_per_op"])
    for fig in args.figures.split(","):
        rust, mbrl = best[(fig, "rust")], best[(fig, "mbrl")]
        print(json.dumps({"figure": fig, "threads": args.threads, "rounds": args.rounds, "kernels": args.kernels,
                          "rust_ms": round(rust, 3),
                          "mbrl_ms": round(mbrl, 3), "rust_speedup": round(mbrl / rust, 3)}))
    sys.stdout.flush()


if __name__ == "__main__":
    main()
