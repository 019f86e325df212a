#!/usr/bin/env bash
# Create .venv (if missing) and install the pinned dependencies and glyco_guard itself (editable).
# Idempotent: a second call only checks. Usage: source-free, `bash scripts/setup.sh`.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
if [ ! -x .venv/bin/python ]; then
  echo "[setup] creating .venv with $($PY --version)"
  "$PY" -m venv .venv
fi
stamp=.venv/.glyco_guard_installed
if [ ! -f "$stamp" ] || [ requirements.txt -nt "$stamp" ] || [ setup.py -nt "$stamp" ]; then
  echo "[setup] installing requirements (ROS 2 Jazzy wheels, CasADi, ...)"
  .venv/bin/python -m pip install --quiet --upgrade pip
  .venv/bin/python -m pip install --quiet -r requirements.txt
  .venv/bin/python -m pip install --quiet --no-deps -e .
  touch "$stamp"
fi
.venv/bin/python -c "import rclpy, casadi, mcap, rosbags; print('[setup] ok: rclpy', 'casadi', casadi.__version__)"
