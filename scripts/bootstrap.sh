#!/usr/bin/env bash
# Create .venv (Python 3.11) with the pinned requirements and this package, once;
# later calls only check it. Sourced by demo.sh and test.sh.
set -euo pipefail
ROOT="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
PY="${PYTHON:-$(command -v python3.11 || command -v python3)}"
VENV="${PASSCOORD_VENV:-$ROOT/.venv}"
stamp="$VENV/.passcoord-installed"
UV="uv==0.13.15"
want="$( (cat "$ROOT/requirements.txt" "$ROOT/requirements-dev.txt" "$ROOT/setup.py"; echo "$UV") | sha256sum | cut -c1-16)"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  echo "bootstrap: creating $VENV with $("$PY" --version)" >&2
  "$PY" -m venv "$VENV"
  # uv (pinned) installs the same pinned wheels as pip, byte-compiled, in about 20 s instead of 60;
  # where it cannot be had or cannot reach the index (a pip.conf-only mirror), pip does it all.
  if "$VENV/bin/python" -m pip install -q --disable-pip-version-check "$UV" &&
     "$VENV/bin/python" -m uv pip install -q --python "$VENV/bin/python" --compile-bytecode \
       -r "$ROOT/requirements-dev.txt" &&
     "$VENV/bin/python" -m uv pip install -q --python "$VENV/bin/python" --no-deps -e "$ROOT"; then
    :
  else
    echo "bootstrap: uv could not install the requirements; pip installs them" >&2
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check -r "$ROOT/requirements-dev.txt"
    "$VENV/bin/python" -m pip install -q --disable-pip-version-check --no-deps -e "$ROOT"
  fi
  echo "$want" > "$stamp"
fi
export PATH="$VENV/bin:$PATH"
