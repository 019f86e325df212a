"""The OPC UA plant gateway's cost against the simulator plant, in one invocation (interleaved):

    python bench/plant_gateway.py --json OUT [--samples 60] [--repeats 1] [--time-scale 0.002]

Per repeat: a real-time graph with the simulator node (`glyco-guard run --mode realtime`), then the
same graph, seed and time scale with the gateway against the virtual DCS (`--plant opcua`,
SignAndEncrypt). Figures:
- round trip (opcua): the DCS writes sample k (its monotonic clock, its log) -> the measurement on
  the graph -> the filter's answer -> the setpoint for k received by the DCS (its log), median/p99,
  both ends on the DCS's own clock;
- CPU per sample of the plant node (the simulator, or the gateway standing in for it) and of the
  DCS process in steady state (measurements 10 to N-5, read from /proc as the run goes), and over
  the whole run with start-up (the run's summary; the DCS's at its stop);
- the period of the filter's answers as the supervisor receives them (median, p99) in both runs.
"""
from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from glyco_guard.plant_server import link_lab  # noqa: E402
from glyco_guard.plant_server.dcs_log import read_log  # noqa: E402


def pct(values, q):
    if not values:
        return None
    s = sorted(values)
    return round(s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))] * 1e3, 3)


class SteadyCpu(threading.Thread):
    """CPU per sample between measurement FROM and TO (start-up left out): the plant node's (from
    the run's pids.json) and, given, the DCS process's, read from /proc as the run goes."""

    def __init__(self, run_dir: Path, first: int, last: int, dcs_pid: int | None = None):
        super().__init__(daemon=True)
        self.run_dir, self.first, self.last, self.dcs_pid = run_dir, first, last, dcs_pid
        self.marks: list = []

    def _measured(self) -> int:
        path = self.run_dir / "samples.jsonl"
        if not path.exists():
            return -1
        ks = [json.loads(x).get("measurement") for x in path.read_text().splitlines() if '"measurement"' in x]
        return max((k for k in ks if k is not None), default=-1)

    def run(self) -> None:
        end = time.monotonic() + 900
        for target in (self.first, self.last):
            while time.monotonic() < end:
                k = self._measured()
                if k >= target:
                    pids = json.loads((self.run_dir / "pids.json").read_text())
                    self.marks.append((k, link_lab.cpu_s(pids["perfusion_sim"]),
                                       link_lab.cpu_s(self.dcs_pid) if self.dcs_pid else None))
                    break
                time.sleep(0.05)

    def per_sample_ms(self) -> dict:
        if len(self.marks) != 2 or self.marks[1][0] == self.marks[0][0]:
            return {}
        (k0, p0, d0), (k1, p1, d1) = self.marks
        out = {"steady_samples": [k0, k1]}
        if p0 is not None and p1 is not None:
            out["plant_node_steady_cpu_ms_per_sample"] = round((p1 - p0) / (k1 - k0) * 1e3, 3)
        if d0 is not None and d1 is not None:
            out["dcs_steady_cpu_ms_per_sample"] = round((d1 - d0) / (k1 - k0) * 1e3, 3)
        return out


def _filter_answers(run_dir: Path) -> dict:
    out = {}
    for line in (run_dir / "samples.jsonl").read_text().splitlines():
        rec = json.loads(line)
        if "filter" in rec:
            out.setdefault(rec["filter"], rec["wall"])
    return out


def _cpu(summary: dict, samples: int) -> dict:
    nodes = summary.get("nodes", {})
    total = sum(n.get("cpu_s") or 0 for n in nodes.values())
    plant = nodes.get("perfusion_sim", {}).get("cpu_s")
    return {"plant_node_cpu_ms_per_sample": round(plant / samples * 1e3, 3) if plant else None,
            "graph_cpu_ms_per_sample": round(total / samples * 1e3, 3)}


def _periods(answers: dict) -> dict:
    t = [answers[k] for k in sorted(answers)]
    d = [b - a for a, b in zip(t, t[1:])]
    return {"answer_period_median_ms": pct(d, 50), "answer_period_p99_ms": pct(d, 99)}


def run_sim(out: Path, args) -> dict:
    argv = link_lab.glyco("run", "--mode", "realtime", "--time-scale", str(args.time_scale),
                          "--samples", str(args.samples), "--domain", str(args.domain),
                          "--out", str(out), "--quiet")
    cpu = SteadyCpu(out, 10, args.samples - 5)
    cpu.start()
    r = subprocess.run(argv, capture_output=True, text=True, cwd=link_lab.REPO, timeout=900)
    cpu.join(5)
    summary = json.loads((out / "summary.json").read_text())
    return {"plant": "sim", "exit_code": r.returncode, "status": summary.get("status"),
            **cpu.per_sample_ms(), **_cpu(summary, args.samples), **_periods(_filter_answers(out))}


def run_opcua(out: Path, args) -> dict:
    fault = link_lab.Fault("none", [], samples=args.samples)
    samplers = []

    def on_start(run_dir, dcs_pid):
        samplers.append(SteadyCpu(run_dir, 10, args.samples - 5, dcs_pid))
        samplers[0].start()

    line = link_lab.run_fault(fault, out, args.domain, args.time_scale,
                              settings={"heartbeat_timeout_s": 30.0}, on_start=on_start)
    samplers[0].join(5)
    events = read_log(out / "dcs.jsonl")
    sample_t = {e["k"]: e["mono"] for e in events if e["event"] == "sample"}
    received = {}
    for e in events:
        if e["event"] == "setpoint":
            received.setdefault(e["setpoint_sample"], e["mono"])
    answers = _filter_answers(out / "run")
    # sample 0 waits for the graph's start-up (the DCS's clock starts with the first write): left out
    ks = [k for k in sample_t if k > 0 and k in received and k in answers]
    total = [received[k] - sample_t[k] for k in ks]
    summary = json.loads((out / "run" / "summary.json").read_text())
    dcs_cpu = line.get("dcs_cpu_s")
    return {"plant": "opcua", "exit_code": line["run_exit_code"], "status": line["run_status"],
            "round_trip_samples": len(ks), "round_trip_median_ms": pct(total, 50),
            "round_trip_p99_ms": pct(total, 99), "round_trip_max_ms": pct(total, 100),
            "dcs_cpu_ms_per_sample": round(dcs_cpu / args.samples * 1e3, 3) if dcs_cpu else None,
            "uncertified_applied": line["uncertified_applied"], **samplers[0].per_sample_ms(),
            **_cpu(summary, args.samples), **_periods(answers)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--json", type=Path, required=True)
    ap.add_argument("--samples", type=int, default=60)
    ap.add_argument("--repeats", type=int, default=1)
    ap.add_argument("--time-scale", type=float, default=0.002)
    ap.add_argument("--domain", type=int, default=183)
    ap.add_argument("--work", type=Path, default=None)
    args = ap.parse_args(argv)
    work = args.work or Path(tempfile.mkdtemp(prefix="plant_gateway_bench_"))
    runs = []
    for i in range(args.repeats):
        for plant, fn in (("sim", run_sim), ("opcua", run_opcua)):
            t0 = time.monotonic()
            res = fn(work / f"{plant}_{i}", args)
            res["wall_s"] = round(time.monotonic() - t0, 1)
            runs.append(res)
            print(json.dumps(res), flush=True)
    load = Path("/proc/loadavg").read_text().split()[:3] if Path("/proc/loadavg").exists() else None
    args.json.write_text(json.dumps({"samples": args.samples, "time_scale": args.time_scale,
                                     "loadavg": load, "runs": runs}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
