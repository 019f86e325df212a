"""The live view's DDS source: readers of the graph's topics in the view's own node.

On demand (sampled mode): a topic has a DDS reader only while a Foxglove client subscribes to its
channel (or to a JSON channel derived from it); every channel is advertised from the start. An
enabled view nobody watches therefore costs the loop nothing: no reader, so no DDS thread receives
the loop's messages and no writer of the loop sends to it. A client's subscription makes the reader
within one poll (1/rate); a latched topic then delivers its current value at once.

Sampled by default (`--live-rate HZ`, at most 10): best-effort readers (reliable on latched topics, see
`_qos`) keep only the newest message
(KEEP_LAST(1), durability copied from the publishers; never KEEP_ALL, so a stalled viewer can
never block a publisher of the loop) and nothing wakes per message: a fixed-rate poll takes the newest
message of each reader and forwards it, and the JSON channels follow at that rate. The view's
Python work per second is then bounded by the poll, not the loop's rate: a lockstep run makes ~9
messages per sample at tens of samples/s, and forwarding all of them cost the loop several ms per
sample (the view's CPU per message competes with the nodes; figures: docs/performance.md). Its DDS
threads still receive every message of the topics it reads: that part follows the loop. Sampling is right for a viewer: an
operator reads plots at human rates, and at the plant's 5-minute samples
every message is forwarded anyway; the record is the audit bag, not the view. `/diagnostics` and
`/parameter_events` keep a short queue and are forwarded whole: several writers share them, at ~1
message per writer per second, and depth 1 would keep only the newest writer's. `--live-rate 0`
forwards every message as it arrives (one `TakeLoop`, audit_recorder/take_loop.py: a reused wait
set, every ready reader drained per wake-up, deep KEEP_LAST readers), at the cost measured by
bench/live_view_overhead.py.
"""
from __future__ import annotations

import time

from glyco_guard.live.source import GLOBAL_TOPICS, SHARED_DEPTH, Source
from glyco_guard.proc.graph_names import LIVE_VIEW_NODE

DISCOVER_PERIOD_S = 5.0   # finds topics beyond CORE_TOPICS; each look costs ~1-4 ms on a loaded VM
EVERY_MESSAGE_DEPTH = 1000


def open_context():
    """The view process's own rclpy context (its signal handlers off: the process handles them)."""
    import rclpy
    from rclpy.context import Context
    from rclpy.signals import SignalHandlerOptions
    ctx = Context()
    rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)
    return ctx


def close_context(ctx) -> None:
    import rclpy
    rclpy.try_shutdown(context=ctx)


class DdsSource(Source):
    """Raw subscriptions of `context` in a node of the view's own (LIVE_VIEW_NODE)."""

    name = "dds"

    def __init__(self, view, context) -> None:
        super().__init__(view)
        self._context = context
        self._readers: dict = {}          # topic -> (subscription, on_message), for the sampled poll
        self._unmet = False               # a wanted topic had no publisher yet: look again
        self.readers_made = 0

    def stats(self) -> dict:
        return {"readers_made": self.readers_made, "readers_at_end": len(self._readers)}

    def run(self) -> None:
        from rclpy.node import Node

        from audit_recorder.take_loop import TakeLoop, TakeLoopGroup

        view = self.view
        try:
            self._node = Node(LIVE_VIEW_NODE, namespace=view.namespace,
                              context=self._context, start_parameter_services=False)
            self._group = TakeLoopGroup()
            self._loop = TakeLoop(self._context)
        except Exception as exc:  # noqa: BLE001 - reported, the run goes on without a view
            view.errors.append(f"live view: cannot create its node: {exc}")
            view._ready.set()
            return
        try:
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            # reliable + volatile matches every reliable publisher, latched or not; we are there
            # before the first message, so nothing latched is missed
            for rel, msgtype in view.core_topics.items():
                topic = view.absolute(rel)
                view.advertise(topic, msgtype, self._qos(
                    topic, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)))
        except Exception as exc:  # noqa: BLE001 - reported; discovery may still find them
            view.errors.append(f"live view: {exc}")
        view.started()
        try:
            self._serve()
        except Exception as exc:  # noqa: BLE001 - context shut down under us, or a bug: say so
            if self._context.ok():
                view.errors.append(f"live view stopped: {type(exc).__name__}: {exc}")
        finally:
            view.cpu_s = time.thread_time()      # this thread's CPU since it started
            try:
                self._node.destroy_node()
            except Exception:  # noqa: BLE001 - context already gone
                pass

    def _serve(self) -> None:
        """Poll (sampled) or spin the TakeLoop (every message) until stopped; discover meanwhile."""
        view, pacer = self.view, self.view.pacer
        next_discover = 0.0
        if pacer is not None:
            pacer.restart()
        while not view._stop.is_set() and self._context.ok():
            now = time.monotonic()
            if now >= next_discover:
                self._discover()
                next_discover = now + DISCOVER_PERIOD_S
            if pacer is not None:
                view._stop.wait(min(pacer.wait_s(), max(0.0, next_discover - now)))
                if not pacer.wait_s():
                    began = time.monotonic()
                    self._apply_demand()
                    self._poll()
                    pacer.polled(began)
                continue
            n = self._loop.spin_once(min(0.2, max(0.0, next_discover - time.monotonic())))
            if n:
                view.wakes += 1
                if view.coalesce_s:
                    time.sleep(view.coalesce_s)   # let the rest of the sample's burst arrive
        if self._context.ok():          # stopping: what arrived since the last poll, once
            if pacer is not None:
                self._apply_demand()
                self._poll()
            else:
                self._loop.spin_once(0.0)

    def advertised(self, topic: str, msgtype: str, channel, qos) -> None:
        if self.view.rate_hz:             # sampled: a reader once a client wants the channel
            self._unmet = True            # a client may want it already (a JSON channel made from it)
            self._apply_demand()
            return
        self._loop.add(self._reader(topic, msgtype, qos), self.view.handler(topic, channel, msgtype))

    def _discover(self) -> None:
        from audit_recorder.bag_writer import TYPESTORE
        from audit_recorder.qos_map import subscription_qos

        node, view = self._node, self.view
        prefix = view.namespace.rstrip("/") + "/"
        for topic, types in node.get_topic_names_and_types():
            if topic in view._channels or not (topic.startswith(prefix) or topic in GLOBAL_TOPICS):
                continue
            if len(types) != 1 or types[0] not in TYPESTORE.fielddefs:
                continue
            publishers = [p for p in node.get_publishers_info_by_topic(topic)
                          if p.node_name != node.get_name()]
            if not publishers:
                continue          # only subscribers so far: wait to see what QoS is offered
            view.advertise(topic, types[0],
                           self._qos(topic, subscription_qos([p.qos_profile for p in publishers])))

    def _qos(self, topic: str, matching):
        """The reader's QoS from `matching` (durability and reliability that match the publishers).

        Every message: as matched, a deep history. Sampled: the newest message only (except on the
        shared low-rate topics, where one writer's message must not hide another's), and best
        effort on volatile topics: a lost sample is superseded by the next poll anyway, while a
        reliable reader costs the view and every writer of the loop heartbeats and acknowledgements
        (measured: ~6 ms of CPU per second in the view's DDS event thread alone). Best effort
        matches any writer."""
        from rclpy.qos import DurabilityPolicy, ReliabilityPolicy
        if not self.view.rate_hz:
            matching.depth = EVERY_MESSAGE_DEPTH
            return matching
        matching.depth = SHARED_DEPTH if topic in GLOBAL_TOPICS else 1
        if matching.durability != DurabilityPolicy.TRANSIENT_LOCAL:
            # a latched topic stays reliable: Fast DDS hands a late reader the writer's current
            # value only over the reliable protocol (measured: a best-effort one got nothing)
            matching.reliability = ReliabilityPolicy.BEST_EFFORT
        return matching

    def _poll(self) -> None:
        """Sampled mode: forward what each reader holds (its newest message), without a wait set.
        `take_message` on the raw handle is what TakeLoop (and rclpy's wait_for_message) uses."""
        self.view.wakes += 1
        for sub, on_message in self._readers.values():
            for _ in range(SHARED_DEPTH):
                msg_info = sub.handle.take_message(sub.msg_type, True)
                if msg_info is None:
                    break
                on_message(*msg_info)

    def _reader(self, topic: str, msgtype: str, qos):
        from audit_recorder.qos_map import message_class
        self.readers_made += 1
        return self._node.create_subscription(message_class(msgtype), topic, lambda *_: None, qos,
                                              callback_group=self._group, raw=True)

    def _qos_now(self, topic: str):
        """The reader's QoS from the publishers as offered now (None: none discovered yet). A
        reader made mid-run comes after the first messages: with the publishers' durability a
        latched topic hands over its current value at once."""
        from audit_recorder.qos_map import subscription_qos
        offered = [p.qos_profile for p in self._node.get_publishers_info_by_topic(topic)
                   if p.node_name != self._node.get_name()]
        return self._qos(topic, subscription_qos(offered)) if offered else None

    def _apply_demand(self) -> None:
        """Make or drop readers as clients (un)subscribe; runs in the view's thread only, and
        does nothing while no client changed its subscriptions and no wanted topic is unmet."""
        view = self.view
        if not view._events and not self._unmet:
            return
        view.take_demand()
        self._unmet = False
        for topic, msgtype in view._specs.items():
            wanted = view.wanted(topic)
            if wanted and topic not in self._readers:
                now = self._qos_now(topic)
                if now is None:           # no publisher yet: asked again at the next poll
                    self._unmet = True
                    continue
                self._readers[topic] = (self._reader(topic, msgtype, now),
                                        view.handler(topic, view._channels[topic], msgtype))
            elif not wanted and topic in self._readers:
                self._node.destroy_subscription(self._readers.pop(topic)[0])
