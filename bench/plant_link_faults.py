"""Faults on the plant link, one line each: the graph (`glyco-guard run --plant opcua`) against the
virtual DCS with a fault scheduled (glyco_guard/plant_server/link_lab.py says every field).

    python bench/plant_link_faults.py --json OUT [--only NAME ...] [--domain N]

Lines: server_restart (the DCS's OPC UA endpoint away 4 s), link_down_30s (the two-namespace lab of
glyco_guard/testkit/netlab.py, root only; skipped with a reason otherwise), bad_status, uncertain_status,
stale_timestamp, write_access_denied, write_out_of_range. Real time at --time-scale (default
0.002: 0.6 s a sample); the machine's load shifts outage and recovery by a sample or so.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from glyco_guard.plant_server import link_lab  # noqa: E402

FIELDS = ("fault", "uncertified_applied", "outage_samples", "dcs_local_samples", "recovery_samples",
          "completed")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, required=True, help="write the lines here")
    ap.add_argument("--only", action="append", default=[], help="run only this fault (repeatable)")
    ap.add_argument("--domain", type=int, default=180, help="ROS_DOMAIN_ID of the runs")
    ap.add_argument("--time-scale", type=float, default=0.002)
    ap.add_argument("--work", type=Path, default=None, help="keep each run's files here")
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="plant_link_faults_"))
    lines = []
    for fault in link_lab.FAULTS:
        if args.only and fault.name not in args.only:
            continue
        lines.append(run_one(fault, work / fault.name, args))
        print("  ".join(f"{k}={lines[-1].get(k)}" for k in FIELDS + ("skipped",) if k in lines[-1]),
              flush=True)
        args.json.write_text(json.dumps({"time_scale": args.time_scale, "lines": lines}, indent=1))
    return 0 if all(line.get("completed") or line.get("skipped") for line in lines) else 1


def run_one(fault, out: Path, args) -> dict:
    if fault.cut_at is None:
        return link_lab.run_fault(fault, out, args.domain, args.time_scale)
    from glyco_guard.testkit import netlab
    try:
        netlab.require_root()
    except netlab.NetlabError as exc:
        return {"fault": fault.name, "skipped": str(exc)}
    with netlab.veth_pair() as lab:
        return link_lab.run_fault(fault, out, args.domain, args.time_scale, lab=lab)


if __name__ == "__main__":
    sys.exit(main())
