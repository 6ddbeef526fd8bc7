#!/usr/bin/env bash
# One-command set-up: system library for Open3D, a virtual environment in .venv,
# the pinned CPU torch first (a bare `torch` requirement would pull a multi-GB CUDA build),
# then m23d with its training/test extras.  Usage: bash scripts/setup.sh [--runtime-only]
set -euo pipefail
cd "$(dirname "$0")/.."
if ! ldconfig -p 2>/dev/null | grep -q libusb-1.0.so.0; then
  if command -v apt-get >/dev/null; then
    SUDO=""; [ "$(id -u)" = 0 ] || SUDO=sudo
    $SUDO apt-get update -qq && $SUDO apt-get install -y -qq libusb-1.0-0 >/dev/null
  else
    echo "warning: libusb-1.0 not found; Open3D needs it (install libusb-1.0-0)" >&2
  fi
fi
PY=${PYTHON:-python3}
[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
if [ "${1:-}" = "--runtime-only" ]; then
  .venv/bin/python -m pip install -q -e .
else
  .venv/bin/python -m pip install -q torch==2.13.0
  .venv/bin/python -m pip install -q -e ".[dev]"
fi
echo "set-up done: activate with 'source .venv/bin/activate'"
