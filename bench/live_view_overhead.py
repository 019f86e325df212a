"""What the live view costs the loop: `glyco-guard run` without `--live`, with it but nobody
watching (`unwatched`: the sampled view makes readers only for channels a client subscribes to),
with it watched (sampled, the default) and with `--live-rate 0` (every message), interleaved in one
invocation.

    .venv/bin/python bench/live_view_overhead.py --repeat 6 --json docs/results/live_view_overhead/pairs_loaded.json
    .venv/bin/python bench/live_view_overhead.py --repeat 0 --toggle-samples 16000 --json OUT

The second form is the one that resolves the <= 0.5 ms target: one long run whose client watches
and stops watching in turn (`toggled`), so the VM's run-to-run drift does not enter (below).
`--source bag|dds` picks where the sampled view reads (default: the run's, bag when it records).

A repeat is four `glyco-guard run --scenario smoke --samples 400 --quiet` runs (recorder on in
all): plain, `--live PORT` without a client, `--live PORT` and `--live PORT --live-rate 0`, the last
two with a Foxglove-protocol client (test/helpers/foxglove_ws_client.py) subscribed to every
channel, so the view does its real work. The order rotates from repeat to repeat (each kind goes
first, second, third and fourth equally often), so a machine drifting during the bench biases no kind. Per-sample wall time = the
difference of consecutive arrival times of the filter status at the supervisor
(DIR/sample_times.json, as in bench/recorder_overhead.py). Headline per mode: the median over
repeats of (median with the view - median without it), target <= 0.5 ms, with the spread of the
repeats. Also: the view process's own CPU (per sample and per second of run: sampling bounds the
latter), and how many u_applied/q_glc messages the client got against what the graph published
(1.0 in every-message mode; about rate x run time / samples when sampled), and the CPU of the
whole run (every process of it, from getrusage of the reaped children) per sample: what the view
costs the machine, which on 2 cores is what it can take from the loop, less sensitive to other
load than wall time.
"""
from __future__ import annotations

import argparse
import json
import os
import resource
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

from harness import figures_ms, foxglove_client_class, glyco_guard_run, per_sample_ms

FoxgloveClient = foxglove_client_class()

NS = "/perfusion"
KINDS = ("plain", "unwatched", "sampled", "every_message")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _view_stats(out: Path) -> dict:
    """The view's own figures, as the run printed them at its end ({} if it printed none)."""
    stats = [ln for ln in (out / "run.log").read_text().splitlines() if "live view: {" in ln]
    return json.loads(stats[-1].split("live view: ", 1)[1]) if stats else {}


def live_run(out: Path, samples: int, *extra: str) -> dict:
    """One run with the view and a subscribed client; what the client got, the view's stats."""
    port = _free_port()
    client = FoxgloveClient(f"ws://127.0.0.1:{port}", connect_timeout=120)
    try:
        summary = glyco_guard_run(out, samples, "--live", str(port), *extra)
        time.sleep(0.3)
    finally:
        client.close()
    if client.error is not None:
        raise RuntimeError(f"live client failed: {client.error!r}")
    n_u, n_q = len(client.of(f"{NS}/u_applied")), len(client.of(f"{NS}/q_glc"))
    pub_u, pub_q = summary["filter_statuses_received"], summary["measurements_received"]
    view = _view_stats(out)
    times = json.loads((out / "sample_times.json").read_text())["t"]
    loop_s = times[-1] - times[0]
    cpu = view.get("process_serving_cpu_ms", float("nan"))
    return {"u_applied": f"{n_u}/{pub_u}", "q_glc": f"{n_q}/{pub_q}",
            "ratio": round((n_u + n_q) / (pub_u + pub_q), 4),
            "messages_received": len(client.messages), "view": view,
            "view_cpu_ms_per_sample": round(cpu / samples, 3),
            # the view serves from its start to its stop, the loop is a part of that: an upper bound
            "view_cpu_ms_per_loop_second": round(cpu / loop_s, 1)}


def _children_cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_CHILDREN)
    return r.ru_utime + r.ru_stime


def _added(pairs: list[float], target: float | None = None) -> dict:
    out = {"median_of_repeats_ms": round(statistics.median(pairs), 3),
           "min_ms": min(pairs), "max_ms": max(pairs),
           "iqr_ms": [round(q, 3) for q in statistics.quantiles(pairs, n=4)[::2]]
           if len(pairs) >= 2 else None, "repeats_ms": pairs}
    if target is not None:
        out.update(target_median_ms=target, met=statistics.median(pairs) <= target)
    return out


def measure(args) -> dict:
    """The interleaved repeats of `args` (see main's options); the figures as a dict."""
    common = () if args.domain is None else ("--domain", str(args.domain))
    sampled = (() if args.rate is None else ("--live-rate", str(args.rate))) + \
        (() if args.source is None else ("--live-source", args.source))
    extra = {"plain": (), "unwatched": sampled, "sampled": sampled,
             "every_message": ("--live-rate", "0")}
    per_sample = {k: [] for k in KINDS}
    run_cpu = {k: [] for k in KINDS}       # ms of CPU per sample, all processes of the run
    added = {k: [] for k in KINDS[1:]}
    added_cpu = {k: [] for k in KINDS[1:]}
    got = {k: [] for k in KINDS[2:]}
    load = [round(os.getloadavg()[0], 2)]
    started = time.strftime("%Y-%m-%d %H:%M:%S %Z")
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="live_view_bench_") as tmp:
        for r in range(args.repeat):
            order = KINDS[r % 4:] + KINDS[:r % 4]
            med = {}
            for kind in order:
                out = Path(tmp) / f"{kind}{r}"
                cpu0 = _children_cpu_s()
                if kind == "plain":
                    glyco_guard_run(out, args.samples, *common)
                elif kind == "unwatched":
                    glyco_guard_run(out, args.samples, *common, "--live", str(_free_port()),
                                     *extra[kind])
                else:
                    got[kind].append(live_run(out, args.samples, *common, *extra[kind]))
                run_cpu[kind].append(round((_children_cpu_s() - cpu0) * 1e3 / args.samples, 3))
                ms = per_sample_ms(out)
                per_sample[kind] += ms
                med[kind] = statistics.median(ms)
            for kind in added:
                added[kind].append(round(med[kind] - med["plain"], 3))
                added_cpu[kind].append(round(run_cpu[kind][-1] - run_cpu["plain"][-1], 3))
            load.append(round(os.getloadavg()[0], 2))
            print(f"repeat {r + 1}/{args.repeat} (order {', '.join(order)}; load {load[-1]}): "
                  f"median per sample plain {med['plain']:.3f} ms, added unwatched "
                  f"{added['unwatched'][-1]:+.3f}, sampled {added['sampled'][-1]:+.3f}, every "
                  f"message {added['every_message'][-1]:+.3f} ms (run CPU per sample "
                  f"{added_cpu['unwatched'][-1]:+.3f}, {added_cpu['sampled'][-1]:+.3f}, "
                  f"{added_cpu['every_message'][-1]:+.3f} ms);"
                  f" client got sampled {got['sampled'][-1]['u_applied']} u_applied, every "
                  f"message {got['every_message'][-1]['u_applied']}", flush=True)
    figures = {
        "command": "python bench/live_view_overhead.py " + " ".join(sys.argv[1:]),
        "started": started, "cpus": os.cpu_count(),
        "load_average_1min_before_and_after_each_repeat": load,
        "per_sample": {k: figures_ms(v) for k, v in per_sample.items()},
        "added_per_sample": {k: _added(v, target=0.5) for k, v in added.items()},
        # start-up included (the same in every kind): the differences are the view's
        "run_cpu_ms_per_sample_all_processes": run_cpu,
        "added_run_cpu_per_sample": {k: _added(v) for k, v in added_cpu.items()},
        "view_process_cpu_ms_per_sample": {k: [g["view_cpu_ms_per_sample"] for g in v]
                                           for k, v in got.items()},
        "view_process_cpu_ms_per_loop_second": {k: [g["view_cpu_ms_per_loop_second"] for g in v]
                                                for k, v in got.items()},
        "client_received_over_published": {k: {"ratios": [g["ratio"] for g in v], "last": v[-1]}
                                           for k, v in got.items()},
    }
    return figures


def phase_medians(times: list[float], toggles: list[tuple[float, bool]], settle_s: float) -> list:
    """[(watching, median per-sample ms, n)] per complete phase between consecutive toggles; a
    sample counts in a phase when its whole interval lies in it, `settle_s` after the toggle
    (readers are made or dropped at the view's next poll)."""
    out = []
    for (t0, watching, *_), (t1, *_) in zip(toggles, toggles[1:]):
        ms = [(b - a) * 1e3 for a, b in zip(times, times[1:]) if a >= t0 + settle_s and b <= t1]
        if len(ms) >= 5:
            out.append((watching, statistics.median(ms), len(ms)))
        else:
            out.append((watching, None, len(ms)))
    return out


def _client_cpu_per_sample(times: list[float], toggles: list) -> dict:
    """The viewer stand-in's own CPU (its thread) per sample, in watched and unwatched phases:
    on a real plant network that CPU is on the operator's desk, here it shares the 2 cores."""
    cpu = {True: 0.0, False: 0.0}
    samples = {True: 0, False: 0}
    for (t0, watching, c0), (t1, _, c1) in zip(toggles, toggles[1:]):
        cpu[watching] += c1 - c0
        samples[watching] += sum(1 for t in times if t0 <= t < t1)
    return {("watched" if w else "unwatched"): round(cpu[w] * 1e3 / samples[w], 3)
            for w in (True, False) if samples[w]}


def paired_differences(phases: list) -> list[float]:
    """Each watched phase against the mean of its two unwatched neighbours (ABA: a linear drift
    of the machine's speed cancels)."""
    d = []
    for (w0, m0, _), (w1, m1, _), (w2, m2, _) in zip(phases, phases[1:], phases[2:]):
        if w1 and not w0 and not w2 and None not in (m0, m1, m2):
            d.append(m1 - 0.5 * (m0 + m2))
    return d


def _mean_ci(d: list[float], n_boot: int = 10000, seed: int = 0) -> dict:
    import numpy as np
    a = np.asarray(d, float)
    boot = np.random.default_rng(seed).choice(a, (n_boot, len(a))).mean(axis=1)
    lo, hi = np.percentile(boot, [2.5, 97.5])
    return {"n_pairs": len(a), "mean_ms": round(float(a.mean()), 3),
            "median_ms": round(float(np.median(a)), 3), "ci95_ms": [round(float(lo), 3), round(float(hi), 3)]}


def pooled(runs: list[dict]) -> dict:
    """One mean and 95 % CI over the phase pairs of several toggled runs (each run's pairs from
    its own phases: a pair never spans two runs); also a block bootstrap over 10 consecutive
    pairs, since neighbouring pairs share an unwatched phase and the machine's slow drift."""
    import numpy as np
    d, per_run = [], []
    for r in runs:
        x = paired_differences([(p["watching"], p["median_ms"], p["n"]) for p in r["phases"]])
        per_run.append({"samples": r["samples"], **_mean_ci(x)})
        d += x
    out = dict(_mean_ci(d), target_ms=0.5, runs=per_run)
    a, rng, size = np.asarray(d, float), np.random.default_rng(0), 10
    blocks = [a[i:i + size] for i in range(0, len(a) - size + 1, size)]
    means = [np.concatenate([blocks[j] for j in rng.integers(0, len(blocks), len(blocks))]).mean()
             for _ in range(5000)]
    out["block_bootstrap_ci95_ms"] = [round(float(v), 3) for v in np.percentile(means, [2.5, 97.5])]
    out["met"] = out["ci95_ms"][1] <= 0.5 and out["block_bootstrap_ci95_ms"][1] <= 0.5
    return out


def toggled(args) -> dict:
    """One long run with the sampled view and a client that watches every channel for
    `--toggle-s` seconds, then nothing for as long, and so on: the watched view's added time per
    sample from adjacent phases of the same run, so the machine's drift from run to run (±5-9 ms
    per sample here, 10-20x the target) does not enter. Unwatched = the view enabled, no reader."""
    import threading
    common = () if args.domain is None else ("--domain", str(args.domain))
    sampled = (() if args.rate is None else ("--live-rate", str(args.rate))) + \
        (() if args.source is None else ("--live-source", args.source))
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="live_view_toggle_") as tmp:
        out, port = Path(tmp) / "run", _free_port()
        # SCHED_IDLE: the operator's Foxglove runs on their desk, not on the graph's cores
        client = FoxgloveClient(f"ws://127.0.0.1:{port}", connect_timeout=120, idle=True)
        done = threading.Event()

        def flip():
            client.wait_connected(120)
            while not done.wait(args.toggle_s):
                client.watching = not client.watching
        flipper = threading.Thread(target=flip, daemon=True)
        flipper.start()
        cpu0 = resource.getrusage(resource.RUSAGE_SELF)
        try:
            summary = glyco_guard_run(out, args.toggle_samples, *common, "--live", str(port),
                                       *sampled, timeout=300 + 0.1 * args.toggle_samples)
        finally:
            done.set()
            flipper.join(5)
            client.close()
        cpu1 = resource.getrusage(resource.RUSAGE_SELF)
        # this process is the viewer's stand-in: its CPU would be on the operator's desk
        client_cpu_ms = (cpu1.ru_utime + cpu1.ru_stime - cpu0.ru_utime - cpu0.ru_stime) * 1e3
        times = json.loads((out / "sample_times.json").read_text())["t"]
        per_sample = per_sample_ms(out)
        view = _view_stats(out)
    phases = phase_medians(times, client.toggles, args.settle_s)
    d = paired_differences(phases)
    res = {"samples": args.toggle_samples, "toggle_s": args.toggle_s, "settle_s": args.settle_s,
           "toggles": len(client.toggles), "status": summary["status"],
           "per_sample_median_ms": round(statistics.median(per_sample), 3),
           "phases": [{"watching": w, "median_ms": None if m is None else round(m, 3), "n": n}
                      for w, m, n in phases],
           "view": view, "messages_received": len(client.messages),
           "client_cpu_ms": round(client_cpu_ms, 1),
           "client_thread_cpu_ms_per_sample": _client_cpu_per_sample(times, client.toggles)}
    if len(d) >= 2:
        res["watched_minus_unwatched"] = dict(_mean_ci(d), target_ms=0.5)
        res["watched_minus_unwatched"]["met"] = res["watched_minus_unwatched"]["ci95_ms"][1] <= 0.5
    return res


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--repeat", type=int, default=6, help="rounds of the four kinds of run")
    parser.add_argument("--rate", type=float, default=None,
                        help="--live-rate of the sampled runs (default: the product's default)")
    parser.add_argument("--source", choices=("auto", "bag", "dds"), default=None,
                        help="--live-source of the sampled view (default: the run's, auto = bag)")
    parser.add_argument("--domain", type=int, default=None,
                        help="ROS_DOMAIN_ID for every run (they run one at a time); default: a "
                             "free one per run")
    parser.add_argument("--toggle-samples", type=int, default=0,
                        help="also one run of this many samples whose client watches and stops "
                             "watching in turn (see `toggled`); 0 = not")
    parser.add_argument("--toggle-s", type=float, default=0.6, help="seconds of a watch phase")
    parser.add_argument("--settle-s", type=float, default=0.1,
                        help="seconds left out after a toggle (one poll for the bag source; "
                             "~0.4 over DDS, where a reader is made and matched)")
    parser.add_argument("--pool", nargs="+", metavar="JSON", default=[],
                        help="pool the phase pairs of these earlier toggled runs (their --json "
                             "files) with this one's, if any, into one mean and CI")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--dir", default=tempfile.gettempdir(), help="where the runs go")
    args = parser.parse_args()
    figures = measure(args) if args.repeat else {}
    if args.toggle_samples:
        figures["toggled"] = toggled(args)
        print("toggled: " + json.dumps({k: v for k, v in figures["toggled"].items() if k != "phases"}))
    if args.pool:
        figures["pooled"] = pooled([json.loads(Path(f).read_text())["toggled"] for f in args.pool]
                                   + ([figures["toggled"]] if "toggled" in figures else []))
        print("pooled: " + json.dumps(figures["pooled"]))
    if args.json:   # first: a printing problem must not lose a long measurement
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    for name in ("per_sample", "added_per_sample", "added_run_cpu_per_sample",
                 "view_process_cpu_ms_per_sample",
                 "view_process_cpu_ms_per_loop_second"):
        for k, f in figures.get(name, {}).items():
            print(f"{name + ' ' + k:52s} " + ("  ".join(f"{a}={b}" for a, b in f.items())
                                               if isinstance(f, dict) else str(f)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
