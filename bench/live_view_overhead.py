"""What the live view costs the loop: paired `glyco-guard run` with and without `--live`.

    .venv/bin/python bench/live_view_overhead.py --repeat 5 --json docs/live_view_bench.json

Each pair is `glyco-guard run --scenario smoke --samples 400 --quiet` (recorder on in both) once
plain and once with `--live PORT` while a Foxglove-protocol client (test/helpers/
foxglove_ws_client.py) is subscribed to every channel — the view's real work, forwarding every
message to a connected operator. The order inside a pair alternates (plain first, then live first)
so a machine drifting between runs biases neither side. Per-sample wall time = the difference of
consecutive arrival times of the filter status at the supervisor (DIR/sample_times.json, as in
bench/recorder_overhead.py). Headline: median over pairs of the per-pair difference of medians
(target <= 0.5 ms). Also printed: the baseline, p95s, and how many u_applied/q_glc messages the
client got against what the graph published (1.0 = the view forwarded everything).
"""
from __future__ import annotations

import argparse
import json
import os
import socket
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "test"), str(REPO / "test" / "helpers"), str(REPO / "bench")]

from foxglove_ws_client import FoxgloveClient  # noqa: E402
from recorder_overhead import _glyco_guard_run, _ms_figures, _per_sample_ms  # noqa: E402

NS = "/perfusion"


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def live_run(out: Path, samples: int) -> tuple[dict, dict]:
    port = _free_port()
    client = FoxgloveClient(f"ws://127.0.0.1:{port}", connect_timeout=120)
    try:
        summary = _glyco_guard_run(out, samples, "--live", str(port))
        time.sleep(0.3)
    finally:
        client.close()
    if client.error is not None:
        raise RuntimeError(f"live client failed: {client.error!r}")
    got = {"u_applied": f"{len(client.of(f'{NS}/u_applied'))}/{summary['filter_statuses_received']}",
           "q_glc": f"{len(client.of(f'{NS}/q_glc'))}/{summary['measurements_received']}",
           "messages_received": len(client.messages)}
    ratio = (len(client.of(f"{NS}/u_applied")) + len(client.of(f"{NS}/q_glc"))) / \
        (summary["filter_statuses_received"] + summary["measurements_received"])
    got["ratio"] = round(ratio, 4)
    stats = [ln for ln in (out / "run.log").read_text().splitlines() if "live view: {" in ln]
    got["view"] = json.loads(stats[-1].split("live view: ", 1)[1]) if stats else None
    return summary, got


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--samples", type=int, default=400)
    parser.add_argument("--repeat", type=int, default=5, help="pairs of runs")
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--dir", default=tempfile.gettempdir(), help="where the runs go")
    args = parser.parse_args()
    plain_all, live_all, pairs, forwarded = [], [], [], []
    load_before = round(os.getloadavg()[0], 2)
    with tempfile.TemporaryDirectory(dir=args.dir, prefix="live_view_bench_") as tmp:
        for r in range(args.repeat):
            order = ("plain", "live") if r % 2 == 0 else ("live", "plain")
            ms = {}
            for kind in order:
                out = Path(tmp) / f"{kind}{r}"
                if kind == "live":
                    _, got = live_run(out, args.samples)
                    forwarded.append(got)
                else:
                    _glyco_guard_run(out, args.samples)
                ms[kind] = _per_sample_ms(out)
            plain_all += ms["plain"]
            live_all += ms["live"]
            pairs.append(round(statistics.median(ms["live"]) - statistics.median(ms["plain"]), 3))
            print(f"pair {r + 1}/{args.repeat} ({order[0]} first): added {pairs[-1]:+.3f} ms per "
                  f"sample (median {statistics.median(ms['plain']):.3f} -> "
                  f"{statistics.median(ms['live']):.3f} ms); client got {forwarded[-1]}", flush=True)
    a, b = _ms_figures(plain_all), _ms_figures(live_all)
    added = statistics.median(pairs)
    figures = {
        "baseline_per_sample (no --live)": a,
        "live_per_sample (--live, client subscribed to all)": b,
        "live_added_per_sample": {
            "median_of_pairs_ms": round(added, 3), "pairs_ms": pairs,
            "pooled_median_ms": round(b["median_ms"] - a["median_ms"], 3),
            "pooled_p95_ms": round(b["p95_ms"] - a["p95_ms"], 3),
            "target_median_ms": 0.5, "met": added <= 0.5,
            "load_average_1min_before": load_before,
            "load_average_1min_after": round(os.getloadavg()[0], 2)},
        "client_received_over_published": {
            "ratio": min(f["ratio"] for f in forwarded), "last": forwarded[-1]},
        "live_view_process_cpu_per_message_ms": [
            (f["view"] or {}).get("process_serving_cpu_ms_per_message") for f in forwarded],
        # the view's whole process (Python, SDK threads, DDS) per sample of the loop
        "live_view_process_cpu_per_sample_ms": [
            round((f["view"] or {}).get("process_serving_cpu_ms", 0) / args.samples, 3)
            for f in forwarded],
    }
    if args.json:   # first: a printing problem must not lose a 10-minute measurement
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    for name, f in figures.items():
        print(f"{name:52s} " + ("  ".join(f"{k}={v}" for k, v in f.items())
                                if isinstance(f, dict) else str(f)))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
