#!/usr/bin/env bash
# Create .venv in the repository root and install mpf_ros with every dependency pinned.
# Idempotent: rerunning it reuses the venv and installs only what changed.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  "$PY" -m venv .venv
fi
.venv/bin/python -m pip install -q --upgrade pip >/dev/null
.venv/bin/python -m pip install -q -r requirements.txt
.venv/bin/python -m pip install -q --no-deps .
echo "mpf_ros installed into $(pwd)/.venv"
