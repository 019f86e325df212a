#!/usr/bin/env bash
# Set everything up, then run the whole test suite (real DDS on localhost only, one domain per test).
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
export ROS_LOG_DIR="${ROS_LOG_DIR:-$PWD/.ros_log}"
exec .venv/bin/python -m pytest -q -p no:cacheprovider "$@" test/
