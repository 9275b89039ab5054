#!/usr/bin/env bash
# Issue 25: the prepared check for a lent machine with one NVIDIA GPU (H100/H200, 16 cores).
# Run from the repository root; writes into $OUT (default device-results/):
#   bench-cuda.jsonl, bench-cpu.jsonl  `autombpo-bench mbpo` at the Hopper shapes (its defaults)
#   epoch-cuda.json                    one paper-hopper epoch (scripts/bench_epoch.sh) and its parts
#   bench-env.jsonl                    `bench-env` against a sharded env server, worker on other cores
#   peer.jsonl                         the mbrl-lib hot-loop peer, as `make bench` runs it
#   summary.json                       machine, path taken, every step's status, command and time
#   logs.tar.gz                        every step's log (packed: the device tool returns 8 files)
# Without a CUDA GPU that torch can use, only the CPU path runs: bench-cpu, epoch-cpu, bench-env.
# Exit status 0 only when every step passed.
#
# Flags that do not exist, so not used:
# - no device for the mbrl-lib peer: mbrl_peer.py hard-codes device="cpu" and compare.py has no
#   --device, so peer.jsonl is CPU against CPU; a same-GPU peer figure needs both to take one.
# - no device argument to scripts/bench_epoch.sh (its worker runs on the CPU): the epoch runs a
#   copy of it over a shim folder whose autombpo-worker execs the real one with --device.
# - no pinning flag in `bench-env` itself (--cpus is the env server's): the worker is pinned by
#   taskset, and that pinning is recorded in summary.json only, not in bench-env's JSON lines.
#
# Knobs: AUTOMBPO_SKIP_BUILD=1 uses carried build outputs (the profile's autombpo-worker and
# .venv/bin/python must exist); AUTOMBPO_PROFILE (release, as bench.sh; or debug); BENCH_THREADS
# (default 1, as make bench); DEVICE_CHECK_BUDGET_S caps the whole run (e.g. 560 under a
# 600 s device call): steps that would not fit are recorded as not-run.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
mkdir -p "${OUT:-$ROOT/device-results}"
OUT="$(cd "${OUT:-$ROOT/device-results}" && pwd)"
cd "$ROOT"
PROFILE="${AUTOMBPO_PROFILE:-release}"
BIN="$ROOT/target/$PROFILE"
THREADS="${BENCH_THREADS:-1}"
BUDGET="${DEVICE_CHECK_BUDGET_S:-0}"
WORK="$(mktemp -d)"
LOGS="$WORK/logs"
mkdir -p "$LOGS"
trap 'rm -rf "$WORK"' EXIT
: >"$WORK/steps.tsv"
rm -f "$OUT"/summary.json "$OUT"/logs.tar.gz "$OUT"/bench-*.jsonl "$OUT"/peer.jsonl "$OUT"/epoch-*.json
export LIBTORCH_USE_PYTORCH=1 PATH="$ROOT/.venv/bin:$PATH"
export ROOT BIN THREADS LOGS WORK

say() { echo "device-check: $*" >&2; }

# Machine info for summary.json (git may be absent in a copied tree).
export DC_DATE DC_COMMIT DC_DIRTY DC_NPROC DC_CPU DC_GPU DC_PATH=undecided DC_REASON='' DC_COMPLETE=0
DC_DATE="$(date -u +%FT%TZ)"
DC_COMMIT="$(git rev-parse HEAD 2>/dev/null || echo unknown)"
DC_DIRTY="$( [ -n "$(git status --porcelain 2>/dev/null)" ] && echo 1 || echo 0)"
DC_NPROC="$(nproc)"
DC_CPU="$(awk -F': ' '/model name/ {print $2; exit}' /proc/cpuinfo), $(awk '/MemTotal/ {printf "%.0f GiB", $2 / 1048576}' /proc/meminfo)"
DC_GPU="$(timeout 30 nvidia-smi --query-gpu=name,driver_version,memory.total --format=csv,noheader 2>/dev/null | head -n1 || true)"

# The env server's processes on the first CPUs this process may use, the worker on the rest.
read -r -a cpus <<<"$(python3 -c 'import os; print(*sorted(os.sched_getaffinity(0)))')"
PROCS=$(( ${#cpus[@]} > 8 ? 8 : ${#cpus[@]} - 1 ))
[ "$PROCS" -ge 1 ] || PROCS=1
SERVER_CPUS="$(IFS=,; echo "${cpus[*]:0:PROCS}")"
WORKER_CPUS="$(IFS=,; echo "${cpus[*]:PROCS}")"
WORKER_CPUS="${WORKER_CPUS:-${cpus[0]}}"   # one CPU: the worker shares it
export PROCS SERVER_CPUS WORKER_CPUS

# summary.json, rewritten after every step so that a run cut short still reports what ran.
summarize() {
    python3 - "$WORK/steps.tsv" "$OUT/summary.json" "$LOGS" <<'EOF'
import json, os, sys
tsv, dest, logs = sys.argv[1:4]
e = os.environ
steps = []
for line in open(tsv):
    name, status, rc, secs, result, command = line.rstrip("\n").split("\t")
    step = {"name": name, "status": status, "rc": None if rc == "-" else int(rc), "seconds": int(secs),
            "result": None if result == "-" else result, "log": f"logs.tar.gz: logs/{name}.log", "command": command}
    if status in ("failed", "timed-out"):
        for suffix in (".log", ".out"):  # tracing logs go to stdout, errors to stderr
            try:
                tail = [l for l in open(f"{logs}/{name}{suffix}", errors="replace").read().splitlines() if l.strip()]
            except OSError:
                tail = []
            if tail:
                step["log_tail"] = tail[-15:]
                break
    steps.append(step)
complete = e["DC_COMPLETE"] == "1"
json.dump({
    "date": e["DC_DATE"], "git_commit": e["DC_COMMIT"], "git_dirty": e["DC_DIRTY"] == "1",
    "nproc": int(e["DC_NPROC"]), "cpu": e["DC_CPU"], "gpu": e["DC_GPU"] or None,
    "path": e["DC_PATH"], "path_reason": e["DC_REASON"], "profile": e["PROFILE"], "threads": int(e["THREADS"]),
    "env_server": {"procs": int(e["PROCS"]), "cpus": e["SERVER_CPUS"], "worker_taskset": e["WORKER_CPUS"]},
    "complete": complete,
    "all_passed": complete and all(s["status"] in ("passed", "carried") for s in steps),
    "steps": steps,
}, open(dest, "w"), indent=2)
EOF
}
export PROFILE

record() {  # NAME STATUS RC SECONDS RESULT COMMAND
    printf '%s\t%s\t%s\t%s\t%s\t%s\n' "$@" >>"$WORK/steps.tsv"
    tar -czf "$OUT/logs.tar.gz" -C "$WORK" logs
    summarize
}

# run_step NAME TIMEOUT_S RESULT|- COMMAND...: runs COMMAND (a function of this script or a
# program) under `timeout`; its stdout's JSON lines go to $OUT/RESULT. It passes on exit status 0
# and, when RESULT is named, at least one JSON line. A failure is recorded; the script goes on.
run_step() {
    local name=$1 limit=$2 result=$3 rc=0 start=$SECONDS status left cmd
    shift 3
    cmd="$*"
    if [ "$BUDGET" -gt 0 ]; then
        left=$(( BUDGET - SECONDS - 10 ))
        if [ "$left" -lt 30 ]; then
            say "[$name] not run: ${left}s of DEVICE_CHECK_BUDGET_S left"
            LAST_STATUS=not-run
            record "$name" not-run - 0 "$result" "$cmd"
            return
        fi
        [ "$left" -ge "$limit" ] || limit=$left
    fi
    say "[$name] $cmd (timeout ${limit}s)"
    if declare -F "$1" >/dev/null; then set -- bash -c '"$@"' "$name" "$@"; fi
    timeout -k 30 "$limit" "$@" >"$LOGS/$name.out" 2>"$LOGS/$name.log" || rc=$?
    if [ "$result" != - ]; then
        grep '^{' "$LOGS/$name.out" >"$OUT/$result" || rm -f "$OUT/$result"
    fi
    if [ "$rc" -eq 124 ] || [ "$rc" -eq 137 ]; then status=timed-out
    elif [ "$rc" -ne 0 ]; then status=failed
    elif [ "$result" != - ] && [ ! -e "$OUT/$result" ]; then status=failed   # ran, measured nothing
    else status=passed; fi
    say "[$name] $status (rc $rc, $(( SECONDS - start ))s)"
    LAST_STATUS=$status
    record "$name" "$status" "$rc" "$(( SECONDS - start ))" "$result" "$cmd"
}

# The steps that are more than one command; each runs in its own bash under `timeout`, traced
# (set -x) into its log so that the log shows the exact commands.
setup() {
    set -euxo pipefail
    AUTOMBPO_SKIP_BUILD=1 scripts/setup.sh   # the .venv of `make test`, torch included
    local build=()
    [ "$PROFILE" != release ] || build=(--release)   # release: as bench.sh and bench_epoch.sh
    cargo build --workspace --bins --quiet "${build[@]}"
}

epoch() {  # DEVICE: scripts/bench_epoch.sh as is, its worker given --device DEVICE by a shim
    set -euxo pipefail
    local shim="$WORK/shim-$1"
    mkdir -p "$shim/scripts" "$shim/target/release" "$LOGS/epoch-$1"
    cp scripts/bench_epoch.sh "$shim/scripts/"
    ln -sfn "$ROOT/.venv" "$shim/.venv"
    ln -sf "$BIN/autombpo-learner" "$BIN/autombpo-monitor" "$shim/target/release/"
    printf '#!/bin/sh\nexec "%s" --device "%s" "$@"\n' "$BIN/autombpo-worker" "$1" >"$shim/target/release/autombpo-worker"
    chmod +x "$shim/target/release/autombpo-worker"
    "$shim/scripts/bench_epoch.sh" "$THREADS" 17471 "$LOGS/epoch-$1"
}

bench_env() {  # as bench.sh's sharded run, the server on SERVER_CPUS and the worker on WORKER_CPUS
    set -euxo pipefail
    local flags="--procs $PROCS --cpus $SERVER_CPUS"
    # shellcheck disable=SC2086 # $flags is a list of flags
    .venv/bin/autombpo-env-server --listen tcp/127.0.0.1:17701 --id bench-env --log-level WARNING $flags \
        2>"$LOGS/bench-env-server.log" &
    server=$!
    trap 'kill $server 2>/dev/null || true' EXIT
    sleep 5
    RUST_LOG=warn taskset -c "$WORKER_CPUS" "$BIN/autombpo-bench" env --connect tcp/127.0.0.1:17701 \
        --rounds 5 --server-flags="$flags"
    kill "$server"
    wait "$server" 2>/dev/null || true
}

peer() {  # compare.py as bench.sh runs it (both sides on the CPU: see the top), its venv made as there
    set -euxo pipefail
    scripts/bench_peer_venv.sh
    python3 tools/bench/peer/compare.py --threads "$THREADS" --rounds 3 --rust-binary "$BIN/autombpo-bench"
}
export -f setup epoch bench_env peer

say "output in $OUT; $DC_NPROC CPUs; GPU: ${DC_GPU:-none seen by nvidia-smi}"
if [ "${AUTOMBPO_SKIP_BUILD:-0}" = 1 ] && [ -x "$BIN/autombpo-worker" ] && [ -x .venv/bin/python ]; then
    say "[setup] carried build outputs used (AUTOMBPO_SKIP_BUILD=1)"
    record setup carried - 0 - "none: AUTOMBPO_SKIP_BUILD=1 with $BIN/autombpo-worker and .venv/bin/python present"
else
    run_step setup 3600 - setup
fi

# The GPU path needs a GPU that the .venv's torch (the libtorch the binaries link) can use.
DC_PATH=cpu-only DC_REASON="nvidia-smi lists no GPU"
if [ -n "$DC_GPU" ]; then
    run_step torch-cuda 180 - .venv/bin/python -c \
        'import torch; assert torch.cuda.is_available(), "no CUDA in torch"; print(torch.__version__, torch.cuda.get_device_name(0))'
    if [ "$LAST_STATUS" = passed ]; then
        DC_PATH=gpu DC_REASON="nvidia-smi lists a GPU and torch.cuda.is_available()"
    else
        DC_REASON="nvidia-smi lists a GPU but the .venv's torch cannot use it (step torch-cuda)"
    fi
fi
say "path: $DC_PATH ($DC_REASON)"

if [ "$DC_PATH" = gpu ]; then
    run_step bench-cuda 600 bench-cuda.jsonl "$BIN/autombpo-bench" mbpo --device cuda --threads "$THREADS"
fi
run_step bench-cpu 600 bench-cpu.jsonl "$BIN/autombpo-bench" mbpo --device cpu --threads "$THREADS"
if [ "$DC_PATH" = gpu ]; then
    run_step epoch-cuda 1800 epoch-cuda.json epoch cuda
else
    run_step epoch-cpu 1800 epoch-cpu.json epoch cpu
fi
run_step bench-env 900 bench-env.jsonl bench_env
# Last: it compares CPU with CPU only, and may have to make its venv first.
if [ "$DC_PATH" = gpu ]; then
    run_step peer 1800 peer.jsonl peer
fi

DC_COMPLETE=1
summarize
say "done: $OUT/summary.json"
# A short table last (the device tool returns the output's tail); the exit status follows it.
python3 - "$OUT/summary.json" <<'EOF' >&2
import json, sys
s = json.load(open(sys.argv[1]))
for t in s["steps"]:
    print("  %-11s %-10s %5d s" % (t["name"], t["status"], t["seconds"]))
print("device-check: %s path, %s" % (s["path"], "all passed" if s["all_passed"] else "NOT all passed"))
sys.exit(0 if s["all_passed"] else 1)
EOF
