#!/usr/bin/env bash
# The mbrl-lib peer's own venv (.bench-venv), made or completed when it cannot import mbrl and
# mujoco; `make bench` (scripts/bench.sh) and scripts/device-check.sh both call it, so the
# peer's pins are written once.
# mbrl 0.2.0 goes in without its pins (its hydra-core 1.0.3 does not install on Python 3.11),
# its dependencies after it. mujoco 2.3.3: the newest that loads gymnasium 0.26.3's Hopper-v4
# XML (the epoch peer's env).
set -euo pipefail
cd "$(dirname "${BASH_SOURCE[0]}")/.."
if [ -x .bench-venv/bin/python ] && .bench-venv/bin/python -c "import mbrl, mujoco" 2>/dev/null; then
    exit 0
fi
[ -x .bench-venv/bin/python ] || python3 -m venv .bench-venv
.bench-venv/bin/pip install --quiet torch==2.13.0 numpy
.bench-venv/bin/pip install --quiet --no-deps mbrl==0.2.0
.bench-venv/bin/pip install --quiet hydra-core==1.3.2 omegaconf==2.3.0 termcolor tqdm imageio gymnasium==0.26.3
.bench-venv/bin/pip install --quiet mujoco==2.3.3
