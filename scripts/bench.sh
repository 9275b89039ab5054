#!/usr/bin/env bash
# make bench: every figure of docs/ARCHITECTURE.md §8 measured on this machine in one run, each side by
# side with its peer (interleaved where a figure has rounds), then the `make bench` section of
# BENCHMARKS.md rewritten from the raw JSON lines (kept in bench-results/<time>.jsonl).
# BENCH_THREADS (default 1) is the thread count both sides of every figure get.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export LIBTORCH_USE_PYTORCH=1 PATH="$ROOT/.venv/bin:$PATH"
THREADS="${BENCH_THREADS:-1}"
cargo build --release --quiet -p autombpo-worker -p autombpo-learner -p autombpo-bench
stamp="$(date +%Y%m%d-%H%M%S)"
out="bench-results/$stamp.jsonl"
mkdir -p bench-results
# The CPU kind by name: the hot loops' ratios differ between kinds (BENCHMARKS.md, issue 46).
cpu="$(awk -F': ' '/^vendor_id/ {v=$2} /^cpu family/ {f=$2} /^model\t/ {m=$2} /^flags/ {x=($2 ~ /avx512f/) ? "AVX-512" : ($2 ~ /avx2/) ? "AVX2" : "no AVX2"; exit} END {printf "%s family %s model %s, %s", v, f, m, x}' /proc/cpuinfo)"
machine="$(nproc) cores ($cpu), $(awk '/MemTotal/ {printf "%.0f GiB", $2 / 1048576}' /proc/meminfo), load $(cut -d' ' -f1 /proc/loadavg) at start"
started=$(date +%s)

# The mbrl-lib peer lives in its own venv, made when missing.
scripts/bench_peer_venv.sh
# Each choice of the worker's kernels: libtorch's (the committed study results' bits) and its own.
for kernels in libtorch own; do
    echo "bench: MBPO hot loops against mbrl-lib, $kernels kernels"
    python3 tools/bench/peer/compare.py --threads "$THREADS" --rounds 3 --kernels "$kernels" \
        --rust-binary target/release/autombpo-bench | tee -a "$out"
done

echo "bench: one paper-hopper MBPO epoch end to end (this project, through Zenoh and the env server)"
scripts/bench_epoch.sh "$THREADS" 7471 "bench-results/$stamp-epoch" | tee -a "$out"
echo "bench: the same epoch with mbrl-lib (in-process env)"
.bench-venv/bin/python tools/bench/peer/mbpo_epoch_peer.py --threads "$THREADS" | grep '^{' | tee -a "$out"

# Once with the default server (one process), once with the envs spread over one process per
# CPU (--procs, --cpus), each against its own in-process loop of the same rounds.
cpus="$(seq -s, 0 $(( $(nproc) - 1 )))"
port=17701
for flags in "" "--procs $(nproc) --cpus $cpus"; do
    echo "bench: env stepping through the env server ${flags:-(default flags)} against an in-process loop"
    # shellcheck disable=SC2086 # $flags is a list of flags
    .venv/bin/autombpo-env-server --listen "tcp/127.0.0.1:$port" --id bench-env --log-level WARNING $flags &
    server=$!
    trap 'kill $server 2>/dev/null || true' EXIT
    sleep 5
    RUST_LOG=warn target/release/autombpo-bench env --connect "tcp/127.0.0.1:$port" --rounds 5 \
        --server-flags="$flags" | tee -a "$out"
    kill $server; wait $server 2>/dev/null || true
    port=$((port + 1))
done

echo "bench: learner action latency, 256 simulated workers"
RUST_LOG=error target/release/autombpo-bench act --workers 256 --requests 100 | tee -a "$out"
echo "bench: the same while one more worker uploads 64 MiB snapshots back to back"
RUST_LOG=error target/release/autombpo-bench act --workers 256 --requests 100 --upload-mib 64 | tee -a "$out"

echo "bench: env steps between a worker and an env server on one host: direct link against the router (network namespaces, root)"
cargo test --quiet -p autombpo-tests --test hosts bench_env_step_locality -- --ignored --nocapture 2>/dev/null \
    | grep '^{"figure"' | tee -a "$out"

echo "bench: peak memory of a paper-hopper MBPO instance with a full model pool (k = 15)"
cargo test --release --quiet -p autombpo-worker --test memory -- --ignored --nocapture 2>/dev/null \
    | grep '^{"figure"' | tee -a "$out"

python3 scripts/bench_table.py "$out" BENCHMARKS.md "$machine, $THREADS thread(s) a side, $(( $(date +%s) - started )) s in all" \
    "BENCH_THREADS=$THREADS make bench"
echo "bench: results in $out; BENCHMARKS.md updated"
