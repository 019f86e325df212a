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
# exit codes (glyco_ros/exit_codes.py): 0 ok, 1 degraded (completed, warnings named in
# summary.json), 2 failed, ...: the job reports the worst and exits 0 when both runs completed
status=0
for scenario in paper paper-robust; do
  code=0
  .venv/bin/glyco-guard run --scenario "$scenario" --out "$out/$scenario" "$@" || code=$?
  echo "main job: $scenario exit code $code"
  if [ "$code" -gt "$status" ]; then status=$code; fi
done
.venv/bin/python -m glyco_guard.experiments.side_by_side "$out" "$out/paper" "$out/paper-robust"
echo "main job: $out/report_side_by_side.md (worst exit code $status: 0 ok, 1 degraded, else failed)"
if [ "$status" -le 1 ]; then exit 0; fi
exit "$status"
