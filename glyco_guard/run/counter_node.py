"""End of a run's audit trail: wait until the recorder holds every per-sample message, then anchor
the chain's final head in summary.json.

Why counts, not silence: the recorder records its own 1 Hz diagnostics, so "nothing new for a while"
never happens and a settle-based wait always ran into its timeout. Instead the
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
import time
from functools import partial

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
