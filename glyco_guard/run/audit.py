"""End of a run's audit trail: wait until the recorder holds every per-sample message, then anchor
the chain's final head in summary.json.

Why counts, not silence: the recorder records its own 1 Hz diagnostics, so "nothing new for a while"
never happens and a settle-based wait always ran into its timeout (~15 s per run). Instead the
supervisor counts what the graph published on each per-sample topic (its own raw subscriptions,
drained off the executor's hot path) and, once the publishers are stopped, asks the recorder's
`~/flush` service (std_srvs/Trigger, answers with per-topic counts as JSON) until every count is in.
Counting is by topic name, each topic subscribed with the graph's declared type
(glyco_ros/graph_topics.py): a publisher of another type on it is not counted (nor recorded).

Use from `glyco-guard run` (run/supervise.py):
    counter = PublishedCounter(ctx, NAMESPACE, per_sample_topics(adaptor))   # not in the executor
    counter.wait_subscribed(executor)            # after ready.wait_ready, before the plant's ~/start
    ... the supervisor's loop calls counter.drain_if_due() ...
    ... stop every publisher ...
    report = wait_until_recorded(executor, counter, alive=recorder_is_running)  # then stop it
    summary.update(chain_summary(out / "bag"))        # after the recorder stopped
"""
from __future__ import annotations

import json
import shutil
import sys
import tempfile
import time
from functools import partial
from pathlib import Path

from glyco_ros.graph_topics import declared_type, own

PER_SAMPLE_TOPICS = ("measurement", "u_desired", "u_applied", "q_glc", "p_g0", "safety_filter/status",
                     "margin_adaptor/status")
DRAIN_PERIOD_S = 0.2   # the counter's take loop is drained this often (by the loop, not per message)


def per_sample_topics(adaptor: bool = True) -> tuple[str, ...]:
    """The topics that carry one message per sample (the adaptor's status only when it runs)."""
    return tuple(t for t in PER_SAMPLE_TOPICS if adaptor or t != "margin_adaptor/status")


class PublishedCounter:
    """Counts the messages of `topics` (relative to `namespace`) as a reliable subscriber that joined
    before the plant started; raw subscriptions drained by a take loop (`drain_if_due`, called by
    the supervisor's loop). Its node stays out of the supervisor's executor until the end (added
    by `wait_until_recorded` for the flush client): the executor rebuilds its wait set from every
    entity of its nodes at each wake-up, and the counter's subscriptions with their QoS event
    handlers made that build, on the lockstep tick path, markedly longer (py-spy)."""

    def __init__(self, context, namespace: str, topics, u_desired_type: str | None = None) -> None:
        from rclpy.node import Node

        from audit_recorder.take_loop import TakeLoop, TakeLoopGroup

        self.node = Node("glyco_guard_published_counter", namespace=namespace, context=context)
        self.topics = [self.node.resolve_topic_name(t) for t in topics]
        self.u_desired_type = u_desired_type      # the run's configured type (graph_topics)
        self.counts = {t: 0 for t in self.topics}
        self._subs: dict[str, object] = {}
        self._group = TakeLoopGroup()
        self._loop = TakeLoop(context, max_bytes=0)   # counts only: no payload is ever copied
        self._drained_at = time.monotonic()

    def _subscribe_new(self) -> None:
        from audit_recorder.qos_map import message_class, subscription_qos
        for topic in self.topics:
            if topic in self._subs:
                continue
            # the graph's declared type: a stray publisher of another type is not counted
            declared = declared_type(topic, self.node.get_namespace(), self.u_desired_type)
            pubs = own(self.node.get_publishers_info_by_topic(topic), declared)
            if not pubs:
                continue
            qos = subscription_qos([p.qos_profile for p in pubs])
            on_message = partial(self._count, topic)
            sub = self.node.create_subscription(message_class(declared or pubs[0].topic_type), topic,
                                                on_message, qos, callback_group=self._group, raw=True)
            self._loop.add(sub, on_message)
            self._subs[topic] = sub

    def _count(self, topic: str, data: bytes, info: dict) -> None:  # noqa: ARG002
        self.counts[topic] += 1

    def wait_subscribed(self, executor, timeout_s: float = 5.0) -> list[str]:
        """Subscribe to every topic and wait until each has a matched publisher; returns the topics
        that never got one (their counts then stay 0, which only makes the drain wait shorter)."""
        deadline = time.monotonic() + timeout_s
        while True:
            self._subscribe_new()
            missing = [t for t in self.topics
                       if t not in self._subs or self._subs[t].get_publisher_count() < 1]
            if not missing or time.monotonic() > deadline:
                return missing
            executor.spin_once(timeout_sec=0.05)

    def drain_if_due(self) -> int:
        """Drain when DRAIN_PERIOD_S has passed since the last drain (cheap to call often)."""
        now = time.monotonic()
        if now - self._drained_at < DRAIN_PERIOD_S:
            return 0
        self._drained_at = now
        return self.drain()

    def drain(self) -> int:
        taken = 0
        while got := self._loop.spin_once(0.0):
            taken += got
        return taken


def _flush_counts(node, client, executor, timeout_s: float) -> dict | None:
    """One `~/flush` round trip: {topic: recorded} (None if the recorder did not answer in time)."""
    from std_srvs.srv import Trigger
    future = client.call_async(Trigger.Request())
    deadline = time.monotonic() + timeout_s
    while not future.done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)
    if not future.done():
        client.remove_pending_request(future)
        return None
    return json.loads(future.result().message)


def wait_until_recorded(executor, counter: PublishedCounter, recorder: str = "audit_recorder",
                        timeout_s: float = 10.0, alive=None) -> dict:
    """After the publishers stopped: poll the recorder's `~/flush` until, for every counted topic,
    recorded >= published. Returns {"ok", "drain_s", "published", "recorded", "missing", "error"};
    "error" is one line naming what is missing when the timeout passed first. Gives up at once if
    `alive()` turns False (the recorder process died) or the recorder reports it stopped writing."""
    from std_srvs.srv import Trigger
    t0 = time.monotonic()
    counter.drain()
    if counter.node not in executor.get_nodes():
        executor.add_node(counter.node)           # the flush client's answer comes through it
    client = counter.node.create_client(Trigger, f"{recorder}/flush")
    recorded: dict = {}
    missing: dict = dict(counter.counts)
    answer = None
    try:
        while time.monotonic() - t0 < timeout_s:
            counter.drain()
            if client.service_is_ready():
                answer = _flush_counts(counter.node, client, executor, timeout_s=1.0)
                if answer is not None:
                    recorded = answer.get("recorded", {})
                    missing = {t: {"published": n, "recorded": recorded.get(t, 0)}
                               for t, n in counter.counts.items() if recorded.get(t, 0) < n}
                    if not missing or answer.get("error"):
                        break
            if alive is not None and not alive():
                break
            executor.spin_once(timeout_sec=0.05)
    finally:
        counter.node.destroy_client(client)
    out = {"ok": not missing, "drain_s": round(time.monotonic() - t0, 3),
           "published": dict(counter.counts), "recorded": {t: recorded.get(t, 0) for t in counter.counts},
           "missing": missing, "error": ""}
    if missing:
        why = "the recorder did not answer ~/flush" if answer is None else \
            "; ".join(f"{t}: {m['recorded']} of {m['published']}" for t, m in missing.items())
        if answer is not None and answer.get("error"):
            why += f" (it stopped writing: {answer['error']})"
        elif alive is not None and not alive():
            why += " (the recorder process exited)"
        out["error"] = f"audit recorder incomplete after {out['drain_s']:.1f} s: {why}"
    return out


def chain_summary(bag_dir: Path) -> dict:
    """summary.json keys of the finished bag's chain: the head `bag verify --expect-head` needs."""
    from audit_recorder.hashchain import final_head
    try:
        head, records = final_head(bag_dir)
    except (OSError, ValueError, KeyError) as exc:
        return {"audit_chain_head": None, "audit_chain_records": None,
                "audit_chain_error": f"cannot read the chain of {bag_dir}: {exc}"}
    return {"audit_chain_head": head, "audit_chain_records": records}


# ------------------------------------------------------------------ summary.json against the bag
def _bag_records(bags, namespace: str) -> dict:
    """The per-sample records of `bags` read back by rosbags (not by the supervisor's rclpy path):
    the plant's measurements, the filter's statuses and the samples its u_applied answered."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from glyco_ros import input_msg
    from glyco_ros.measurement_msg import MeasurementError, from_joint_state
    from glyco_ros.status_msg import FilterStatus, StatusError

    ns = namespace.rstrip("/")
    want = {f"{ns}/measurement": "m", f"{ns}/safety_filter/status": "f", f"{ns}/u_applied": "u"}
    out = {"measurement": {}, "answers": {}, "u_applied": set(), "ambiguous": set()}
    with tempfile.TemporaryDirectory() as tmp, \
            AnyReader(_readable(bags, Path(tmp)), default_typestore=get_typestore(Stores.ROS2_JAZZY)) as rd:
        conns = [c for c in rd.connections if c.topic in want]
        for conn, _, raw in rd.messages(connections=conns):
            msg = rd.deserialize(raw, conn.msgtype)
            kind = want[conn.topic]
            try:
                if kind == "m":
                    m = from_joint_state(msg)
                    old = out["measurement"].setdefault(m["sample"], m)
                    if old is not m and (list(old["x"]) != list(m["x"]) or any(
                            old[key] != m[key] for key in ("u_applied", "input_source", "q_glc"))):
                        out["ambiguous"].add(m["sample"])   # two different plant records for k
                elif kind == "f":
                    st = FilterStatus.from_msg(msg)
                    seen = out["answers"].setdefault(st.sample, [])
                    if all(s.values != st.values for s in seen):
                        seen.append(st)
                elif conn.msgtype == "sensor_msgs/msg/JointState":
                    out["u_applied"].add(input_msg.from_joint_state(msg)[0])
            except (MeasurementError, StatusError, input_msg.InputMessageError):
                continue                    # unusable messages are the nodes' to reject, not ours
    return out


def _readable(bags, tmp: Path) -> list[Path]:
    """The bags as rosbags can read them: one a killed recorder left unfinalised is recovered in a
    copy under `tmp` (the run's own files stay as they are, evidence)."""
    from audit_recorder.recover import recover
    from audit_recorder.segments import is_finalised, segment_paths
    out = []
    for i, bag in enumerate(Path(b) for b in bags):
        if (bag / "metadata.yaml").exists() and all(is_finalised(p) for p in segment_paths(bag)):
            out.append(bag)
            continue
        copy = tmp / f"{i}" / bag.name
        shutil.copytree(bag, copy)
        recover(copy)
        out.append(copy)
    return out


def check_summary_against_bag(run_dir: Path, namespace: str = "/perfusion") -> dict:
    """Is summary.json true? Recompute its per-sample figures from the bag (rosbags, the
    independent reader) with the same per-sample check the run used (record_check), and compare:
    samples, plant_inputs, uncertified_applied, fallbacks, the failed samples, and per sample of
    trajectory.csv the plant's input source, q_glc and the filter's input. Also: every stepped
    sample's measurement, and every answer the summary knows of, is in the bag.
    Returns {"ok": every figure the bag can check agrees, "complete": nothing missing from the
    bag, "disagreements": [lines], "figures": {name: [summary, bag]}, "missing_in_bag": {topic:
    samples}, "missing_lines"}; the totals are compared only when the bag is complete (a recorder
    that died leaves a hole: then only the samples present are checked, and the hole is named).
    A bag left unfinalised is recovered in a copy. Usable on any recorded run (fault lines, tests)."""
    import csv

    from glyco_guard.run.record_check import check_inputs
    from glyco_guard.run.summary import safe_input_of

    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    with (run_dir / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    params = {"file": {"/**/perfusion_sim": {"ros__parameters":
                                             _plant_params(run_dir / "params.yaml")}}}
    # the run folder's own bags (summary.json holds the paths at run time: a folder since moved or
    # copied, or a run on another disk, still checks against the bags beside its summary)
    bags = [run_dir / Path(b).name if (run_dir / Path(b).name).exists() else Path(b)
            for b in summary.get("bags") or [run_dir / "bag"]]
    try:
        rec = _bag_records(bags, namespace)
    except Exception as exc:  # noqa: BLE001 - an unreadable bag is the finding, named
        return {"ok": False, "complete": False, "figures": {}, "missing_in_bag": {},
                "disagreements": [f"cannot read the bag(s) {bags}: {exc}"], "missing_lines": []}
    chk = check_inputs(rec["measurement"], rec["answers"], safe_input_of(params))
    answered = {k for k in chk.samples if k in rec["answers"]}
    bag_fig = {"samples": len(chk.samples), "plant_inputs": chk.plant_inputs,
               "uncertified_applied": chk.uncertified_applied, "fallbacks": chk.fallbacks,
               "filter_fallbacks": sum(1 for k in answered
                                       if rec["answers"][k][-1].fallback not in ("none", "")),
               "mismatched_samples": sorted(chk.mismatches)[:100]}
    sum_fig = {key: summary.get(key) for key in bag_fig if key != "mismatched_samples"}
    sum_fig["mismatched_samples"] = (summary.get("input_check") or {}).get("mismatched_samples")
    figures = {key: [sum_fig[key], bag_fig[key]] for key in bag_fig}
    traj = {int(r["k"]) for r in rows}
    answered_here = {int(r["k"]) for r in rows if r["fallback"] != "no answer"}   # by the summary
    missing = {"measurement": [k for k in sorted(traj) if k + 1 not in rec["measurement"]],
               "safety_filter/status": sorted(k for k in answered_here if k not in rec["answers"]),
               "u_applied": sorted(answered - rec["u_applied"])}
    complete = not any(missing.values())
    # the run's totals can be recomputed only from a complete bag; per sample, every row can be
    bad = [f"{key}: summary.json {a!r}, the bag {b!r}" for key, (a, b) in figures.items()
           if a != b] if complete else []
    if rec["ambiguous"]:
        bad.append(f"the bag holds two different plant records for sample(s) "
                   f"{sorted(rec['ambiguous'])[:20]}")
    per_sample = []
    for r in rows:
        k = int(r["k"])
        after = rec["measurement"].get(k + 1)
        if after is None:
            continue                         # named in missing_in_bag
        source = chk.source_of.get(k)
        answers = rec["answers"].get(k, [])
        u_filter = float(answers[-1].u_applied) if answers else float("nan")
        same_u = (r["fallback"] == "no answer" and not answers) or \
            (answers and float(r["u_applied"]) == u_filter) or \
            (answers and r["u_applied"] == "nan" and u_filter != u_filter)
        if (source is not None and r["input_source"] != source) or \
                float(r["q_glc"]) != float(after["q_glc"]) or not same_u:
            per_sample.append(k)
    if per_sample:
        bad.append(f"trajectory.csv disagrees with the bag at sample(s) {per_sample[:20]}")
    return {"ok": not bad, "complete": complete, "disagreements": bad, "figures": figures,
            "missing_in_bag": {topic: ks[:100] for topic, ks in missing.items()},
            "missing_lines": [f"{topic} of {len(ks)} sample(s) not in the bag: {ks[:20]}"
                              f"{' ...' if len(ks) > 20 else ''}" for topic, ks in missing.items() if ks]}


def _plant_params(path: Path) -> dict:
    """The plant's ros__parameters from a run's params.yaml ({} if unreadable)."""
    import yaml
    try:
        return yaml.safe_load(path.read_text())["/**/perfusion_sim"]["ros__parameters"]
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        return {}


# ------------------------------------------------------------------ `glyco-guard bag check-summary`
def add_arguments(parser, name: str) -> None:  # noqa: ARG001 - the bag-command signature
    parser.add_argument("run_dir", help="a recorded run's folder (summary.json, trajectory.csv, bag/)")
    parser.add_argument("--json", action="store_true", help="print the whole result as JSON")


def run(args, name: str) -> int:  # noqa: ARG001 - the bag-command signature
    """0: summary.json agrees with the bag and the bag is complete; 1: it does not (named); 2: no run."""
    if not (Path(args.run_dir) / "summary.json").exists():
        print(f"glyco-guard bag check-summary: {args.run_dir}: no summary.json", file=sys.stderr)
        return 2
    result = check_summary_against_bag(Path(args.run_dir))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(("OK" if result["ok"] else "FAIL") + ": summary.json against the bag: " +
              ("; ".join(result["disagreements"]) or "every figure the bag can check agrees"))
        for line in result["missing_lines"]:
            print(f"INCOMPLETE: {line}")
    return 0 if result["ok"] and result["complete"] else 1
