#!/usr/bin/env bash
# Set everything up, then run the main job: the paper scenario over ROS 2 (every node its own
# process, localhost discovery, a fresh ROS_DOMAIN_ID), results in runs/<timestamp>/.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
out="runs/$(date -u +%Y%m%dT%H%M%SZ)"
exec .venv/bin/glyco-guard run --scenario "${SCENARIO:-paper}" --out "$out" "$@"
