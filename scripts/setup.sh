#!/usr/bin/env bash
# Idempotent setup: the Python venv (torch for libtorch, the env server) and the
# Rust workspace build. Every README command runs this first.
set -euo pipefail

ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
VENV="$ROOT/.venv"
PYTHON="${PYTHON:-python3}"

if [ ! -x "$VENV/bin/python" ]; then
    echo "setup: creating $VENV"
    "$PYTHON" -m venv "$VENV"
fi

# Every package at the version constraints.txt pins, build dependencies included (pip applies
# PIP_CONSTRAINT to the isolated build of the env server too). AUTOMBPO_TORCH=cpu takes torch's
# CPU build (2.13.0+cpu, no CUDA libraries) from PyTorch's own index, for CPU-only images; by
# default the package index's build, which carries CUDA.
export PIP_CONSTRAINT="$ROOT/constraints.txt"
torch_build="${AUTOMBPO_TORCH:-default}"
case "$torch_build" in
    default | cpu) ;;
    *) echo "setup: AUTOMBPO_TORCH=$torch_build: expected cpu or nothing" >&2; exit 1 ;;
esac
# Reinstall only when the declared dependencies, their pins or the torch build change.
stamp="$VENV/.autombpo-deps"
want="$({ cat "$ROOT/requirements.txt" "$ROOT/requirements-test.txt" "$ROOT/constraints.txt" "$ROOT/py-env-server/pyproject.toml" "$ROOT/py-study/pyproject.toml"; echo "$torch_build"; } | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: installing Python packages into $VENV"
    "$VENV/bin/python" -m pip install --quiet pip setuptools
    if [ "$torch_build" = cpu ]; then
        # Its dependencies come with the requirements below, from the package index, pinned.
        "$VENV/bin/python" -m pip install --quiet --no-deps --index-url https://download.pytorch.org/whl/cpu "torch==$(sed -n 's/^torch==//p' "$ROOT/constraints.txt")+cpu"
    fi
    "$VENV/bin/python" -m pip install --quiet -r "$ROOT/requirements.txt" -r "$ROOT/requirements-test.txt"
    "$VENV/bin/python" -m pip install --quiet -e "$ROOT/py-env-server[test]"
    # The study: its workflow (workflow/Snakefile: snakemake comes with it), statistics, tables and plots.
    "$VENV/bin/python" -m pip install --quiet -e "$ROOT/py-study"
    echo "$want" > "$stamp"
fi

if ! command -v cargo >/dev/null 2>&1; then
    echo "setup: cargo not found; install a Rust toolchain (rustup) first" >&2
    exit 1
fi

export LIBTORCH_USE_PYTORCH=1
export PATH="$VENV/bin:$PATH"
if [ "${AUTOMBPO_SKIP_BUILD:-0}" != 1 ]; then
    echo "setup: building the workspace"
    (cd "$ROOT" && cargo build --workspace --bins --quiet)
fi
