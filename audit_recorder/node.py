"""The `audit_recorder` node: records every topic of its namespace (raw CDR) into a crash-tolerant bag.

Thin by design: it discovers topics, subscribes with the publishers' QoS, and hands bytes and DDS
timestamps to `BagWriter`; all file, chain and recovery logic lives in the plain-Python modules.
The graph's own topics are subscribed with their declared type (glyco_ros/graph_topics.py), never
the first one discovered; a publisher of another type on one of them is named (log, diagnostics
"foreign-typed publishers", metadata.yaml custom_data `audit_foreign_typed_publishers`), not recorded
(one participant can read a topic in one type only).

Parameters:
  output_dir (string, read-only)   bag directory to create; must not already hold a bag.
  segment_max_bytes (int, 0 = off) start a new <bag>_<n>.mcap past this size.
  segment_max_seconds (double)     ... or after this long (default one day).
  topics (string[])                record exactly these (relative names resolve in the namespace);
                                   empty = discover.
  namespace_only (bool)            when discovering: only topics under the node's namespace, plus
                                   /parameter_events, /diagnostics and /clock.
  hmac_key_file (string, read-only) key for an HMAC-SHA256 chain (see hashchain.py); empty = SHA-256.
  fsync_interval_s (double, read-only) fsync bag and chain at most this long apart (default 0.5;
                                   0 = after every message). What one wake-up took is flushed to the
                                   kernel together, once (per message it was ~40 % of the recorder's
                                   CPU under a 1 kHz flood, py-spy), so a killed recorder loses only
                                   what it had not written yet (see coalesce_s) and that batch; the interval bounds what an OS crash
                                   / power loss can take (see bag_writer.py).
  coalesce_s (double, 0..0.1)      after a wake-up that took messages, let the rest of the burst
                                   arrive for this long before taking again (default 0.005). Each
                                   wake-up costs ~50 µs of CPU on a VM, and a lockstep sample's ~9
                                   messages arrive over ~5 ms: 5 ms makes it ~1 wake-up per sample
                                   instead of ~6 (diagnostics "messages per wake-up"). The price:
                                   a SIGKILL also loses what arrived in the last coalesce_s (it is
                                   in DDS's queue, not yet written) — at 5-min real-time samples
                                   that is at most the sample in flight. 0 = take at once.
Service `~/flush` (std_srvs/Trigger): takes what DDS has delivered, then answers with the per-topic
counts recorded so far (`message`: JSON {"recorded": {topic: n}, "dropped": n, "error": text}).
A supervisor that knows how many messages it published waits for those counts instead of an idle
period (the recorder records its own diagnostics, so it is never idle). Served by the executor tick,
i.e. within about SERVICE_PERIOD_S; it costs the recording path nothing.

  max_message_bytes (int, read-only) a message larger than this (CDR bytes; default 1 MiB) is not
                                   copied nor recorded: the bag gets a note instead, on REFUSED_TOPIC
                                   (~/refused, diagnostic_msgs/DiagnosticStatus: topic, bytes,
                                   publisher node and GID, its timestamps and sequence number), and
                                   it is counted ("messages refused (oversized)"; metadata.yaml
                                   custom_data audit_refused_oversized). The graph's own messages are
                                   a few kB: a 20 MB one is a fault to name, not a record to keep at
                                   the price of the recorder's memory bound.
  foreign_rate_budget (int)        a writer on one of the graph's per-sample topics that is not the
                                   topic's declared node (graph_topics.WRITERS: a foreign node) is
                                   recorded up to this many messages per second (default 0 = every
                                   message; `glyco-guard run`: 50, config/glyco_guard.yaml: a
                                   standalone recorder does not know the graph's node names); the
                                   rest are not copied, counted and named by
                                   publisher ("foreign, not recorded: rate budget" in diagnostics,
                                   metadata.yaml custom_data audit_foreign_not_recorded_rate_budget,
                                   the ~/flush answer, summary.json). A 1 kHz flood made the recorder
                                   copy, hash and write every copy and lose real messages under it.
                                   The graph's own writers are never budgeted.
  queue_depth (int, read-only)     reader history depth of every subscription (at least this, and at
                                   least the publisher's; default 1000): a short stall of the recorder
                                   (disk, GC, rotation) queues messages instead of overwriting them.
                                   Reliability and durability are copied from the publishers.

Threading: one thread. Recorded messages are taken by `TakeLoop` (one reused wait set, every ready
subscription drained per wake-up: take_loop.py says why not the executor); the executor serves the
cold path (parameter services, discovery and diagnostics timers, QoS events) in a tick every
SERVICE_PERIOD_S, so a parameter request is answered within about that; the tick also fsyncs when
due while no message comes in.

Stopping: SIGINT or SIGTERM sets a flag (the node installs its own handlers instead of rclpy's, which
would shut the context down before the queues could be read); the main loop then takes what DDS has
already delivered (until nothing arrived for DRAIN_IDLE_S, at most DRAIN_MAX_S), closes the bag and
shuts down. A second signal skips the drain.

Fault injection for tests: env GLYCO_GUARD_RECORDER_FAIL_AFTER=N makes the writer fail after N messages.
A write error does not stop the node: it stops writing, counts what it drops and reports ERROR on
/diagnostics (with the error text) until restarted, so the gap is visible rather than silent.
"""
from __future__ import annotations

import json
import os
import sys
import time
from datetime import datetime, timezone
from functools import partial

import rclpy
from rclpy.clock import Clock, ClockType
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.serialization import serialize_message
from rclpy.signals import SignalHandlerOptions

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from std_srvs.srv import Trigger
from glyco_ros import diagnostics
from glyco_ros.graph_topics import conflicts, declared_type, declared_writer, own

from glyco_ros.ros_params import declare_table
from glyco_ros.take_executor import TakeExecutor

from .bag_writer import TYPESTORE, BagWriter
from .params import NODE_PARAMS
from .completeness import BUDGET_KEY, REFUSED_KEY, ForeignRateBudget, SequenceGaps
from .qos_map import message_class, subscription_qos, to_bag_qos
from .run_loop import StopRequest, drain, serve
from .take_loop import TakeLoop, TakeLoopGroup

FAIL_AFTER_ENV = "GLYCO_GUARD_RECORDER_FAIL_AFTER"
FOREIGN_TYPED_KEY = "audit_foreign_typed_publishers"   # metadata.yaml custom_data: JSON list of lines
GLOBAL_TOPICS = ("/parameter_events", "/diagnostics", "/clock")
REFUSED_TOPIC = "~/refused"      # the recorder's notes of messages it did not record (oversized)
REFUSED_TYPE = "diagnostic_msgs/msg/DiagnosticStatus"


class RecorderStartError(RuntimeError):
    """The bag cannot be created: the recorder must not run without recording."""


class AuditRecorder(Node):
    def __init__(self) -> None:
        super().__init__("audit_recorder")
        declare_table(self, NODE_PARAMS)
        gp = lambda name: self.get_parameter(name).value  # noqa: E731
        stamp = datetime.now(timezone.utc).strftime("%Y%m%dT%H%M%SZ")
        out = gp("output_dir") or f"audit_bags/audit_{stamp}"
        max_bytes, max_seconds = gp("segment_max_bytes"), gp("segment_max_seconds")
        key_file, fsync_interval = gp("hmac_key_file"), gp("fsync_interval_s")
        self.queue_depth, self.coalesce_s = gp("queue_depth"), gp("coalesce_s")
        self.u_desired_type = gp("u_desired_type")
        fail_after = os.environ.get(FAIL_AFTER_ENV)
        try:
            key = open(key_file, "rb").read().strip() if key_file else None
            self.writer = BagWriter(out, segment_max_bytes=max_bytes, segment_max_seconds=max_seconds,
                                    hmac_key=key, fsync_interval_s=fsync_interval,
                                    fail_after=int(fail_after) if fail_after else None)
        except (OSError, ValueError) as exc:
            raise RecorderStartError(f"cannot record to {os.path.abspath(out)}: {exc}") from exc
        self.add_post_set_parameters_callback(self._on_parameters_set)
        self._subscriptions_by_topic: dict[str, object] = {}
        self.gaps = SequenceGaps()
        self.budget = ForeignRateBudget(gp("foreign_rate_budget"), self._is_own_writer)
        self.refused: dict[tuple[str, str], int] = {}     # (topic, publisher) -> oversized refused
        self._refused_topic = self.resolve_topic_name(REFUSED_TOPIC)
        self.writer.add_topic(self._refused_topic, REFUSED_TYPE)
        self._take_group = TakeLoopGroup()
        self.take_loop = TakeLoop(self.context, max_bytes=gp("max_message_bytes"))
        self.take_loop.after_batch = self._flush_batch   # one flush per wake-up, not per message
        self._unrecordable: set[str] = set()
        self._foreign_typed: list[str] = []   # publishers of another type on the graph's topics
        self._error = ""
        self._dropped = 0
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        steady = Clock(clock_type=ClockType.STEADY_TIME)  # keeps running when /clock stops
        self.create_timer(1.0, self._discover, clock=steady)
        self.create_timer(1.0, self._publish_diagnostics, clock=steady)
        self.create_service(Trigger, "~/flush", self._on_flush)
        self.get_logger().info(f"recording to {self.writer.bag_dir.resolve()}")
        self._discover()

    # -- topics ---------------------------------------------------------------------------------
    def _wanted(self) -> list[tuple[str, list[str]]]:
        graph = self.get_topic_names_and_types()
        configured = self.get_parameter_or("topics", None)
        names = configured.value if configured is not None and configured.value else None
        if names:
            wanted = {self.resolve_topic_name(n) for n in names}
            return [(t, types) for t, types in graph if t in wanted]
        ns = self.get_namespace().rstrip("/") + "/"
        namespace_only = self.get_parameter("namespace_only").value
        return [(t, types) for t, types in graph
                if not namespace_only or ns == "/" or t.startswith(ns) or t in GLOBAL_TOPICS]

    def _discover(self) -> None:
        ns = self.get_namespace()
        for topic, types in self._wanted():
            if topic in self._subscriptions_by_topic or topic in self._unrecordable:
                continue
            # the graph's own topics by their declared type (glyco_ros.graph_topics): a stray
            # publisher of another type, up first, must not decide what this reader is
            declared = declared_type(topic, ns, self.u_desired_type)
            infos = self.get_publishers_info_by_topic(topic)
            self._note_foreign_types(topic, declared, infos)
            publishers = own(infos, declared)
            if not publishers:
                continue  # only subscribers so far: wait to see what QoS is offered
            msgtype = declared or types[0]
            if msgtype not in TYPESTORE.fielddefs or (declared is None and len(types) > 1):
                self._unrecordable.add(topic)
                self.get_logger().error(f"not recording {topic}: type(s) {types} not a single "
                                        "standard Jazzy message type")
                continue
            offered = [p.qos_profile for p in publishers]
            qos = subscription_qos(offered, self.queue_depth)
            self.writer.add_topic(topic, msgtype, [to_bag_qos(p) for p in offered])
            on_message = partial(self._on_message, topic)
            sub = self.create_subscription(message_class(msgtype), topic, on_message, qos,
                                           callback_group=self._take_group, raw=True)
            admit = None
            if declared_writer(topic, ns) is not None and self.budget.per_second > 0:
                admit = partial(self._admit, topic)
            self.take_loop.add(sub, on_message, admit)
            self._subscriptions_by_topic[topic] = sub
            self.get_logger().info(f"recording {topic} [{msgtype}]")
        for topic in self._subscriptions_by_topic:     # an intruder may come later
            self._note_foreign_types(topic, declared_type(topic, ns, self.u_desired_type),
                                     self.get_publishers_info_by_topic(topic))

    def _note_foreign_types(self, topic: str, declared: str | None, infos) -> None:
        """Name each publisher of another type on one of the graph's topics (once, kept for the
        diagnostics and the bag's metadata): one participant can read a topic in one type only,
        so their messages are not recorded; who sent them, and as what, is."""
        for line in conflicts(topic, declared, infos):
            if line not in self._foreign_typed:
                self._foreign_typed.append(line)
                self.get_logger().warn(f"type conflict, not recorded: {line}")

    def _publisher_name(self, topic: str, gid: bytes) -> str:
        """The node of a publisher GID, from the graph (looked up once per new GID)."""
        name = self.gaps.names.get(gid)
        if name is None:
            for p in self.get_publishers_info_by_topic(topic):
                if bytes(p.endpoint_gid) == gid and not p.node_name.startswith("_NODE_"):
                    name = f"{p.node_namespace.rstrip('/')}/{p.node_name}"
                    self.gaps.names[gid] = name
        return name or "<unknown>"

    def _is_own_writer(self, topic: str, gid: bytes) -> bool | None:
        """Is `gid` the topic's declared writer node? None while the graph has not named it."""
        name = self._publisher_name(topic, gid)
        if name == "<unknown>":
            return None
        return name == declared_writer(topic, self.get_namespace())

    def _admit(self, topic: str, gid: bytes, sequence: int) -> bool:
        """Before the copy: a foreign writer past its rate budget is counted, not recorded (its
        sequence is still observed, so what the budget left out is not counted as lost)."""
        if self.budget.admit(topic, gid, time.monotonic()):
            return True
        self.gaps.observe(topic, sequence, gid)
        return False

    def _on_message(self, topic: str, data: bytes | None, info: dict) -> None:
        if self._error:
            self._dropped += 1
            return
        gid = info.get("publisher_gid")
        if gid is not None and gid not in self.gaps.names:
            self._publisher_name(topic, gid)
        self.gaps.observe(topic, info.get("publication_sequence_number"), gid)
        if data is None:   # past max_message_bytes: a note of it, not its payload
            topic, data = self._refused_topic, self._refusal_note(topic, info)
        try:
            self.writer.write(topic, data, info["received_timestamp"], info["source_timestamp"],
                              flush=False)
        except Exception as exc:  # noqa: BLE001 - any write failure must become a visible ERROR
            self._error = f"{type(exc).__name__}: {exc}"
            self._dropped += 1
            self.get_logger().error(f"recording stopped, write failed: {self._error}")

    def _flush_batch(self) -> None:
        if self._error:
            return
        try:
            self.writer.flush()
        except Exception as exc:  # noqa: BLE001 - as a failed write: stop, report ERROR
            self._error = f"{type(exc).__name__}: flush failed: {exc}"
            self.get_logger().error(f"recording stopped, {self._error}")

    def _refusal_note(self, topic: str, info: dict) -> bytes:
        gid = info.get("publisher_gid") or b""
        who = self.gaps.names.get(gid, "<unknown>")
        key = (topic, f"{who} (gid {gid.hex()})")
        self.refused[key] = self.refused.get(key, 0) + 1
        if self.refused[key] == 1:
            self.get_logger().warning(f"not recording a {info['size']}-byte message on {topic} from "
                                      f"{key[1]}: over max_message_bytes; a note is recorded")
        values = {"topic": topic, "bytes": info["size"], "max_message_bytes": self.take_loop.max_bytes,
                  "publisher": who, "publisher_gid": gid.hex(),
                  "source_timestamp": info["source_timestamp"],
                  "publication_sequence_number": info.get("publication_sequence_number")}
        return serialize_message(DiagnosticStatus(
            level=DiagnosticStatus.WARN, name=f"{self.get_name()}: refused", hardware_id=who,
            message=f"oversized message on {topic} not recorded ({info['size']} bytes)",
            values=[KeyValue(key=k, value=str(v)) for k, v in values.items()]))

    def describe_budget(self) -> str:
        return self.budget.describe(self.gaps.names)

    def describe_refused(self) -> str:
        return "; ".join(f"{t} from {who}={n}" for (t, who), n in sorted(self.refused.items())) or "-"

    def _on_flush(self, request, response):  # noqa: ARG002 - Trigger has an empty request
        """Take what is queued (a few rounds at most), answer with the per-topic counts."""
        for _ in range(10):
            if not self.take_loop.spin_once(0.0):
                break
        response.success = not self._error
        recorded = self.writer.topic_counts      # an oversized message counts: its note is in
        for (topic, _), n in self.refused.items():
            recorded[topic] = recorded.get(topic, 0) + n
        for topic, n in self.budget.by_topic().items():   # accounted for: counted and named
            recorded[topic] = recorded.get(topic, 0) + n
        response.message = json.dumps({"recorded": recorded, "refused": self.describe_refused(),
                                       "not_recorded_rate_budget": self.describe_budget(),
                                       "dropped": self._dropped, "error": self._error})
        return response

    def sync_if_due(self) -> None:
        """fsync when the interval is due, also while no message comes in (bounds the OS-crash
        window); called by the main loop between waits."""
        if self._error:
            return
        try:
            self.writer.sync_if_due()
        except OSError as exc:
            self._error = f"{type(exc).__name__}: fsync failed: {exc}"
            self.get_logger().error(f"recording stopped, {self._error}")

    def _on_parameters_set(self, params: list[Parameter]) -> None:
        for p in params:
            if p.name == "segment_max_bytes":
                self.writer.segment_max_bytes = p.value
            elif p.name == "segment_max_seconds":
                self.writer.segment_max_seconds = p.value
            elif p.name == "coalesce_s":
                self.coalesce_s = p.value

    # -- diagnostics ----------------------------------------------------------------------------
    def _publish_diagnostics(self) -> None:
        w = self.writer
        counts = w.topic_counts
        values = {
            "messages recorded": w.message_count,
            "messages dropped": self._dropped,
            "messages lost before recording": self.gaps.total,
            "lost by topic": self.gaps.describe(),
            "lost by publisher": self.gaps.describe_publishers(),
            "messages refused (oversized)": sum(self.refused.values()),
            "refused by publisher": self.describe_refused(),
            "foreign, not recorded: rate budget": self.budget.total,
            "not recorded (rate budget) by publisher": self.describe_budget(),
            "bytes recorded": w.bytes_written,
            "messages per wake-up": f"{self.take_loop.taken / max(self.take_loop.wakes, 1):.2f}",
            "segment": w.segment_path.name if not self._error else "-",
            "topics": "; ".join(f"{t}={n}" for t, n in sorted(counts.items())),
            "chain head": w.chain.head,
            "last error": self._error or "-",
            "foreign-typed publishers": "; ".join(self._foreign_typed) or "-",
            "bag": str(w.bag_dir.resolve()),
        }
        if self._error:
            level, text = "ERROR", f"not recording: {self._error}"
        elif self.gaps.total:
            level, text = "WARN", (f"recording {len(counts)} topics; {self.gaps.total} message(s) "
                                   "lost before recording (publisher sequence gaps)")
        elif self._foreign_typed:
            level, text = "WARN", (f"recording {len(counts)} topics; {len(self._foreign_typed)} "
                                   "publisher(s) of another type on the graph's topics, not recorded")
        else:
            level, text = "OK", f"recording {len(counts)} topics"
        self._diag_pub.publish(diagnostics.build(
            f"{self.get_name()}: recording", level, text, self.get_fully_qualified_name(), values,
            stamp=self.get_clock().now().to_msg()))

    def close(self) -> None:
        """Finalise the bag (metadata.yaml) and print the chain head so it is anchored in the logs."""
        try:
            head = self.writer.close({**self.gaps.custom_data(),
                                      FOREIGN_TYPED_KEY: json.dumps(self._foreign_typed),
                                      REFUSED_KEY: self.describe_refused(),
                                      BUDGET_KEY: self.describe_budget()})
        except Exception as exc:  # noqa: BLE001 - report, then let `bag recover` finish the job
            print(f"audit_recorder: closing {self.writer.bag_dir} failed: {exc}; "
                  "run `glyco-guard bag recover`", file=sys.stderr, flush=True)
            return
        print(f"audit_recorder: closed {self.writer.bag_dir} with {self.writer.message_count} "
              f"messages, {self.gaps.total} lost before recording ({self.gaps.describe()}); "
              f"chain head {head}", flush=True)


def main(args=None) -> int:
    # rclpy's own handlers would shut the context down at SIGINT/SIGTERM, and a shut-down context
    # cannot be spun to take what is still queued: handle both signals here instead.
    rclpy.init(args=args, signal_handler_options=SignalHandlerOptions.NO)
    stop = StopRequest()
    stop.install()
    node = executor = None
    try:
        node = AuditRecorder()
        executor = TakeExecutor()     # the cold path (services, timers), as every node spins
        executor.add_node(node)
        serve(executor, node, stop)
        taken = drain(node, stop=stop)
        print(f"audit_recorder: stop requested; drained {taken} queued message(s)", flush=True)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RecorderStartError as exc:
        print(f"audit_recorder: FATAL: {exc}", file=sys.stderr, flush=True)
        return 1
    finally:
        if node is not None:
            node.close()
            if executor is not None:
                executor.shutdown(timeout_sec=0)
            node.destroy_node()
        rclpy.try_shutdown()
        stop.restore()
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
