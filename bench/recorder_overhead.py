"""What recording costs per message: BagWriter.write (add + flush + fsync + chain) and loopback latency.

    .venv/bin/python bench/recorder_overhead.py --json results/recorder_overhead.json

1. write cost: N Float64 messages (12 B) and N DiagnosticArray-sized messages (~1 KiB) through
   BagWriter.write into a temporary bag on the same filesystem as --dir, with and without fsync.
2. loopback: a recorder process on a private domain records Float64s published from this process;
   publish->receive = the bag's log_time - publish_time (DDS delivery to the recorder's callback),
   and the recorder's own write cost is (1). A lockstep sample would pay about receive + write.
"""
from __future__ import annotations

import argparse
import json
import statistics
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path[:0] = [str(REPO), str(REPO / "test")]

from audit_recorder import hashchain  # noqa: E402
from audit_recorder.bag_writer import TYPESTORE, BagWriter  # noqa: E402
from audit_recorder.segments import SegmentScan, iter_segment, segment_paths  # noqa: E402


def summary_ms(samples_ns: list[int]) -> dict:
    ms = sorted(x / 1e6 for x in samples_ns)
    return {"n": len(ms), "median_ms": round(statistics.median(ms), 4),
            "p95_ms": round(ms[int(0.95 * (len(ms) - 1))], 4), "max_ms": round(ms[-1], 4)}


def write_cost(base: Path, n: int, payload: bytes, fsync: bool) -> dict:
    with tempfile.TemporaryDirectory(dir=base) as tmp:
        writer = BagWriter(Path(tmp) / "bench", fsync=fsync)
        writer.add_topic("/x", "std_msgs/msg/Float64")
        samples = []
        for i in range(n):
            t0 = time.perf_counter_ns()
            writer.write("/x", payload, time.time_ns(), time.time_ns())
            samples.append(time.perf_counter_ns() - t0)
        writer.close()
    return summary_ms(samples)


def loopback(base: Path, n: int) -> dict:
    from rclpy.node import Node
    from std_msgs.msg import Float64

    from ros_fixtures import domain, ros_context, start_recorder, wait_until

    with tempfile.TemporaryDirectory(dir=base) as tmp, domain() as did, \
            ros_context(did) as (ctx, executor):
        tmp = Path(tmp)
        bag = tmp / "bag"
        rec = start_recorder(did, tmp, "-r", "__ns:=/bench", "-p", f"output_dir:={bag}")
        node = Node("bench_pub", namespace="/bench", context=ctx)
        pub = node.create_publisher(Float64, "x", 10)
        try:
            assert wait_until(lambda: pub.get_subscription_count() > 0, 60), rec.log_text()
            for i in range(n):
                pub.publish(Float64(data=float(i)))
                executor.spin_once(timeout_sec=0.02)  # 50 Hz, far faster than a 5-min sample
            assert wait_until(lambda: sum(c["topic"] == "/bench/x"
                                          for c in hashchain.read_chain(bag)[1]) >= n, 60)
        finally:
            result = rec.stop()
            node.destroy_node()
        delays = [m.log_time - m.publish_time for p in segment_paths(bag)
                  for c, m in iter_segment(p, SegmentScan()) if c.topic == "/bench/x"]
        out = summary_ms(delays)
        out["recorder_peak_rss_mib"] = round((result.peak_rss_kib or 0) / 1024, 1)
        return out


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--dir", default=str(REPO), help="filesystem to measure fsync on")
    args = parser.parse_args()
    from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__Float64 as Float64
    small = bytes(TYPESTORE.serialize_cdr(Float64(data=1.0), "std_msgs/msg/Float64"))
    big = small + bytes(1024)  # size matters, content does not for the writer
    base = Path(args.dir)
    figures = {
        "write_12B_fsync": write_cost(base, args.n, small, True),
        "write_1KiB_fsync": write_cost(base, args.n, big, True),
        "write_12B_no_fsync": write_cost(base, args.n, small, False),
        "loopback_publish_to_receive": loopback(base, 300),
    }
    for name, f in figures.items():
        print(f"{name:30s} " + "  ".join(f"{k}={v}" for k, v in f.items()))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(figures, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
