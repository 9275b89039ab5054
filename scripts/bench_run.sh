#!/usr/bin/env bash
# A whole study-pendulum plain-MBPO run (6 epochs, the demo's baseline) end to end, with each
# choice of kernels (worker --kernels) in turn, alternating for ROUNDS rounds on the same seed (issue 46's whole-run
# figure). One JSON line a run, then one summary line: each kernel's fastest run and the ratio.
#   scripts/bench_run.sh THREADS ROUNDS LOG_DIR
# BENCH_KERNELS (default "libtorch own") and BENCH_BIN (default target/release) as in
# scripts/bench_epoch.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
THREADS="${1:-1}"
ROUNDS="${2:-2}"
LOGS="${3:-$ROOT/bench-results/run}"
read -r -a kernels <<<"${BENCH_KERNELS:-libtorch own}"
out="$(mktemp)"
trap 'rm -f "$out"' EXIT
for round in $(seq 1 "$ROUNDS"); do
    for kernel in "${kernels[@]}"; do
        BENCH_PRESET=study-pendulum BENCH_EPOCHS=6 BENCH_WORKER_FLAGS="--kernels $kernel" \
            "$ROOT/scripts/bench_epoch.sh" "$THREADS" 7472 "$LOGS/$kernel-$round" |
            python3 -c 'import json, sys; r = json.loads(sys.stdin.read()); r.update(figure="study_run", kernel=sys.argv[1], round=int(sys.argv[2])); print(json.dumps(r))' \
                "$kernel" "$round" | tee -a "$out"
    done
done
python3 - "$out" "${kernels[@]}" <<'EOF'
import json, sys
lines = [json.loads(l) for l in open(sys.argv[1])]
best = {k: min(r["run"]["epoch_seconds"] for r in lines if r["kernel"] == k) for k in sys.argv[2:]}
first = sys.argv[2]
print(json.dumps({"figure": "study_run_summary", "best_run_seconds": best,
                  "speedup_over_" + first: {k: round(best[first] / v, 3) for k, v in best.items()}}))
EOF
