#!/usr/bin/env bash
# scripts/same_bits.sh BIN_DIR OUT_DIR [PORT]: a change that should not change behaviour, checked
# bit for bit. With the binaries in BIN_DIR (e.g. a copy of target/debug made before the change),
# on the smoke preset, one worker slot, one libtorch thread, fixed seeds: a plain-MBPO baseline
# (seed 0), a PPO training run of 4 hyper-episodes in 2 stages, and an eval of its controller
# and of MBPO's fixed schedule on seeds 7 and 8. Writes OUT_DIR/digest.json: every record and
# result less wall-clock times, attempt ids and perf/ timings, and each controller checkpoint's
# tensors hashed by name. Run it before and after the change (the env server of the checkout
# under test: PYTHONPATH=py-env-server) and compare the two digests with cmp. Bits depend on the
# CPU: compare digests made on one machine. About 2 minutes on 2 cores. KERNELS=own: the worker on
# its own kernels (`--kernels own`, protocol 3's) instead of libtorch's, the default.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
BIN="$(cd "$1" && pwd)"
OUT="$2"
PORT="${3:-7481}"
ENDPOINT="tcp/127.0.0.1:$PORT"
rm -rf "$OUT"
mkdir -p "$OUT/logs"
OUT="$(cd "$OUT" && pwd)"
source "$ROOT/scripts/procs.sh"
trap stop_all EXIT

one=(--slots 1 --threads 1 --kernels "${KERNELS:-libtorch}" --)
local_run "$OUT/logs" baseline same-bits "${one[@]}" baseline --preset smoke --run-dir "$OUT/run"
local_run "$OUT/logs" train same-bits "${one[@]}" train --preset smoke --run-dir "$OUT/run"
# The eval's runs are as long as the baseline (2 epochs), which they are scored against.
local_run "$OUT/logs" eval same-bits "${one[@]}" eval --preset smoke --run-dir "$OUT/eval" \
    --baseline "$OUT/run/baseline.json" --controller "$OUT/run/checkpoints/current.ot" \
    --seeds 7,8 --set mbpo.eval_epochs=2

"$ROOT/.venv/bin/python" - "$OUT" >"$OUT/digest.json" <<'PY'
import csv, hashlib, json, sys
from pathlib import Path

import torch

out = Path(sys.argv[1])
digest = {
    "baseline.json": json.loads((out / "run/baseline.json").read_text()),
    "state.json": json.loads((out / "run/state.json").read_text()),
    "stages.jsonl": [
        {k: v for k, v in json.loads(line).items() if k != "time_ms"}
        for line in (out / "run/stages.jsonl").read_text().splitlines()
    ],
}
evaluation = json.loads((out / "eval/eval.json").read_text())
evaluation.pop("controller")  # a path under OUT
digest["eval.json"] = evaluation
for name in ("initial", "best", "current"):
    # The file's tensor order follows a hash map, so the tensors are hashed by name.
    params = torch.jit.load(str(out / f"run/checkpoints/{name}.ot")).state_dict()
    h = hashlib.sha256()
    for key in sorted(params):
        h.update(key.encode() + params[key].contiguous().numpy().tobytes())
    digest[f"checkpoints/{name}.ot tensors"] = h.hexdigest()
    digest[f"checkpoints/{name}.json"] = json.loads((out / f"run/checkpoints/{name}.json").read_text())
for path in sorted(out.glob("**/csv/*.csv")):
    digest[str(path.relative_to(out))] = [
        {k: v for k, v in row.items() if k not in ("time_ms", "attempt") and not k.startswith("perf/")}
        for row in csv.DictReader(path.open())
    ]
print(json.dumps(digest, indent=1, sort_keys=True))
PY
echo "same_bits: $OUT/digest.json ($(sha256sum <"$OUT/digest.json" | cut -c1-16))"
