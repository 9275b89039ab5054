#!/usr/bin/env bash
# One paper-hopper MBPO epoch end to end on this system: the learner (as router, on loopback)
# hands one plain-MBPO run of one epoch to a worker, which steps Hopper on an env server over
# Zenoh. Prints one JSON line: the last epoch's time and its parts, the whole run's (from the
# worker's epoch records), and the peak resident memory of each of the three processes.
#   scripts/bench_epoch.sh THREADS PORT LOG_DIR
# BENCH_PRESET, BENCH_EPOCHS and BENCH_SEED choose another run (scripts/bench_run.sh times a
# whole study-pendulum run so), BENCH_WORKER_FLAGS go to the worker (word-split), BENCH_BIN
# names the binaries' folder (default target/release).
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
THREADS="${1:-1}"
PORT="${2:-7471}"
LOGS="${3:-$ROOT/bench-results/epoch}"
ENDPOINT="tcp/127.0.0.1:$PORT"
BIN="${BENCH_BIN:-$ROOT/target/release}"
PRESET="${BENCH_PRESET:-paper-hopper}"
EPOCHS="${BENCH_EPOCHS:-1}"
RUN="bench-epoch"
DIR="$(mktemp -d)"
mkdir -p "$LOGS"

pids=()
cleanup() {
    for pid in "${pids[@]}"; do kill -TERM "$pid" 2>/dev/null || true; done
    for pid in "${pids[@]}"; do wait "$pid" 2>/dev/null || true; done
    rm -rf "$DIR"
}
trap cleanup EXIT

"$BIN/autombpo-learner" baseline --preset "$PRESET" --runs 1 --set "mbpo.n_epochs=$EPOCHS" \
    --seed "${BENCH_SEED:-0}" --run-dir "$DIR" \
    --run "$RUN" --zenoh-mode router --listen "$ENDPOINT" >"$LOGS/learner.log" 2>&1 &
learner=$!
pids+=("$learner")
for _ in $(seq 1 300); do
    (exec 3<>"/dev/tcp/127.0.0.1/$PORT") 2>/dev/null && break
    sleep 0.1
done
"$ROOT/.venv/bin/autombpo-env-server" --connect "$ENDPOINT" --mode client --id bench-epoch-env \
    --log-level WARNING >"$LOGS/env.log" 2>&1 &
env_server=$!
pids+=("$env_server")
"$BIN/autombpo-monitor" --run "$RUN" --connect "$ENDPOINT" --zenoh-mode client --json --until-learner-exits \
    >"$LOGS/records.jsonl" 2>"$LOGS/monitor.log" &
monitor=$!
pids+=("$monitor")
"$BIN/autombpo-worker" --run "$RUN" --id bench-epoch-worker --connect "$ENDPOINT" --zenoh-mode client \
    --threads "$THREADS" ${BENCH_WORKER_FLAGS:-} >"$LOGS/worker.log" 2>&1 &
worker=$!
pids+=("$worker")

# VmHWM is each process's own peak; read it while the process lives.
declare -A peak=([learner]=0 [worker]=0 [env_server]=0)
hwm() { awk '/VmHWM/ {print $2}' "/proc/$1/status" 2>/dev/null || echo 0; }
while kill -0 "$learner" 2>/dev/null; do
    for name in learner worker env_server; do
        case $name in learner) pid=$learner ;; worker) pid=$worker ;; env_server) pid=$env_server ;; esac
        kb=$(hwm "$pid")
        [ "${kb:-0}" -gt "${peak[$name]}" ] && peak[$name]=$kb
    done
    sleep 1
done
wait "$learner"
wait "$monitor" 2>/dev/null || true

python3 - "$LOGS/records.jsonl" "$THREADS" "${peak[learner]}" "${peak[worker]}" "${peak[env_server]}" <<'EOF'
import json, sys
path, threads, learner, worker, env = sys.argv[1], int(sys.argv[2]), *map(int, sys.argv[3:6])
epoch, run = None, {}
for line in open(path):
    try:
        line = json.loads(line)
    except ValueError:
        continue
    r = line.get("record", {}) if line.get("kind") == "metrics" else {}
    if r.get("event") == "epoch" and r.get("role") == "worker":
        epoch = r["values"]
        for k, v in epoch.items():
            if k.startswith("perf/") and k.endswith("_seconds") and k != "perf/eta_seconds":
                run[k.split("/")[1]] = run.get(k.split("/")[1], 0.0) + v
        run["model_epochs"] = run.get("model_epochs", 0) + int(epoch.get("charts/model_epochs", 0))
        run["epochs"] = run.get("epochs", 0) + 1
if epoch is None:
    sys.exit("bench_epoch: no epoch record from the worker (see the logs)")
parts = {k.split("/")[1]: round(v, 3) for k, v in epoch.items() if k.startswith("perf/") and k.endswith("_seconds") and k != "perf/eta_seconds"}
print(json.dumps({
    "figure": "mbpo_epoch", "side": "rust", "threads": threads,
    "epoch_seconds": parts.pop("epoch_seconds"), "parts": parts,
    "model_epochs": int(epoch.get("charts/model_epochs", 0)),
    "run": {k: round(v, 3) for k, v in run.items()},
    "peak_rss_mib": {"learner": round(learner / 1024), "worker": round(worker / 1024), "env_server": round(env / 1024)},
}))
EOF
