"""Two hosts vs one: per-sample loop overhead and per-hop latency across a veth link vs localhost.

In the same run (root; glyco_guard/testkit/netlab.py builds the namespaces): the baseline, every node in one
network namespace (`glyco-guard run`, localhost discovery), then the two-host graph (plant,
controller, recorder and supervisor in namespace a; filter and adaptor in b through `glyco-guard
serve`, `--discovery subnet`), alternating `--repeat` times, same scenario and seed, with the
recorder. Loop time per sample = steady-clock arrival of the filter's status at the supervisor,
differenced; overhead = that minus the in-process loop's time for the same sample. Per-hop latency
= the recorder's receive time minus the publisher's DDS source timestamp (one clock here, so no
skew): u_applied and the two statuses cross the link in the two-host graph, measurement and
u_desired never do (they stay on host a).

Then the live view's added cost per sample on localhost (bench/live_view_overhead.py), target
<= 0.5 ms: the interleaved runs (without `--live`, with it unwatched, with a client subscribed to
everything; run to run, so the machine's drift enters) and one run whose client watches and stops
watching in turn (adjacent phases of the same run, ABA-paired, with a bootstrap CI).

    .venv/bin/python bench/multihost.py [--samples 300] [--repeat 1] [--live-repeat 4]
                                        [--live-toggle-samples 3000] [--json OUT]
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from harness import REPO, write_json

from glyco_guard.testkit import netlab
from glyco_guard.proc.supervision import Child

HOPS = ("measurement", "u_desired", "u_applied", "safety_filter/status", "margin_adaptor/status")


def _common(samples: int) -> list[str]:
    return ["--scenario", "smoke", "--samples", str(samples), "--config",
            str(REPO / "test" / "helpers" / "repeatable.yaml"), "--quiet"]


def one_host(lab: netlab.Lab, out: Path, domain: int, samples: int) -> dict:
    env = dict(os.environ, PYTHONPATH=str(REPO))
    env.pop("ROS_DOMAIN_ID", None)
    out.mkdir(parents=True)
    run = Child(lab.a.argv([sys.executable, "-m", "glyco_guard.cli", "run", "--domain", str(domain),
                            "--discovery", "localhost", "--out", str(out / "host_a"), *_common(samples)]),
                env=env, log_path=out / "run.log", cwd=REPO)
    try:
        code = run.wait(600)
    finally:
        run.stop(timeout=20)
    if code not in (0, 1):        # ok or degraded: the run completed (glyco_ros/exit_codes.py)
        raise SystemExit(f"bench: one-host run failed ({code}): {(out / 'run.log').read_text()[-800:]}")
    return _measure(out / "host_a")


def two_hosts(lab: netlab.Lab, out: Path, domain: int, samples: int, discovery: str) -> dict:
    res = netlab.two_host_run(lab, out, domain, _common(samples), discovery=discovery, timeout=600)
    if res["run_code"] not in (0, 1):     # ok or degraded: completed
        raise SystemExit(f"bench: two-host run failed: {res['run_log'].read_text()[-800:]}")
    return _measure(out / "host_a")


def _measure(run_dir: Path) -> dict:
    s = json.loads((run_dir / "summary.json").read_text())
    t = np.array(json.loads((run_dir / "sample_times.json").read_text())["t"])
    return {"loop_ms": np.diff(t) * 1e3, "delays": s.get("link_delay_ms", {}),
            "missed_steps": s["missed_steps"], "status": s["status"], "samples": s["samples"]}


def inprocess_ms(samples: int) -> np.ndarray:
    from glyco_guard.params.config import load_config, scenario_file
    from glyco_guard.experiments.scenario_loop import build_loop
    cfg = load_config(scenario_file("smoke"), str(REPO / "test" / "helpers" / "repeatable.yaml"))
    loop = build_loop(cfg, int(cfg["scenario"].get("seed", 0)))
    times = []
    for _ in range(samples):
        t0 = time.perf_counter()
        loop.step()
        times.append((time.perf_counter() - t0) * 1e3)
    return np.array(times)


def _stats(runs: list[dict], inproc: np.ndarray) -> dict:
    loop = np.concatenate([r["loop_ms"] for r in runs])
    over = np.concatenate([r["loop_ms"][:len(inproc) - 1] - inproc[1:len(r["loop_ms"]) + 1]
                           for r in runs])
    hops = {}
    for hop in HOPS:
        med = [r["delays"][hop]["median"] for r in runs if hop in r["delays"]]
        p95 = [r["delays"][hop]["p95"] for r in runs if hop in r["delays"]]
        if med:
            hops[hop] = {"median_ms": round(float(np.median(med)), 3),
                         "p95_ms": round(float(np.median(p95)), 3)}
    return {"loop_ms_median": round(float(np.median(loop)), 3),
            "loop_ms_p95": round(float(np.percentile(loop, 95)), 3),
            "overhead_ms_median": round(float(np.median(over)), 3),
            "overhead_ms_p95": round(float(np.percentile(over, 95)), 3),
            "hop_latency": hops, "missed_steps": [r["missed_steps"] for r in runs],
            "status": [r["status"] for r in runs]}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--samples", type=int, default=300)
    ap.add_argument("--repeat", type=int, default=1, help="alternating pairs of runs")
    ap.add_argument("--discovery", default="subnet", choices=("subnet", "peers"))
    ap.add_argument("--live-repeat", type=int, default=4,
                    help="rounds of bench/live_view_overhead.py's runs (0 = leave the view out)")
    ap.add_argument("--live-toggle-samples", type=int, default=3000,
                    help="one run whose client watches every channel and stops, in turn "
                         "(bench/live_view_overhead.py `toggled`); 0 = not")
    ap.add_argument("--json", default=None)
    args = ap.parse_args()
    import domain_coordinator
    base, multi = [], []
    with tempfile.TemporaryDirectory() as tmp, domain_coordinator.domain_id() as did, \
            netlab.veth_pair() as lab:
        for i in range(args.repeat):
            base.append(one_host(lab, Path(tmp) / f"one_{i}", did, args.samples))
            multi.append(two_hosts(lab, Path(tmp) / f"two_{i}", did, args.samples, args.discovery))
    inproc = inprocess_ms(args.samples)
    result = {"samples": args.samples, "repeat": args.repeat, "discovery": args.discovery,
              "inprocess_ms_median": round(float(np.median(inproc)), 3),
              "one_host_localhost": _stats(base, inproc), "two_hosts_veth": _stats(multi, inproc)}
    b, m = result["one_host_localhost"], result["two_hosts_veth"]
    result["delta_two_minus_one"] = {
        "loop_ms_median": round(m["loop_ms_median"] - b["loop_ms_median"], 3),
        "overhead_ms_median": round(m["overhead_ms_median"] - b["overhead_ms_median"], 3),
        "hop_latency_median_ms": {
            h: round(m["hop_latency"][h]["median_ms"] - b["hop_latency"][h]["median_ms"], 3)
            for h in m["hop_latency"] if h in b["hop_latency"]}}
    print(f"{'':28s} {'one host (baseline)':>20s} {'two hosts (veth)':>18s}")
    for key in ("loop_ms_median", "loop_ms_p95", "overhead_ms_median", "overhead_ms_p95"):
        print(f"{key:28s} {b[key]:20.3f} {m[key]:18.3f}")
    for hop in HOPS:
        if hop in b["hop_latency"] and hop in m["hop_latency"]:
            cross = "crosses the link" if hop in ("u_applied", "safety_filter/status",
                                                  "margin_adaptor/status") else "local on host a"
            print(f"hop {hop:24s} {b['hop_latency'][hop]['median_ms']:20.3f} "
                  f"{m['hop_latency'][hop]['median_ms']:18.3f}  ms median ({cross})")
    print(f"in-process per sample: {result['inprocess_ms_median']} ms; missed steps one/two: "
          f"{b['missed_steps']}/{m['missed_steps']}")
    live_args = argparse.Namespace(samples=400, repeat=args.live_repeat, rate=None, domain=None,
                                   source=None, dir=tempfile.gettempdir(),
                                   toggle_samples=args.live_toggle_samples,
                                   toggle_s=0.6, settle_s=0.1)
    if args.live_repeat or args.live_toggle_samples:
        import live_view_overhead
    if args.live_repeat:
        live = live_view_overhead.measure(live_args)
        result["live_view_added_ms_per_sample"] = live["added_per_sample"]
        result["live_view_added_run_cpu_ms_per_sample"] = live["added_run_cpu_per_sample"]
        result["live_view_process_cpu_ms_per_sample"] = live["view_process_cpu_ms_per_sample"]
        for kind, f in live["added_per_sample"].items():
            print(f"live view added per sample, {kind:13s} median {f['median_of_repeats_ms']:+.3f} ms "
                  f"(repeats {f['repeats_ms']}; run to run)")
    if args.live_toggle_samples:
        tog = live_view_overhead.toggled(live_args)
        result["live_view_watched_minus_unwatched_same_run"] = {
            k: v for k, v in tog.items() if k != "phases"}
        result["toggled"] = tog       # with its phases: `live_view_overhead.py --pool` reads it
        w = tog.get("watched_minus_unwatched")
        if w:
            print(f"live view watched - unwatched, same run ({w['n_pairs']} phase pairs): mean "
                  f"{w['mean_ms']:+.3f} ms per sample, 95 % CI {w['ci95_ms']} (target <= 0.5: "
                  f"{'met' if w['met'] else 'not shown'})")
    write_json(args.json, result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
