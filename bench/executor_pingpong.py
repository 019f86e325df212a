"""CPU per message of each executor, on a Float64 ping-pong between two processes.

    .venv/bin/python bench/executor_pingpong.py [--count 2000] [--rounds 3] [--json FILE]

An echo process spins one node (a subscription on `ping`, a publisher on `pong`, plus the parameter
services every node has) with the executor under test: rclpy's SingleThreadedExecutor ("single"),
`rclpy.experimental.EventsExecutor` ("events", spun with `spin_once(timeout_sec=1.0)`: without a
timeout it busy-loops in this wheel and delivers nothing) or glyco_ros's TakeExecutor ("take").
This process sends `count` pings, each after the previous pong. Printed per mode: the echo's CPU
(utime + stime from /proc) per round trip, median over `rounds` interleaved rounds (so machine
drift hits every mode alike), and the round-trip time.
"""
from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import time

MODES = ("single", "events", "take")


def echo(mode: str) -> None:
    import rclpy
    from rclpy.node import Node
    from std_msgs.msg import Float64

    rclpy.init()
    node = Node(f"echo_{mode}")
    pub = node.create_publisher(Float64, "pong", 10)
    node.create_subscription(Float64, "ping", pub.publish, 10)
    if mode == "single":
        from rclpy.executors import SingleThreadedExecutor
        executor = SingleThreadedExecutor()
    elif mode == "events":
        from rclpy.experimental import EventsExecutor
        executor = EventsExecutor()
    else:
        from glyco_ros.take_executor import TakeExecutor
        executor = TakeExecutor()
    executor.add_node(node)
    print("ready", flush=True)
    try:
        while rclpy.ok():
            executor.spin_once(timeout_sec=1.0)
    except (KeyboardInterrupt, Exception):  # noqa: BLE001 - a stop ends the echo
        pass


def cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def one_round(mode: str, count: int) -> dict:
    from rclpy.node import Node
    from std_msgs.msg import Float64

    from glyco_ros.take_executor import TakeExecutor
    proc = subprocess.Popen([sys.executable, __file__, "--echo", mode], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "ready"
        node = Node(f"driver_{mode}")
        executor = TakeExecutor()
        executor.add_node(node)
        got = []
        pub = node.create_publisher(Float64, "ping", 10)
        node.create_subscription(Float64, "pong", got.append, 10)
        t0 = time.monotonic()
        while not got and time.monotonic() - t0 < 30:      # until matched both ways
            pub.publish(Float64(data=-1.0))
            executor.spin_once(timeout_sec=0.1)
        for _ in range(20):                                  # warm-up
            n = len(got)
            pub.publish(Float64(data=0.0))
            while len(got) == n:
                executor.spin_once(timeout_sec=1.0)
        c0, t0 = cpu_s(proc.pid), time.monotonic()
        for i in range(count):
            n = len(got)
            pub.publish(Float64(data=float(i)))
            while len(got) == n:
                executor.spin_once(timeout_sec=1.0)
        c1, t1 = cpu_s(proc.pid), time.monotonic()
        executor.shutdown()
        node.destroy_node()
        return {"echo_cpu_us_per_msg": (c1 - c0) / count * 1e6, "rtt_us": (t1 - t0) / count * 1e6}
    finally:
        proc.terminate()
        proc.wait(10)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--echo", choices=MODES)
    ap.add_argument("--count", type=int, default=2000)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--modes", default=",".join(MODES), help="comma-separated subset of " + ",".join(MODES))
    ap.add_argument("--json")
    args = ap.parse_args()
    if args.echo:
        echo(args.echo)
        return 0
    import rclpy
    rclpy.init()
    modes = tuple(m for m in MODES if m in args.modes.split(","))
    rows = {m: [] for m in modes}
    for r in range(args.rounds):
        for mode in modes[r % len(modes):] + modes[:r % len(modes)]:
            rows[mode].append(one_round(mode, args.count))
            print(f"round {r} {mode:6s} {rows[mode][-1]}", flush=True)
    table = {m: {k: round(statistics.median(x[k] for x in v), 1) for k in v[0]} for m, v in rows.items()}
    for mode, t in table.items():
        print(f"{mode:6s} echo CPU {t['echo_cpu_us_per_msg']:7.1f} µs/msg   round trip {t['rtt_us']:7.1f} µs")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"count": args.count, "rounds": args.rounds, "median": table, "rounds_raw": rows},
                      f, indent=1)
    rclpy.shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
