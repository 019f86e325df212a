"""Speed-up of `glyco-guard campaign` from 1 to 2 Dask workers (LocalCluster), same runs, fresh folders.

    .venv/bin/python bench/campaign_speedup.py [--scenario paper-robust] [--seeds 1-4] [--short]

--short runs a 300-sample version of the case study (n_eval 8, n_monitor 24) so the bench takes
minutes; without it the full case study. Prints the wall time per worker count, the speed-up and
the extrapolation to 20 seeds x 2 scenarios (issue #14 target: <= 15 min with 2 workers). On a
machine shared with other jobs the speed-up is bounded by the cores actually free: the tasks' own
CPU seconds (`cpu_s` of each run) and the load average are printed beside the wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SHORT = """
margin_adaptor:
  ros__parameters:
    fdsa: {n_eval: 8, max_iterations: 3}
    monitor: {n_monitor: 24, baseline_windows: 2}
scenario:
  ros__parameters:
    samples: 300
    stop_after_windows: 4
    events:
      - {parameter: disturbance_scale, value: 0.7, after_windows: 2}
"""


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-robust")
    ap.add_argument("--seeds", default="1-4")
    ap.add_argument("--short", action="store_true")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="campaign_speedup_"))
    extra = []
    if a.short:
        (tmp / "short.yaml").write_text(SHORT)
        extra = ["--config", str(tmp / "short.yaml")]
    exe = str(Path(sys.executable).with_name("glyco-guard"))
    res = {}
    for workers in (1, 2):
        out = tmp / f"w{workers}.json"
        t0 = time.perf_counter()
        subprocess.run([exe, "campaign", "--scenario", a.scenario, "--seeds", a.seeds, "--workers",
                        str(workers), "--json", str(out), "--out", str(tmp / f"w{workers}"), *extra],
                       check=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        d = json.loads(out.read_text())
        cpu = sum(r.get("cpu_s") or 0.0 for g in d["groups"].values() for r in g["seeds"])
        res[workers] = {"wall_s": time.perf_counter() - t0, "runs": d["runs_executed"],
                        "task_cpu_s": cpu, "loadavg_1min_after": os.getloadavg()[0]}
        print(f"{workers} worker(s): {res[workers]['runs']} runs in {res[workers]['wall_s']:.1f} s "
              f"(tasks' own CPU {cpu:.1f} s; load average after {os.getloadavg()[0]:.1f})", flush=True)
    sp = res[1]["wall_s"] / res[2]["wall_s"]
    per_run_2 = res[2]["wall_s"] / res[2]["runs"]
    print(f"speed-up 1 -> 2 workers: {sp:.2f}x; with 2 workers {per_run_2:.1f} s per run "
          f"-> 40 runs (20 seeds x 2 scenarios) {40 * per_run_2 / 60:.1f} min at this run length")
    if a.json:
        a.json.write_text(json.dumps({"results": res, "speedup": sp, "scenario": a.scenario,
                                      "seeds": a.seeds, "short": a.short}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
