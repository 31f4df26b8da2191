#!/usr/bin/env bash
# Set up everything ROLAH needs on a fresh Debian machine: system libraries
# (as root, through apt-get) and a virtual environment in .venv with the
# project and its test tools. Safe to run again: it skips what is there.
set -euo pipefail
cd "$(dirname "$0")/.."

# postgresql: the server the tests start for their PostgreSQL pass (tests/helpers/postgres.py)
# faketime: a worker whose clock is off, in tests/acceptance/test_clock_skew.py
APT_PACKAGES=(curl libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 chromium postgresql
  faketime)

missing=()
for pkg in "${APT_PACKAGES[@]}"; do
  dpkg -s "$pkg" >/dev/null 2>&1 || missing+=("$pkg")
done
if [ ${#missing[@]} -gt 0 ]; then
  if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
    echo "setup: installing system packages: ${missing[*]}"
    apt-get update -qq
    DEBIAN_FRONTEND=noninteractive apt-get install -y -qq "${missing[@]}" >/dev/null
  else
    echo "setup: missing system packages (install them as root): ${missing[*]}" >&2
    exit 1
  fi
fi

PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
stamp=.venv/.rolah-installed
if [ ! -f "$stamp" ] || [ pyproject.toml -nt "$stamp" ]; then
  .venv/bin/pip install -q --upgrade pip
  # torch is pinned in pyproject.toml (the CPU build on this disk); install it first
  .venv/bin/pip install -q "torch==2.13.0"
  .venv/bin/pip install -q -e ".[dev,interop]"  # interop: outside policies' tests (SB3, ONNX)
  touch "$stamp"
fi
