"""What a PinnedSubscription costs against a plain executor subscription, in the same run.

    .venv/bin/python bench/pinned_input.py [--count 1000] [--period 0.005] [--rounds 2] [--json F]

A talker process (test/helpers/pinned_talker.py) publishes `count` Float64MultiArray messages every
`period` s, stamped with its wall-clock send time; this process receives them with either a plain
`create_subscription` served by a SingleThreadedExecutor ("plain") or a PinnedSubscription pinned
to '/talker', taken by the executor through its Waitable ("pinned"). Phases alternate
plain/pinned `rounds` times, each with a fresh talker on its own topic, so machine drift
hits all alike.

Printed per mode: latency = on_message wall time - talker's send stamp (median, p95, max; both
ends on the same clock), and CPU of this process (all its threads: DDS receive, executor) per
message between the first and the last message, plus the idle CPU per second.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "test"), str(REPO / "test" / "helpers")]

from rclpy.node import Node  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from glyco_ros.pinned_input import PinnedSubscription  # noqa: E402
from pinned_talker import QOS  # noqa: E402
from ros_fixtures import HELPERS, domain, ros_context, start, wait_until  # noqa: E402


def summary(latencies_ns: list[int]) -> dict:
    ms = sorted(x / 1e6 for x in latencies_ns)
    return {"n": len(ms), "median_ms": round(statistics.median(ms), 3),
            "p95_ms": round(ms[int(0.95 * (len(ms) - 1))], 3), "max_ms": round(ms[-1], 3)}


def phase(ctx, executor, did: int, tmp: Path, mode: str, topic: str, count: int,
          period: float) -> dict:
    node = Node(f"bench_{mode}", context=ctx)
    executor.add_node(node)
    lat: list[int] = []
    cpu: list[float] = []

    def on_message(msg, _info=None) -> None:
        lat.append(time.time_ns() - int(msg.data[2]))
        if len(lat) == 1 or len(lat) == count:
            cpu.append(time.process_time())

    pinned = None
    if mode == "pinned":
        pinned = PinnedSubscription(node, Float64MultiArray, topic, QOS, on_message,
                                    allowed_node="/talker")
    else:
        node.create_subscription(Float64MultiArray, topic, on_message, QOS)
    t0, c0 = time.monotonic(), time.process_time()
    wait_until(lambda: time.monotonic() - t0 > 2.0, timeout=3.0, spin=executor)
    idle_cpu_per_s = (time.process_time() - c0) / (time.monotonic() - t0)
    talker = start([str(HELPERS / "pinned_talker.py"), "talker", "1", str(count), str(period), topic],
                   did, tmp, f"talker_{topic}")
    try:
        ok = wait_until(lambda: len(lat) >= count, timeout=30 + 3 * count * period, spin=executor)
    finally:
        talker.stop()
    if not ok:
        raise SystemExit(f"{mode}: got {len(lat)}/{count}:\n{talker.log_text()[-2000:]}")
    if pinned is not None:
        assert (pinned.accepted, pinned.foreign) == (count, 0), (pinned.accepted, pinned.foreign)
        pinned.destroy()
    executor.remove_node(node)
    node.destroy_node()
    return {**summary(lat), "cpu_us_per_msg": round((cpu[1] - cpu[0]) / (count - 1) * 1e6, 1),
            "idle_cpu_ms_per_s": round(idle_cpu_per_s * 1e3, 2)}


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--count", type=int, default=1000)
    ap.add_argument("--period", type=float, default=0.005)
    ap.add_argument("--rounds", type=int, default=2)
    ap.add_argument("--json", type=Path)
    args = ap.parse_args()
    import tempfile
    results: dict[str, list[dict]] = {"plain": [], "pinned": []}
    with tempfile.TemporaryDirectory() as tmp, domain() as did, ros_context(did) as (ctx, ex):
        for r in range(args.rounds):
            for mode in ("plain", "pinned"):
                res = phase(ctx, ex, did, Path(tmp), mode, f"bench_{mode}_{r}", args.count,
                            args.period)
                results[mode].append(res)
                print(f"round {r} {mode:6s} {res}", flush=True)
    print(f"{'mode':8s} {'median ms':>10s} {'p95 ms':>8s} {'CPU µs/msg':>11s} {'idle CPU ms/s':>14s}"
          "  (median over rounds)")
    table = {}
    for mode, rows in results.items():
        table[mode] = {k: statistics.median(row[k] for row in rows)
                       for k in ("median_ms", "p95_ms", "cpu_us_per_msg", "idle_cpu_ms_per_s")}
        t = table[mode]
        print(f"{mode:8s} {t['median_ms']:10.3f} {t['p95_ms']:8.3f} {t['cpu_us_per_msg']:11.1f} "
              f"{t['idle_cpu_ms_per_s']:14.2f}")
    if args.json:
        args.json.write_text(json.dumps({"args": vars(args) | {"json": str(args.json)},
                                         "rounds": results, "median": table}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
