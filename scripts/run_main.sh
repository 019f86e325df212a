#!/usr/bin/env bash
# Set everything up, then run the main job: the paper case study over ROS 2 (every node its own
# process, localhost discovery, a fresh ROS_DOMAIN_ID) as printed (`paper`) and with the robust
# method options (`paper-robust`), side by side: runs/<timestamp>/{paper,paper-robust}/ and
# runs/<timestamp>/report_side_by_side.md. SCENARIO=name runs that one scenario only.
set -euo pipefail
cd "$(dirname "$0")/.."
bash scripts/setup.sh
export ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST
export RMW_IMPLEMENTATION=rmw_fastrtps_cpp
out="runs/$(date -u +%Y%m%dT%H%M%SZ)"
if [ -n "${SCENARIO:-}" ]; then
  exec .venv/bin/glyco-guard run --scenario "$SCENARIO" --out "$out" "$@"
fi
status=0
for scenario in paper paper-robust; do
  .venv/bin/glyco-guard run --scenario "$scenario" --out "$out/$scenario" "$@" || status=$?
done
.venv/bin/python -m glyco_guard.experiments.side_by_side "$out" "$out/paper" "$out/paper-robust"
echo "main job: $out/report_side_by_side.md (status $status)"
exit "$status"
