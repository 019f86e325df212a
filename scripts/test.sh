#!/usr/bin/env bash
# Set everything up, check the layers and lint, then run the whole test suite (real DDS on localhost
# only, one domain per test). Extra arguments go to pytest: `bash scripts/test.sh -m "not ros"` is the
# fast inner loop.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export ROS_LOG_DIR="${ROS_LOG_DIR:-$PWD/.ros_log}"
echo "[test] layer contracts (.importlinter) and lint (ruff.toml)"
if ! layers=$(.venv/bin/lint-imports --no-cache 2>&1); then echo "$layers"; exit 1; fi
echo "$layers" | grep -E "KEPT|Contracts:"
.venv/bin/ruff check .
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@" test/
