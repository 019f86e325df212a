"""What recording costs per message: BagWriter.write (add + flush + fsync + chain) and loopback latency.

    .venv/bin/python bench/recorder_overhead.py --json results/recorder_overhead.json
    .venv/bin/python bench/recorder_overhead.py --loop --json results/recorder_loop.json

1. write cost: N Float64 messages (12 B) and N DiagnosticArray-sized messages (~1 KiB) through
   BagWriter.write into a temporary bag on the same filesystem as --dir: fsync after every message
   (fsync_interval_s 0), the default schedule (flush per message, fsync every 0.5 s) and no fsync.
2. loopback: a recorder process on a private domain records Float64s published from this process;
   publish->receive = the bag's log_time - publish_time (DDS delivery to the recorder's callback),
   and the recorder's own write cost is (1). A lockstep sample would pay about receive + write.

--loop (instead of 1 and 2): the whole graph, `glyco-guard run --scenario smoke --samples 400 --quiet`,
once with --no-record and once with the recorder (--repeat R runs R such pairs back to back).
Per-sample wall time = the difference of consecutive arrival times of the filter status at the
supervisor (DIR/sample_times.json); prints median/p95 for both, the added ms per sample (target:
<= 1 ms; headline = median over pairs of the per-pair difference of medians, robust to the machine
drifting between pairs) and the recorder's recorded/published ratio over the per-sample topics
(metadata.yaml counts against what the supervisor counted in summary.json; 1.0 = nothing lost).
Run it on an idle machine: another process taking CPU changes both halves of a pair unequally.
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


def write_cost(base: Path, n: int, payload: bytes, fsync: bool, interval_s: float = 0.0) -> dict:
    with tempfile.TemporaryDirectory(dir=base) as tmp:
        writer = BagWriter(Path(tmp) / "bench", fsync=fsync, fsync_interval_s=interval_s)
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


NS = "/perfusion"


def _glyco_guard_run(out: Path, samples: int, *extra: str, timeout: float = 600.0) -> dict:
    """`glyco-guard run --scenario smoke` as a supervised child (own ROS_DOMAIN_ID, loopback only)."""
    import os
    import subprocess

    from glyco_guard.proc.supervision import Child

    env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONPATH=os.pathsep.join(filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    env.pop("ROS_DOMAIN_ID", None)  # the run honours it: let it pick a free one
    out.mkdir(parents=True, exist_ok=True)
    run = Child([sys.executable, "-m", "glyco_guard.cli", "run", "--scenario", "smoke",
                 "--samples", str(samples), "--quiet", "--out", str(out), *extra],
                env=env, log_path=out / "run.log", cwd=REPO)
    try:
        code = run.wait(timeout)
    except subprocess.TimeoutExpired:
        code = None
    finally:
        run.stop(timeout=20)
    if code not in (0, 1):        # ok or degraded: the run completed (glyco_ros/exit_codes.py)
        raise RuntimeError(f"glyco-guard run {' '.join(extra)} failed ({code}):\n"
                           f"{run.log_text()[-3000:]}")
    return json.loads((out / "summary.json").read_text())


def _per_sample_ms(out: Path) -> list[float]:
    t = json.loads((out / "sample_times.json").read_text())["t"]
    return [(b - a) * 1e3 for a, b in zip(t, t[1:])]


def _ms_figures(ms: list[float]) -> dict:
    s = sorted(ms)
    return {"n": len(s), "median_ms": round(statistics.median(s), 3),
            "p95_ms": round(s[int(0.95 * (len(s) - 1))], 3), "max_ms": round(s[-1], 3)}


def _recorded_ratio(out: Path, summary: dict) -> dict:
    """Recorded/published per per-sample topic (publication counts as the supervisor saw them)."""
    from audit_recorder.bag_writer import read_metadata
    recorded = {t["topic_metadata"]["name"]: t["message_count"]
                for t in read_metadata(out / "bag")["topics_with_message_count"]}
    published = {f"{NS}/measurement": summary["measurements_received"],
                 f"{NS}/q_glc": summary["measurements_received"],
                 f"{NS}/p_g0": summary["measurements_received"],
                 f"{NS}/safety_filter/status": summary["filter_statuses_received"],
                 f"{NS}/u_applied": summary["filter_statuses_received"],
                 f"{NS}/margin_adaptor/status": summary["adaptor_statuses_received"],
                 f"{NS}/scenario/tick": summary["ticks_published"]}
    per_topic = {t: f"{recorded.get(t, 0)}/{n}" for t, n in published.items()}
    return {"ratio": round(sum(min(recorded.get(t, 0), n) for t, n in published.items())
                           / sum(published.values()), 4),
            "per_topic": per_topic, "bag_messages": sum(recorded.values())}


def loop_overhead(base: Path, samples: int, repeat: int, extra: tuple[str, ...] = ()) -> dict:
    """`repeat` pairs (no recorder, recorder) run back to back, so slow drift of the machine hits
    both halves of a pair alike; the headline is the median over pairs of the per-pair difference
    of median sample times."""
    no_rec, rec, ratios, rss, pair_added = [], [], [], [], []
    load_before = round(__import__("os").getloadavg()[0], 2)
    with tempfile.TemporaryDirectory(dir=base, prefix="recorder_loop_") as tmp:
        for r in range(repeat):
            _glyco_guard_run(Path(tmp) / f"norec{r}", samples, "--no-record")
            a = _per_sample_ms(Path(tmp) / f"norec{r}")
            summary = _glyco_guard_run(Path(tmp) / f"rec{r}", samples, *extra)
            b = _per_sample_ms(Path(tmp) / f"rec{r}")
            no_rec += a
            rec += b
            pair_added.append(round(statistics.median(b) - statistics.median(a), 3))
            ratios.append(_recorded_ratio(Path(tmp) / f"rec{r}", summary))
            rss.append(summary["nodes"]["audit_recorder"]["peak_rss_mb"])
            print(f"pair {r + 1}/{repeat}: added {pair_added[-1]:+.3f} ms per sample (median "
                  f"{statistics.median(a):.3f} -> {statistics.median(b):.3f} ms)", flush=True)
    a, b = _ms_figures(no_rec), _ms_figures(rec)
    added = statistics.median(pair_added)
    return {"loop_no_record_per_sample": a,
            "loop_recorded_per_sample": b,
            "loop_added_per_sample": {
                "median_of_pairs_ms": round(added, 3),
                "pairs_ms": pair_added,
                "pooled_median_ms": round(b["median_ms"] - a["median_ms"], 3),
                "pooled_p95_ms": round(b["p95_ms"] - a["p95_ms"], 3),
                "target_median_ms": 1.0,
                "met": added <= 1.0,
                "load_average_1min_before": load_before},
            "recorder_recorded_over_published": {
                "ratio": min(x["ratio"] for x in ratios),
                "per_topic": ratios[-1]["per_topic"],
                "bag_messages": [x["bag_messages"] for x in ratios],
                "recorder_peak_rss_mb": rss}}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--json", help="write the figures here")
    parser.add_argument("--n", type=int, default=2000)
    parser.add_argument("--dir", default=tempfile.gettempdir(),
                        help="filesystem to measure fsync on / hold the --loop runs (never the "
                             "work tree: a commit would pick the runs up)")
    parser.add_argument("--loop", action="store_true",
                        help="whole-graph lockstep runs with and without the recorder")
    parser.add_argument("--samples", type=int, default=400, help="--loop: samples per run")
    parser.add_argument("--repeat", type=int, default=5, help="--loop: pairs of runs")
    parser.add_argument("--config", action="append", default=[],
                        help="--loop: extra parameter file for the recorded runs (e.g. recorder "
                             "settings to compare)")
    args = parser.parse_args()
    from rosbags.typesys.stores.ros2_jazzy import std_msgs__msg__Float64 as Float64
    small = bytes(TYPESTORE.serialize_cdr(Float64(data=1.0), "std_msgs/msg/Float64"))
    big = small + bytes(1024)  # size matters, content does not for the writer
    base = Path(args.dir)
    if args.loop:
        figures = loop_overhead(base, args.samples, args.repeat,
                                tuple(a for c in args.config for a in ("--config", c)))
    else:
        figures = {
            "write_12B_fsync_every": write_cost(base, args.n, small, True, 0.0),
            "write_1KiB_fsync_every": write_cost(base, args.n, big, True, 0.0),
            "write_12B_fsync_0.5s": write_cost(base, args.n, small, True, 0.5),
            "write_1KiB_fsync_0.5s": write_cost(base, args.n, big, True, 0.5),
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
