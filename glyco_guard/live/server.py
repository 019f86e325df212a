"""The live view's Foxglove WebSocket server: the channels, the clients' demand, what is forwarded.

Every topic of the namespace plus /diagnostics and /parameter_events is advertised with its ROS 2
schema (encoding `ros2msg`, text from the rosbags typestore, the same the audit bag carries) and
forwarded as the CDR bytes DDS delivered, so Foxglove decodes them itself. Where the bytes come from
is the source's business (source.py: the bag the recorder writes, or DDS readers).

Besides the ROS topics, three small JSON channels make the string-valued status records plottable
(Foxglove's Plot panel does not plot strings): `/glyco_guard/live/filter` and `.../adaptor` (every
value of safety_filter/status and margin_adaptor/status, numbers parsed), `.../limits` (the q_glc
bound and the P_G0 target from the run's configuration, re-logged with every q_glc so a plot draws
the line). The server has no client-publish, parameter or service capability: a viewer cannot
change the graph.

What a client gets (checked with the official @foxglove/ws-protocol client, test/js): each message
at most once per channel (sampled, a channel is logged only while a client watches it, so only a
channel nobody watched is handed the newest on subscription), a log time per channel that never
goes back (several writers share /diagnostics), and at the end a status message
(END_STATUS_ID) before foxglove-sdk's close, whose frame has no code (clients report 1005). The
subprotocol is foxglove-sdk's `foxglove.sdk.v1`: a client offering only `foxglove.websocket.v1`
gets HTTP 400 (README).
"""
from __future__ import annotations

import json
import threading
import time
from collections import deque

from glyco_guard.live.cdr import status_from_cdr
from glyco_guard.live.pacer import DEFAULT_CPU_BUDGET_PCT, PollPacer
from glyco_guard.live.source import CORE_TOPICS, DERIVED, DERIVED_FROM
from glyco_guard.live.status_json import status_json
from glyco_ros import graph_topics

DEFAULT_PORT = 8765
END_STATUS_ID = "glyco_guard.live.end"    # the status message a client gets when the view closes
END_NOTICE = "glyco-guard: the live view is closing (the audit bag is the complete record)"
END_FLUSH_S = 0.3         # between that status and the server's stop (which drops unsent messages)
DEFAULT_RATE_HZ = 10.0      # ~1 ms of the view's CPU per poll on the 2-core VM (SDK log, take, status)


class LiveViewServer:
    """Foxglove WebSocket server fed from one source (`bag_root` given: the recorder's bag, else
    raw subscriptions of `context`), in a daemon thread (run inside the live-view process; usable
    in any process that can spare the GIL).

    `port=0` picks a free port (see `.port`). `host` defaults to loopback: the view is an
    information disclosure to anyone who can reach the port (docs/security.md), so binding all
    interfaces is an explicit choice (`--live-host 0.0.0.0`)."""

    def __init__(self, context, namespace: str, port: int = DEFAULT_PORT, host: str = "127.0.0.1",
                 limits: dict | None = None, rate_hz: float = DEFAULT_RATE_HZ,
                 coalesce_s: float = 0.02, name: str = "glyco_guard", bag_root=None,
                 cpu_budget_pct: float | None = DEFAULT_CPU_BUDGET_PCT, cpu_clock=None,
                 u_desired_type: str | None = None):
        import foxglove

        if rate_hz < 0:
            raise ValueError(f"live view rate {rate_hz} Hz: must be >= 0 (0 = every message)")
        if bag_root is not None and not rate_hz:
            raise ValueError("live view: reading the bag needs a rate > 0 (sampled mode)")
        self._last_log: dict = {}         # channel topic -> the log time last sent on it
        self.log_time_raised = 0          # messages whose log time was raised to the channel's last
        self.namespace = "/" + namespace.strip("/")
        # u_desired of the run's configured type (a reader of another type is a type conflict)
        self.core_topics = dict(CORE_TOPICS, **{"u_desired": graph_topics.u_desired_type_of(u_desired_type)})
        self.limits = dict(limits or {})
        self._limits_json = json.dumps(self.limits).encode()
        self.rate_hz = rate_hz
        # sampled mode: polls paced by the CPU they cost. Reading the bag, that is the whole
        # view process's (the poll and the SDK's sends; pass time.thread_time when this server
        # runs inside another process). Over DDS, the view thread's only: the DDS threads receive
        # every message of a watched topic whatever the pacing, and must not slow the polls.
        if cpu_clock is None:
            cpu_clock = time.process_time if bag_root is not None else time.thread_time
        self.pacer = PollPacer(rate_hz, cpu_budget_pct, cpu=cpu_clock) if rate_hz else None
        self.coalesce_s = coalesce_s   # every-message mode: 20 ms batching is invisible, saves wake-ups
        self._specs: dict = {}            # topic -> msgtype: advertised, read on demand
        self._demand: dict = {}           # channel topic -> clients subscribed to it
        self._events: deque = deque()     # (topic, +1 | -1) from the SDK's thread to ours
        self._fx_context = foxglove.Context()
        self._server = None
        self.host = host
        self._channels: dict = {}         # topic -> foxglove.Channel
        self._derived = {which: foxglove.Channel(      # advertised up front, before any status
            f"{DERIVED}/{which}", message_encoding="json", context=self._fx_context,
            schema=foxglove.Schema(name=f"glyco_guard.live.{which}", encoding="jsonschema",
                                   data=json.dumps({"type": "object"}).encode()))
            for which in DERIVED_FROM.values()}
        self.forwarded = 0                 # messages handed to the SDK
        self.wakes = 0                     # polls (sampled) or wake-ups with messages (every message)
        self.errors: list[str] = []
        self.cpu_s = 0.0
        self._cpu_ready = 0.0
        self.report = False
        self._reported = False
        self._stop = threading.Event()
        self._ready = threading.Event()
        if bag_root is not None:          # read what the recorder wrote: no DDS reader at all
            from glyco_guard.live.bag_source import BagSource
            self.source = BagSource(self, bag_root)
        else:
            from glyco_guard.live.dds_source import DdsSource
            self.source = DdsSource(self, context)
        self._thread = threading.Thread(target=self.source.run, name="glyco_guard_live_view", daemon=True)
        self._thread.start()
        self._ready.wait(30.0)
        # the server only now: a client connecting while channels were still being created could
        # subscribe to one the server did not know yet ("subscribe to unknown channel", measured
        # with foxglove-sdk 0.30.3), and that subscription was lost for good
        try:
            self._server = foxglove.start_server(name=name, host=host, port=port,
                                                 context=self._fx_context,
                                                 server_listener=_Demand(self._events))
        except Exception:
            self._stop.set()
            self._thread.join(5.0)
            raise
        self.port = self._server.port

    # -- public --------------------------------------------------------------------------------
    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def topics(self) -> list[str]:
        return sorted(self._channels)

    def close(self, notice: str | None = None) -> dict:
        """Stop the thread (after one last poll, so a viewer ends on the run's last state), tell
        the clients why (`notice`, a Foxglove status message, level info: it travels behind the
        messages already queued), then stop the server and the node (idempotent); returns
        `stats()`, printed when `report` is set (the run's log then says what the view cost).

        The close itself is foxglove-sdk's: a clean closing handshake whose close frame carries
        no status code (the SDK sends `Close(None)`, 0.30.3), which a client reports as 1005."""
        self._stop.set()
        self._thread.join(5.0)
        server, self._server = self._server, None
        if server is not None:
            try:
                from foxglove.websocket import StatusLevel
                server.publish_status(notice or END_NOTICE, StatusLevel.Info, id=END_STATUS_ID)
                time.sleep(END_FLUSH_S)   # stop() drops what the SDK has not sent yet
                server.stop()
            except Exception:  # noqa: BLE001 - already stopped
                pass
        stats = self.stats()
        if self.report and not self._reported:
            self._reported = True
            print("glyco-guard run: live view: " + json.dumps(stats), flush=True)
        return stats

    def stats(self) -> dict:
        """Mode, messages forwarded, wake-ups, the view thread's CPU (ms, total and per message)."""
        cpu_ms = (self.cpu_s - self._cpu_ready) * 1e3 if self.cpu_s else 0.0
        src = self.source.stats()
        return {"rate_hz": self.rate_hz, "source": self.source.name,
                "bag_bytes_read": src.get("bag_bytes_read", 0),
                "forwarded": self.forwarded, "wakes": self.wakes,
                "readers_made": src.get("readers_made", 0), "readers_at_end": src.get("readers_at_end", 0),
                "log_time_raised": self.log_time_raised,
                "serving_cpu_ms": round(cpu_ms, 1),
                "serving_cpu_ms_per_message": round(cpu_ms / max(self.forwarded, 1), 4),
                **(self.pacer.stats() if self.pacer else {}), "errors": self.errors}

    # -- for the sources (in the view's thread) ---------------------------------------------------
    def started(self) -> None:
        """The source's core topics are advertised: the start-up (imports, schemas) is not the
        loop's cost, and the server may now accept clients."""
        self._cpu_ready = time.thread_time()
        self._ready.set()

    def absolute(self, topic: str) -> str:
        return topic if topic.startswith("/") else f"{self.namespace.rstrip('/')}/{topic}"

    def advertise(self, topic: str, msgtype: str, qos) -> None:
        """Advertise `topic`; the source reads it from now on (every message, with `qos`) or once a
        client wants it (sampled)."""
        import foxglove

        from audit_recorder.bag_writer import TYPESTORE

        msgdef, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
        channel = foxglove.Channel(
            topic, message_encoding="cdr", context=self._fx_context,
            schema=foxglove.Schema(name=msgtype, encoding="ros2msg", data=msgdef.encode()))
        self._channels[topic] = channel
        if self.rate_hz:
            self._specs[topic] = msgtype
        self.source.advertised(topic, msgtype, channel, qos)

    def take_demand(self) -> set:
        """Apply the clients' (un)subscriptions; the channel topics that nobody watched before
        this call and somebody watches now (they get the newest message at once)."""
        if not self._events:
            return set()
        before = {t for t, n in self._demand.items() if n}
        while self._events:
            topic, change = self._events.popleft()
            self._demand[topic] = max(0, self._demand.get(topic, 0) + change)
        return {t for t, n in self._demand.items() if n and t not in before}

    def wanted(self, topic: str) -> bool:
        return bool(self._demand.get(topic, 0) + self._demand.get(self.derived_of(topic), 0))

    def derived_of(self, topic: str) -> str:
        """The JSON channel made from `topic`, or '' if none."""
        prefix = self.namespace.rstrip("/") + "/"
        which = DERIVED_FROM.get(topic[len(prefix):]) if topic.startswith(prefix) else None
        return f"{DERIVED}/{which}" if which else ""

    def handler(self, topic: str, channel, msgtype: str):
        """on_message(data, info, only=None) for `topic`: log it on its channel and on the JSON
        channel made from it, each with a log time never below the last one sent on that channel
        (several writers share /diagnostics; a raise is counted in `log_time_raised`). Sampled,
        only on channels a client watches by our book (the bag's replays rely on it: see
        `BagSource.poll`); `only` (a replay) limits it to those channels."""
        derived_topic = self.derived_of(topic)
        which = derived_topic.rsplit("/", 1)[-1]
        derived = self._derived.get(which)
        status = which in ("filter", "adaptor")
        gated = bool(self.rate_hz)
        demand, last = self._demand, self._last_log

        def stamp(ch_topic: str, t: int) -> int:
            prev = last.get(ch_topic, 0)
            if t < prev:
                self.log_time_raised += 1
                t = prev
            last[ch_topic] = t
            return t

        def on_message(data: bytes, info: dict, only=None) -> None:
            t = info.get("received_timestamp") or time.time_ns()
            if (not gated or demand.get(topic)) and (only is None or topic in only):
                channel.log(data, log_time=stamp(topic, t))
                self.forwarded += 1
            if derived is None or (gated and not demand.get(derived_topic)) or \
                    (only is not None and derived_topic not in only):
                return
            if status:
                derived.log(status_json(*status_from_cdr(data)), log_time=stamp(derived_topic, t))
            elif self.limits:               # re-logged with q_glc, so a plot draws the line
                derived.log(self._limits_json, log_time=stamp(derived_topic, t))
        return on_message


class _Demand:
    """foxglove ServerListener: clients' (un)subscriptions, queued for the view's thread (the SDK
    calls from its own; rclpy endpoints are made and destroyed in ours)."""

    def __init__(self, events: deque) -> None:
        self._events = events

    def on_subscribe(self, client, channel) -> None:  # noqa: ARG002 - the SDK's signature
        self._events.append((channel.topic, +1))

    def on_unsubscribe(self, client, channel) -> None:  # noqa: ARG002
        self._events.append((channel.topic, -1))
