"""Message authentication's CPU per message, against building the same message (the baseline).

    .venv/bin/python bench/message_auth.py [--n 3000]

Per message type of the graph: µs to build it (the codec, `to_joint_state` / `to_msg`), to sign it
and to verify it (glyco_ros/message_auth.py), median of 5 repeats of n messages; and the per-sample
total for the graph (5 signatures, 9 verifications: docs/security.md). The graph-level A/B (CPU ms
per sample per node with and without authentication) is `bench/ros_loop.py --auth-ab N`.
"""
from __future__ import annotations

import argparse
import statistics
import sys
import time


from diagnostic_msgs.msg import DiagnosticStatus, KeyValue

from glyco_ros import input_msg, status_msg, tick_msg
from glyco_ros.measurement_msg import to_joint_state
from glyco_ros.message_auth import Signer, Verifier


class _M:
    k, t_min, q_glc, p_g0, q_glc_nominal, p_g0_true, mu, u_applied, delay_min = \
        4, 20.0, 1.5, 10.0, 1.4, 9.0, 0.3, 0.5, 0.0
    x = [1.0] * 22


MAKERS = {
    "measurement": lambda: to_joint_state(_M, 1.0),
    "u_applied": lambda: input_msg.to_joint_state(3, 0.5, [0.5] * 12),
    "scenario/tick": lambda: tick_msg.to_joint_state(3),
    "filter status": lambda: status_msg.to_msg("/perfusion/safety_filter", DiagnosticStatus.OK,
                                               "sample 3: modified",
                                               {f"key{i}": f"{i * 0.123456789}" for i in range(24)}),
}
PER_SAMPLE = {"measurement": (1, 3), "u_applied": (1, 1), "scenario/tick": (1, 1),
              "filter status": (2, 4)}   # (signatures, verifications) per sample; statuses: both records


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=3000)
    args = ap.parse_args()
    key = b"k" * 32
    total = 0.0
    for name, make in MAKERS.items():
        build, sign, verify = [], [], []
        for _ in range(5):
            t0 = time.perf_counter()
            msgs = [make() for _ in range(args.n)]
            t1 = time.perf_counter()
            s, v = Signer(key, "/a", "/t"), Verifier(key, "/a", "/t")
            for m in msgs:
                s.sign(m, KeyValue)
            t2 = time.perf_counter()
            for m in msgs:
                v.check(m).accept()
            t3 = time.perf_counter()
            build.append((t1 - t0) / args.n * 1e6)
            sign.append((t2 - t1) / args.n * 1e6)
            verify.append((t3 - t2) / args.n * 1e6)
        b, s_, v_ = (statistics.median(x) for x in (build, sign, verify))
        n_sign, n_verify = PER_SAMPLE[name]
        total += n_sign * s_ + n_verify * v_
        print(f"{name:14s} build {b:7.1f} us   sign {s_:7.1f} us   verify {v_:7.1f} us")
    print(f"per sample, whole graph: {total / 1e3:.2f} ms CPU (5 signatures, 9 verifications)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
