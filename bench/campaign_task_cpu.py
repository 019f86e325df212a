"""CPU seconds of one campaign task (one scenario, one seed), plant step on the CasADi VM vs compiled.

    .venv/bin/python bench/campaign_task_cpu.py [--scenario paper-robust] [--seed 1] [--config F] [--json FILE]

Runs `glyco_guard.experiments.campaign.run_case` twice, side by side in fresh subprocesses
(GLYCO_GUARD_COMPILE_PLANT=0 and 1), and reports the CPU time of each (user + system of that child,
so other jobs on a shared machine inflate it less than wall time), the breakdown that the task records, and whether the two per-seed
records and per-sample cost arrays are identical (they must be: the compiled step is bit-identical).
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
CHILD = """
import json, sys, time
from glyco_guard.experiments.campaign import run_case
rec = run_case(sys.argv[1], "base", {"safety_filter.deadline_ms": 60000.0}, int(sys.argv[2]), sys.argv[3],
               tuple(sys.argv[4:]))
print(json.dumps(rec, default=float))
"""
VOLATILE = ("wall_s", "worker_pid", "cpu_s")


def start(scenario: str, seed: int, out: Path, compiled: bool, config=()) -> subprocess.Popen:
    env = dict(os.environ, GLYCO_GUARD_COMPILE_PLANT="1" if compiled else "0",
               PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.Popen([sys.executable, "-c", CHILD, scenario, str(seed), str(out), *config], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)


def finish(proc: subprocess.Popen, seed: int, out: Path) -> dict:
    stdout = proc.stdout.read()
    _, status, usage = os.wait4(proc.pid, 0)          # this child's own CPU time
    proc.returncode = os.waitstatus_to_exitcode(status)
    if proc.returncode:
        raise RuntimeError(f"run_case failed ({proc.returncode})")
    rec = json.loads(stdout.strip().splitlines()[-1])
    summ = json.loads((out / f"seed{seed}_analysis" / "summary.json").read_text())
    return {"cpu_s": usage.ru_utime + usage.ru_stime, "wall_s": rec["wall_s"], "record": rec,
            "filter_run_wall_s": summ["wall_s"], "analysis_wall_s": summ["analysis_s"],
            "ceiling_wall_s": (summ.get("ceiling") or {}).get("wall_s"),
            "arrays": dict(np.load(out / f"seed{seed}.npz"))}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="paper-robust")
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--config", action="append", default=[], help="extra parameter file(s), e.g. a short run")
    ap.add_argument("--json", type=Path)
    a = ap.parse_args(argv)
    tmp = Path(tempfile.mkdtemp(prefix="campaign_task_cpu_"))
    outs = {c: tmp / ("cc" if c else "vm") for c in (False, True)}
    procs = {c: start(a.scenario, a.seed, outs[c], c, a.config) for c in (False, True)}   # side by side
    res = {c: finish(procs[c], a.seed, outs[c]) for c in (False, True)}
    for compiled, r in res.items():
        print(f"plant step {'compiled' if compiled else 'CasADi VM'}: {r['cpu_s']:.1f} CPU s, wall "
              f"{r['wall_s']:.1f} s (filtered run {r['filter_run_wall_s']:.1f} s, analysis "
              f"{r['analysis_wall_s']:.1f} s of which ceiling {r['ceiling_wall_s']} s)", flush=True)
    vm, cc = res[False], res[True]
    same_rec = {k: v for k, v in vm["record"].items() if k not in VOLATILE} == \
               {k: v for k, v in cc["record"].items() if k not in VOLATILE}
    same_arr = vm["arrays"].keys() == cc["arrays"].keys() and all(
        np.array_equal(vm["arrays"][k], cc["arrays"][k]) for k in vm["arrays"])
    print(f"identical record: {same_rec}; identical per-sample costs: {same_arr}; CPU speed-up "
          f"{vm['cpu_s'] / cc['cpu_s']:.2f}x")
    if a.json:
        a.json.write_text(json.dumps({
            "scenario": a.scenario, "seed": a.seed, "identical_record": same_rec,
            "identical_arrays": same_arr, "speedup_cpu": vm["cpu_s"] / cc["cpu_s"],
            **{name: {k: v for k, v in r.items() if k not in ("arrays", "record")}
               for name, r in (("vm", vm), ("compiled", cc))}}, indent=2))
    return 0 if same_rec and same_arr else 1


if __name__ == "__main__":
    raise SystemExit(main())
