#!/usr/bin/env bash
# The benchmarks that exist so far, interleaved with their peers where they
# have one, on this machine; raw JSON lines go to bench-results/<time>.jsonl.
# (Writing BENCHMARKS.md from them, the end-to-end epoch against mbrl-lib and
# the learning curves are still to come: issue 9.)
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
cd "$ROOT"
export LIBTORCH_USE_PYTORCH=1 PATH="$ROOT/.venv/bin:$PATH"
cargo build --release --quiet -p autombpo-worker -p autombpo-learner
out="bench-results/$(date +%Y%m%d-%H%M%S).jsonl"
mkdir -p bench-results

# The mbrl-lib peer lives in its own venv, made here when missing.
if [ ! -x .bench-venv/bin/python ] || ! .bench-venv/bin/python -c "import mbrl" 2>/dev/null; then
    python3 -m venv .bench-venv
    .bench-venv/bin/pip install --quiet torch==2.13.0 numpy
    .bench-venv/bin/pip install --quiet --no-deps mbrl==0.2.0
    .bench-venv/bin/pip install --quiet hydra-core==1.3.2 omegaconf==2.3.0 termcolor tqdm imageio gymnasium==0.26.3
fi
echo "bench: MBPO hot loops against mbrl-lib"
python3 worker/tests/bench_peer/compare.py --threads 1 --rounds 3 | tee -a "$out"

echo "bench: env stepping through the env server against an in-process loop"
port=17701
.venv/bin/autombpo-env-server --listen "tcp/127.0.0.1:$port" --id bench-env --log-level WARNING &
server=$!
trap 'kill $server 2>/dev/null || true' EXIT
sleep 3
RUST_LOG=warn target/release/autombpo-worker bench-env --connect "tcp/127.0.0.1:$port" --rounds 3 | tee -a "$out"
kill $server; wait $server 2>/dev/null || true

echo "bench: learner action latency, 256 simulated workers"
RUST_LOG=error target/release/autombpo-learner bench-act --workers 256 --requests 30 | tee -a "$out"

echo "bench: peak memory of a paper-hopper worker at k = 15"
cargo test --release --quiet -p autombpo-worker --test memory -- --ignored --nocapture 2>&1 | grep -i "rss" | tee -a "$out"
echo "bench: results in $out"
