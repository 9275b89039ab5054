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

# Reinstall only when the declared dependencies change.
stamp="$VENV/.autombpo-deps"
want="$(cat "$ROOT/requirements.txt" "$ROOT/py-env-server/pyproject.toml" | sha256sum | cut -d' ' -f1)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
    echo "setup: installing Python packages into $VENV"
    "$VENV/bin/python" -m pip install --quiet --upgrade pip
    "$VENV/bin/python" -m pip install --quiet -r "$ROOT/requirements.txt"
    "$VENV/bin/python" -m pip install --quiet -e "$ROOT/py-env-server[test]"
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
