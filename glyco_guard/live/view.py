"""Live view: the graph's topics over the Foxglove WebSocket protocol (foxglove-sdk), read-only.

An operator opens Foxglove, "Open connection" → Foxglove WebSocket → ws://HOST:PORT, and imports
config/foxglove_layout.json. Every topic of the namespace plus /diagnostics and /parameter_events is
advertised with its ROS 2 schema (encoding `ros2msg`, text from the rosbags typestore, the same the
audit bag carries) and forwarded as the CDR bytes DDS delivered, so Foxglove decodes them itself.

Why its own process (`LiveView` starts `python -m glyco_guard.live.view`, on the caller's domain):
the host process (the `glyco-guard run` supervisor, or `serve`) ticks the lockstep loop; as a thread
of it (`LiveViewServer`, the first version) the view shares the supervisor's GIL on that critical
path (3 pairs of runs measured +23, +47, +65 ms per sample, but on a machine at load 14-20 whose
baseline was 6-8x its idle one, so the figure is not clean; the process removes the coupling by
construction).

Where it reads (`--live-source`, sampled mode). `bag` (the default wherever the audit recorder
runs on the same host, `auto`): the view follows the bag the recorder is writing
(audit_recorder/bag_tail.py: every message is its own flushed MCAP chunk, so it is in the page
cache once the recorder's `write()` returns) and never joins the DDS network: no participant, no
reader, so no writer of the loop sends it anything and no DDS thread of the view wakes per
message. What the operator sees is then exactly what is on record, ~1/rate later. `dds` (a host
without the recorder, or `--live-rate 0`): DDS readers as below. The view only reads the bag's
files; it cannot slow, block or alter the recorder.

On demand (sampled mode): a topic has a DDS reader only while a Foxglove client subscribes to its
channel (or to a JSON channel derived from it); every channel is advertised from the start. An
enabled view nobody watches therefore costs the loop nothing: no reader, so no DDS thread receives
the loop's messages and no writer of the loop sends to it. A client's subscription makes the reader
within one poll (1/rate); a latched topic then delivers its current value at once.

Paced by a CPU budget (sampled mode, `--live-cpu-budget PCT`, 1 % of one core; `PollPacer`): a
poll's cost grows with what it finds, so each gap is the CPU the view process spent over the
previous cycle divided by the budget, between 1/rate and 1 s. A real-time plant (a sample per 5
minutes) is polled at the full rate; a fast lockstep run at what fits (≈ 5-6 polls/s at 23-30 ms
per sample on the 2-core VM, where any CPU the view takes slows the CPU-bound loop about one for
one).

Sampled by default (`--live-rate HZ`, at most 10): best-effort readers (reliable on latched topics, see
`_qos`) keep only the newest message
(KEEP_LAST(1), durability copied from the publishers; never KEEP_ALL, so a stalled viewer can
never block a publisher of the loop) and nothing wakes per message: a fixed-rate poll takes the newest
message of each reader and forwards it, and the JSON channels below follow at that rate. The view's
Python work per second is then bounded by the poll, not the loop's rate: a lockstep run makes ~9
messages per sample at 30-90 samples/s, and forwarding all of them cost the loop +5.5...+11 ms per
sample on 2 cores (~0.45 ms of the view's CPU per message, competing with the nodes). Its DDS
threads still receive every message of the topics it reads (~8-10 ms of CPU per second at ~25
samples/s on the 2-core VM): that part follows the loop. Sampling is right for a viewer: an
operator reads plots at human rates, and at the plant's 5-minute samples
every message is forwarded anyway; the record is the audit bag, not the view. `/diagnostics` and
`/parameter_events` keep a short queue and are forwarded whole: several writers share them, at ~1
message per writer per second, and depth 1 would keep only the newest writer's. The process runs
at a lower CPU priority (`lower_priority`: SCHED_IDLE when sampled, nice +10 when every message):
the loop's nodes come first. `--live-rate 0` forwards every
message as it arrives (one `TakeLoop`, audit_recorder/take_loop.py: a reused wait set, every ready
reader drained per wake-up, deep KEEP_LAST readers), at the cost measured by
bench/live_view_overhead.py.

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
import math
import re
import struct
import threading
import time
from collections import deque

from glyco_guard.proc.graph_names import LIVE_VIEW_NODE
from glyco_ros import graph_topics

DEFAULT_PORT = 8765
END_STATUS_ID = "glyco_guard.live.end"    # the status message a client gets when the view closes
END_NOTICE = "glyco-guard: the live view is closing (the audit bag is the complete record)"
END_FLUSH_S = 0.3         # between that status and the server's stop (which drops unsent messages)
GLOBAL_TOPICS = ("/diagnostics", "/parameter_events")
DERIVED = "/glyco_guard/live"
# the JSON channel made from each source topic (relative to the namespace): a client watching the
# JSON channel needs the source's reader too
DERIVED_FROM = {"safety_filter/status": "filter", "margin_adaptor/status": "adaptor", "q_glc": "limits"}
DISCOVER_PERIOD_S = 5.0   # finds topics beyond CORE_TOPICS; each look costs ~1-4 ms on a loaded VM
DEFAULT_RATE_HZ = 10.0      # ~1 ms of the view's CPU per poll on the 2-core VM (SDK log, take, status)
DEFAULT_CPU_BUDGET_PCT = 1.0   # of one core, the view process's CPU in sampled mode (PollPacer)
MIN_RATE_HZ = 1.0         # the budget never slows the view below this (it does not go dark)
NICE = 10                 # the view's CPU priority below the graph's (a viewer can wait, the loop not)
EVERY_MESSAGE_DEPTH = 1000
SHARED_DEPTH = 10         # /diagnostics, /parameter_events in sampled mode: several writers, low rate
# subscribed before the graph starts (a lockstep run can be over in less than one discovery
# period); anything else in the namespace is picked up by discovery
CORE_TOPICS = {**graph_topics.NAMESPACED,      # the graph's one table (types declared, not discovered)
               **{t: ty for t, ty in graph_topics.GLOBAL.items() if t != "/clock"}}


def limits_from_config(cfg: dict) -> dict:
    """The operator's reference lines: every filter constraint's bound, and the P_G0 target."""
    out = {}
    sf = cfg.get("safety_filter", {})
    for name in sf.get("constraints", []) or []:
        c = sf.get(name, {})
        if "bound" in c:
            out[f"{c.get('signal', name)}_{'max' if c.get('sense', 'upper') == 'upper' else 'min'}"] = \
                float(c["bound"])
    p = cfg.get("controller", {}).get("p_g0_opt", cfg.get("margin_adaptor", {}).get("cost", {})
                                      .get("p_g0_opt"))
    if p is not None:
        out["p_g0_target"] = float(p)
    return out


_U32 = struct.Struct("<I")
_FLOAT_START = frozenset("0123456789+-.")
_FLOAT_WORDS = frozenset(("nan", "inf", "infinity"))


def _number(v: str):
    """A status value as JSON: numbers, booleans, null and JSON lists/maps parsed, else the text.
    float() is tried only on what can be a number (a failed float() costs an exception)."""
    c = v[:1]
    if c in _FLOAT_START or c.isspace() or not c.isascii() or \
            v.lower().lstrip("+-") in _FLOAT_WORDS:
        try:
            return float(v)
        except ValueError:
            pass
    if v in ("True", "False", "None"):
        return {"True": True, "False": False, "None": None}[v]
    if v[:1] in ("[", "{"):
        try:
            return json.loads(v)
        except ValueError:
            pass
    return v


_JSON_NUMBER = re.compile(r"-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?")
_JSON_LITERALS = {"True": "true", "False": "false", "None": "null"}
_JSON_KEYS: dict[str, str] = {}     # key -> its JSON text (status keys repeat every sample)


def _no_constants(name: str):
    raise ValueError(f"{name} is not JSON")


_STRICT_JSON = json.JSONDecoder(parse_constant=_no_constants)   # made once: json.loads(**kw) makes one per call


def _json_value(v: str) -> str:
    """A status value as strict JSON text (what a browser's JSON.parse reads): the text itself
    where it already is a finite JSON number, list or map; true/false/null for Python's words;
    other numbers float() reads ('.5', '+3') as their repr; anything else, non-finite numbers
    included, as a JSON string (the text is kept, a plot skips it)."""
    if _JSON_NUMBER.fullmatch(v):
        if (len(v) < 20 and "e" not in v and "E" not in v) or math.isfinite(float(v)):
            return v
        return json.dumps(v)
    literal = _JSON_LITERALS.get(v)
    if literal is not None:
        return literal
    if v[:1] in ("[", "{"):
        try:
            _STRICT_JSON.decode(v)
            return v
        except ValueError:
            return json.dumps(v)
    x = _number(v)
    if isinstance(x, float) and math.isfinite(x):
        return repr(x)
    return json.dumps(v)


def status_json(message: str, pairs: list[tuple[str, str]]) -> bytes:
    """The JSON channel's message for one status record: every value as `_json_value` makes it,
    then "message"; always strict JSON (json.dumps of the parsed values let NaN through, which a
    browser's JSON.parse rejects)."""
    keys = _JSON_KEYS
    if len(keys) > 4096:              # a foreign publisher's ever-new keys: never unbounded
        keys.clear()
    texts = {k: _json_value(v) for k, v in pairs}
    texts.pop("message", None)        # the record's own message, last, wins over a value so named
    texts["message"] = json.dumps(message)
    parts = []
    for k, t in texts.items():
        kt = keys.get(k)
        if kt is None:
            kt = keys[k] = json.dumps(k)
        parts.append(kt + ":" + t)
    return ("{" + ",".join(parts) + "}").encode()


def status_from_cdr(data: bytes) -> tuple[str, list[tuple[str, str]]]:
    """(message, [(key, value)]) of a CDR diagnostic_msgs/DiagnosticStatus (little endian).

    Why by hand: rclpy's deserialize_message builds ~30 KeyValue objects per status (~0.3 ms on
    this loaded VM); this reads the strings straight from the buffer. Layout: 4-byte encapsulation
    header; byte level; strings name, message, hardware_id; sequence<KeyValue{string key, value}>;
    a string is a uint32 length (with the NUL) aligned to 4 from the body's start."""
    if data[1] != 1:
        raise ValueError("not little-endian CDR")
    data = bytes(data)
    unpack = _U32.unpack_from

    def strings(pos: int, count: int) -> tuple[list[str], int]:
        out = []
        for _ in range(count):
            pos += -(pos - 4) % 4       # aligned from the body's start (after the 4-byte header)
            (n,) = unpack(data, pos)
            out.append(data[pos + 4:pos + 3 + n].decode())
            pos += 4 + n
        return out, pos
    head, pos = strings(5, 3)           # name, message, hardware_id (after the level byte)
    pos += -(pos - 4) % 4
    (count,) = unpack(data, pos)
    pairs, _ = strings(pos + 4, 2 * count)
    return head[1], list(zip(pairs[::2], pairs[1::2]))


class PollPacer:
    """When the sampled view polls next: at most `rate_hz`, and spaced so that the view's CPU
    (`cpu()`, the view process's: the poll itself and the SDK's sends it causes) stays within
    `budget_pct` of one core, but never slower than `min_rate_hz`.

    Why a CPU budget, not only a rate: a poll's cost grows with what it finds (the bag bytes
    since the last poll, the messages and clients it forwards to), so a fixed rate costs a fast
    lockstep loop more than a real-time plant, where a poll finds one sample per 5 minutes. On
    the 2-core VM any CPU the view takes slows a CPU-bound loop about one for one (measured), so
    the budget is what bounds the view's cost per sample. Each gap is the CPU spent over the
    previous cycle divided by the budget; `over_budget` counts the polls whose cost the floor
    rate could not fit (reported: the view then costs more than its budget)."""

    def __init__(self, rate_hz: float, budget_pct: float | None = DEFAULT_CPU_BUDGET_PCT,
                 min_rate_hz: float = MIN_RATE_HZ, clock=time.monotonic, cpu=time.process_time):
        self.period = 1.0 / rate_hz
        self.max_period = max(self.period, 1.0 / min_rate_hz)
        self.budget = (budget_pct or 0.0) / 100.0
        self._clock, self._cpu = clock, cpu
        self.restart()

    def restart(self) -> None:
        """Count from now (the view's start-up, imports and channels, is not its polling)."""
        self._start = self._next = self._clock()
        self._cpu_start = self._cpu_last = self._cpu()
        self.polls = self.over_budget = 0

    def wait_s(self) -> float:
        return max(0.0, self._next - self._clock())

    def polled(self, began: float) -> None:
        """After a poll that began at `began` (clock()): when the next one is due."""
        now, cpu = self._clock(), self._cpu()
        spent, self._cpu_last = cpu - self._cpu_last, cpu
        self.polls += 1
        gap = self.period
        if self.budget:
            need = spent / self.budget
            if need > self.max_period:
                self.over_budget += 1
            gap = min(max(gap, need), self.max_period)
        self._next = max(began + gap, now)   # never a burst of polls to catch up after a stall

    def stats(self) -> dict:
        wall = max(self._clock() - self._start, 1e-9)
        return {"cpu_budget_pct": self.budget * 100.0, "polls": self.polls,
                "mean_poll_hz": round(self.polls / wall, 2), "over_budget_polls": self.over_budget,
                "cpu_pct": round(100.0 * (self._cpu() - self._cpu_start) / wall, 2)}


class LiveViewServer:
    """Foxglove WebSocket server fed from raw subscriptions of `context`, in a daemon thread
    (run inside the live-view process; usable in any process that can spare the GIL).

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
        self.bag_tail = None
        if bag_root is not None:          # read what the recorder wrote: no DDS reader at all
            from pathlib import Path

            from audit_recorder.bag_tail import BagTail
            self.bag_tail = BagTail(Path(bag_root))
        self._pending: dict = {}          # bag: topic -> deque of (data, log_time) never forwarded
        self._recent: dict = {}           # bag: topic -> deque of its newest (data, log_time)
        self._bag_handlers: dict = {}     # bag: topic -> on_message
        self._last_log: dict = {}         # channel topic -> the log time last sent on it
        self.log_time_raised = 0          # messages whose log time was raised to the channel's last
        self._bag_depths = {t: SHARED_DEPTH for t in GLOBAL_TOPICS}   # several writers share them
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
        self._readers: dict = {}          # topic -> (subscription, on_message), for the sampled poll
        self._specs: dict = {}            # topic -> msgtype: advertised, read on demand
        self._demand: dict = {}           # channel topic -> clients subscribed to it
        self._events: deque = deque()     # (topic, +1 | -1) from the SDK's thread to ours
        self._unmet = False               # a wanted topic had no publisher yet: look again
        self.readers_made = 0
        self._fx_context = foxglove.Context()
        self._server = None
        self.host = host
        self._context = context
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
        self._thread = threading.Thread(target=self._run, name="glyco_guard_live_view", daemon=True)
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
        return {"rate_hz": self.rate_hz, "source": "bag" if self.bag_tail else "dds",
                "bag_bytes_read": self.bag_tail.bytes_read if self.bag_tail else 0,
                "forwarded": self.forwarded, "wakes": self.wakes,
                "readers_made": self.readers_made, "readers_at_end": len(self._readers),
                "log_time_raised": self.log_time_raised,
                "serving_cpu_ms": round(cpu_ms, 1),
                "serving_cpu_ms_per_message": round(cpu_ms / max(self.forwarded, 1), 4),
                **(self.pacer.stats() if self.pacer else {}), "errors": self.errors}

    # -- thread --------------------------------------------------------------------------------
    def _run(self) -> None:
        if self.bag_tail is not None:
            self._run_bag()
            return
        from rclpy.node import Node

        from audit_recorder.take_loop import TakeLoop, TakeLoopGroup

        try:
            self._node = Node(LIVE_VIEW_NODE, namespace=self.namespace,
                              context=self._context, start_parameter_services=False)
            self._group = TakeLoopGroup()
            self._loop = TakeLoop(self._context)
        except Exception as exc:  # noqa: BLE001 - reported, the run goes on without a view
            self.errors.append(f"live view: cannot create its node: {exc}")
            self._ready.set()
            return
        try:
            from rclpy.qos import QoSProfile, ReliabilityPolicy
            # reliable + volatile matches every reliable publisher, latched or not; we are there
            # before the first message, so nothing latched is missed
            for rel, msgtype in self.core_topics.items():
                topic = rel if rel.startswith("/") else f"{self.namespace.rstrip('/')}/{rel}"
                self._subscribe(topic, msgtype, self._qos(
                    topic, QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE)))
        except Exception as exc:  # noqa: BLE001 - reported; discovery may still find them
            self.errors.append(f"live view: {exc}")
        self._cpu_ready = time.thread_time()    # start-up (imports, schemas) is not the loop's cost
        self._ready.set()
        next_discover = 0.0
        pacer = self.pacer
        if pacer is not None:
            pacer.restart()
        try:
            while not self._stop.is_set() and self._context.ok():
                now = time.monotonic()
                if now >= next_discover:
                    self._discover()
                    next_discover = now + DISCOVER_PERIOD_S
                if pacer is not None:
                    self._stop.wait(min(pacer.wait_s(), max(0.0, next_discover - now)))
                    if not pacer.wait_s():
                        began = time.monotonic()
                        self._apply_demand()
                        self._poll()
                        pacer.polled(began)
                    continue
                n = self._loop.spin_once(min(0.2, max(0.0, next_discover - time.monotonic())))
                if n:
                    self.wakes += 1
                    if self.coalesce_s:
                        time.sleep(self.coalesce_s)   # let the rest of the sample's burst arrive
            if self._context.ok():          # stopping: what arrived since the last poll, once
                if pacer is not None:
                    self._apply_demand()
                    self._poll()
                else:
                    self._loop.spin_once(0.0)
        except Exception as exc:  # noqa: BLE001 - context shut down under us, or a bug: say so
            if self._context.ok():
                self.errors.append(f"live view stopped: {type(exc).__name__}: {exc}")
        finally:
            self.cpu_s = time.thread_time()      # this thread's CPU since it started
            try:
                self._node.destroy_node()
            except Exception:  # noqa: BLE001 - context already gone
                pass

    def _run_bag(self) -> None:
        """Bag source: the newest recorded message per watched topic at each poll, no ROS node."""
        try:
            for rel, msgtype in self.core_topics.items():
                self._subscribe(self._absolute(rel), msgtype, None)
        except Exception as exc:  # noqa: BLE001 - reported; the bag may still show them
            self.errors.append(f"live view: {exc}")
        self._cpu_ready = time.thread_time()
        self._ready.set()
        pacer = self.pacer
        pacer.restart()
        try:
            while not self._stop.wait(pacer.wait_s()):
                began = time.monotonic()
                self._poll_bag()
                pacer.polled(began)
            self._poll_bag()              # stopping: what the recorder wrote since the last poll
        except Exception as exc:  # noqa: BLE001 - a bug or an unreadable file: say so
            self.errors.append(f"live view stopped: {type(exc).__name__}: {exc}")
        finally:
            self.cpu_s = time.thread_time()
            self.bag_tail.close()

    def _absolute(self, topic: str) -> str:
        return topic if topic.startswith("/") else f"{self.namespace.rstrip('/')}/{topic}"

    def _poll_bag(self) -> None:
        """Read what the recorder appended (only while someone watches: unwatched, the view reads
        nothing and the backlog is read at the first poll after a client subscribes), forward
        each watched topic's messages not forwarded before (its newest `_bag_depths`), and hand a
        channel nobody watched until now the topic's newest at once (as a latched topic would).

        Each message goes out at most once per channel: a channel is only ever logged while our
        book (`_demand`) says a client watches it, so a channel newly watched has sent nothing
        since nobody watched it, and the replay goes to that channel only."""
        self.wakes += 1
        joined = self._take_demand()
        wanted = {t for t in self._channels if self._wanted(t)}
        if not wanted:
            return
        prefix = self.namespace.rstrip("/") + "/"
        for topic, messages in self.bag_tail.read_newest(self._bag_depths).items():
            if topic not in self._channels:
                if not (topic.startswith(prefix) or topic in GLOBAL_TOPICS):
                    continue
                try:
                    self._subscribe(topic, messages[-1].msgtype, None)
                except Exception as exc:  # noqa: BLE001 - not a Jazzy type: not shown, say so once
                    self.errors.append(f"live view: {topic}: {exc}")
                    self._channels[topic] = None
                    continue
                if self._wanted(topic):
                    wanted.add(topic)
            if self._channels[topic] is None:
                continue
            depth = self._bag_depths.get(topic, 1)
            pending = self._pending.get(topic)
            if pending is None:
                pending = self._pending[topic] = deque(maxlen=depth)
                self._recent[topic] = deque(maxlen=depth)
            got = [(m.data, m.log_time) for m in messages]
            pending.extend(got)
            self._recent[topic].extend(got)
        for topic in sorted(wanted):
            on_message = self._bag_handlers.get(topic)
            if on_message is None:
                on_message = self._bag_handlers[topic] = self._handler(
                    topic, self._channels[topic], self._specs.get(topic, ""))
            pending = self._pending.get(topic)
            if pending:
                for data, t in pending:
                    on_message(data, {"received_timestamp": t})
                pending.clear()
                continue
            only = joined & {topic, self._derived_of(topic)}
            if only:
                for data, t in self._recent.get(topic, ()):
                    on_message(data, {"received_timestamp": t}, only)

    def _take_demand(self) -> set:
        """Apply the clients' (un)subscriptions; the channel topics that nobody watched before
        this call and somebody watches now (they get the newest message at once)."""
        if not self._events:
            return set()
        before = {t for t, n in self._demand.items() if n}
        while self._events:
            topic, change = self._events.popleft()
            self._demand[topic] = max(0, self._demand.get(topic, 0) + change)
        return {t for t, n in self._demand.items() if n and t not in before}

    def _wanted(self, topic: str) -> bool:
        return bool(self._demand.get(topic, 0) + self._demand.get(self._derived_of(topic), 0))

    def _discover(self) -> None:
        from audit_recorder.bag_writer import TYPESTORE
        from audit_recorder.qos_map import subscription_qos

        node = self._node
        prefix = self.namespace.rstrip("/") + "/"
        for topic, types in node.get_topic_names_and_types():
            if topic in self._channels or not (topic.startswith(prefix) or topic in GLOBAL_TOPICS):
                continue
            if len(types) != 1 or types[0] not in TYPESTORE.fielddefs:
                continue
            publishers = [p for p in node.get_publishers_info_by_topic(topic)
                          if p.node_name != node.get_name()]
            if not publishers:
                continue          # only subscribers so far: wait to see what QoS is offered
            self._subscribe(topic, types[0],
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
        if not self.rate_hz:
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
        self.wakes += 1
        for sub, on_message in self._readers.values():
            for _ in range(SHARED_DEPTH):
                msg_info = sub.handle.take_message(sub.msg_type, True)
                if msg_info is None:
                    break
                on_message(*msg_info)

    def _subscribe(self, topic: str, msgtype: str, qos) -> None:
        """Advertise `topic`; every-message mode reads it from now on with `qos`, the sampled mode
        once a client wants it (`_apply_demand`, QoS as the publishers offer it then)."""
        import foxglove

        from audit_recorder.bag_writer import TYPESTORE

        msgdef, _ = TYPESTORE.generate_msgdef(msgtype, ros_version=2)
        channel = foxglove.Channel(
            topic, message_encoding="cdr", context=self._fx_context,
            schema=foxglove.Schema(name=msgtype, encoding="ros2msg", data=msgdef.encode()))
        self._channels[topic] = channel
        if self.bag_tail is not None:     # read from the bag, never from DDS
            self._specs[topic] = msgtype
            return
        if self.rate_hz:                  # sampled: a reader once a client wants the channel
            self._specs[topic] = msgtype
            self._unmet = True            # a client may want it already (a JSON channel made from it)
            self._apply_demand()
            return
        self._loop.add(self._reader(topic, msgtype, qos), self._handler(topic, channel, msgtype))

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
        if not self._events and not self._unmet:
            return
        self._take_demand()
        self._unmet = False
        for topic, msgtype in self._specs.items():
            wanted = self._wanted(topic)
            if wanted and topic not in self._readers:
                now = self._qos_now(topic)
                if now is None:           # no publisher yet: asked again at the next poll
                    self._unmet = True
                    continue
                self._readers[topic] = (self._reader(topic, msgtype, now),
                                        self._handler(topic, self._channels[topic], msgtype))
            elif not wanted and topic in self._readers:
                self._node.destroy_subscription(self._readers.pop(topic)[0])

    def _derived_of(self, topic: str) -> str:
        """The JSON channel made from `topic`, or '' if none."""
        prefix = self.namespace.rstrip("/") + "/"
        which = DERIVED_FROM.get(topic[len(prefix):]) if topic.startswith(prefix) else None
        return f"{DERIVED}/{which}" if which else ""

    def _handler(self, topic: str, channel, msgtype: str):
        """on_message(data, info, only=None) for `topic`: log it on its channel and on the JSON
        channel made from it, each with a log time never below the last one sent on that channel
        (several writers share /diagnostics; a raise is counted in `log_time_raised`). Sampled,
        only on channels a client watches by our book (the bag's replays rely on it: see
        `_poll_bag`); `only` (a replay) limits it to those channels."""
        derived_topic = self._derived_of(topic)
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


# ---------------------------------------------------------------------------------- process
class LiveView:
    """The live view as a child process on `context`'s ROS domain; same interface as the server.

    Returns once the child's channels are advertised and its port is bound (or raises RuntimeError with the
    child's reason: port taken, no foxglove-sdk). `env` = the environment the graph's nodes get
    (discovery settings!), default `ros_env(domain)`. `close()` stops it (SIGINT, then harder) and
    returns the child's stats (messages forwarded, its CPU)."""

    def __init__(self, domain: int, namespace: str, port: int = DEFAULT_PORT,
                 host: str = "127.0.0.1", limits: dict | None = None,
                 rate_hz: float = DEFAULT_RATE_HZ, env: dict | None = None, log_path=None,
                 start_timeout_s: float = 60.0, bag_root=None,
                 cpu_budget_pct: float = DEFAULT_CPU_BUDGET_PCT, u_desired_type: str | None = None):
        import sys
        import tempfile
        from pathlib import Path

        from glyco_guard.proc.supervision import Child, ros_env

        self.namespace, self.host = "/" + namespace.strip("/"), host
        self.source = "dds" if bag_root is None else "bag"
        env = dict(ros_env(domain) if env is None else env, ROS_DOMAIN_ID=str(domain))
        if log_path is None:
            log_path = Path(tempfile.mkdtemp(prefix="glyco_guard_live_")) / "live_view.log"
        Path(log_path).parent.mkdir(parents=True, exist_ok=True)
        self.log_path = Path(log_path)
        argv = [sys.executable, "-m", "glyco_guard.live.view", "--namespace", self.namespace,
                "--port", str(port), "--host", host, "--rate", str(rate_hz),
                "--limits", json.dumps(limits or {}), "--cpu-budget", str(cpu_budget_pct)]
        if bag_root is not None:
            argv += ["--bag-root", str(bag_root)]
        if u_desired_type:
            argv += ["--u-desired-type", u_desired_type]
        self._notice_path = self.log_path.with_name(self.log_path.stem + ".end")
        self._notice_path.unlink(missing_ok=True)
        argv += ["--end-notice", str(self._notice_path)]
        self._child = Child(argv, env=env, log_path=log_path)
        deadline = time.monotonic() + start_timeout_s
        ready = None
        while ready is None:
            text = self.log_path.read_text(errors="replace")
            ready = next((json.loads(line[6:]) for line in text.splitlines()
                          if line.startswith("READY ")), None)
            if ready is None and (self._child.poll() is not None or time.monotonic() > deadline):
                self._child.stop(timeout=5.0)
                why = [ln for ln in text.splitlines() if ln.startswith("ERROR ")]
                raise RuntimeError(why[-1][6:] if why else f"live view did not start (log: "
                                   f"{self.log_path}): {text[-500:]}")
            time.sleep(0.05)
        self.port, self._topics = int(ready["port"]), list(ready["topics"])
        self.report, self.prog = False, "glyco-guard run"
        self._stats = None

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    @property
    def topics(self) -> list[str]:
        return sorted(self._topics)

    def close(self, notice: str | None = None) -> dict:
        """Stop the view; its clients get `notice` (default: that the run has ended) as a
        status message, then the server's close."""
        if self._stats is None:
            self._notice_path.write_text(notice or f"{self.prog}: the run has ended; the live "
                                         f"view is closing (the audit bag is the complete record)")
            result = self._child.stop(timeout=5.0)
            lines = [ln for ln in self.log_path.read_text(errors="replace").splitlines()
                     if ln.startswith("STATS ")]
            self._stats = json.loads(lines[-1][6:]) if lines else {"exit": result.returncode}
            self._stats["peak_rss_mb"] = None if result.peak_rss_kib is None else \
                round(result.peak_rss_kib / 1024, 1)
            if self.report:
                print(f"{self.prog}: live view: " + json.dumps(self._stats), flush=True)
        return self._stats


def lower_priority(sampled: bool) -> str:
    """The view below the graph on the CPU; threads made afterwards inherit it. Sampled: SCHED_IDLE
    (Linux; no privilege needed): the view runs only on CPU no node wants and never preempts one
    on a wake-up, which nice +10 still does; a starved poll just forwards a newer message. Every
    message: nice +10 only, since it promises every message and must keep up under load."""
    import os
    if sampled and hasattr(os, "SCHED_IDLE"):
        try:
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))
            return "SCHED_IDLE"
        except OSError:
            pass
    os.nice(NICE)
    return f"nice +{NICE}"


def main(argv=None) -> int:
    """The live-view process: serve until SIGINT/SIGTERM, print READY/STATS/ERROR lines."""
    import argparse
    import signal

    parser = argparse.ArgumentParser(prog="python -m glyco_guard.live.view")
    parser.add_argument("--namespace", default="/perfusion")
    parser.add_argument("--port", type=int, default=DEFAULT_PORT)
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--rate", type=float, default=DEFAULT_RATE_HZ)
    parser.add_argument("--limits", default="{}")
    parser.add_argument("--cpu-budget", type=float, default=DEFAULT_CPU_BUDGET_PCT,
                        help="sampled mode: the view's CPU, %% of one core (0 = none)")
    parser.add_argument("--bag-root", default=None,
                        help="read the recorder's bags under this folder instead of DDS")
    parser.add_argument("--u-desired-type", default=None, help="the run's u_desired type")
    parser.add_argument("--end-notice", default=None, metavar="FILE",
                        help="at SIGINT/SIGTERM: the status text for the clients, read from FILE")
    args = parser.parse_args(argv)
    priority = lower_priority(sampled=args.rate > 0)  # before any thread exists (DDS, the SDK)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    ctx = None
    if args.bag_root is None:             # the bag source needs no ROS participant at all
        import rclpy
        from rclpy.context import Context
        from rclpy.signals import SignalHandlerOptions
        ctx = Context()
        rclpy.init(context=ctx, signal_handler_options=SignalHandlerOptions.NO)

    def shutdown() -> None:
        if ctx is not None:
            import rclpy
            rclpy.try_shutdown(context=ctx)

    try:
        server = LiveViewServer(ctx, args.namespace, port=args.port, host=args.host,
                                limits=json.loads(args.limits), rate_hz=args.rate,
                                bag_root=args.bag_root, cpu_budget_pct=args.cpu_budget,
                                u_desired_type=args.u_desired_type)
    except Exception as exc:  # noqa: BLE001 - foxglove raises its own error types
        print(f"ERROR cannot serve on {args.host}:{args.port}: {exc}", flush=True)
        shutdown()
        return 2
    cpu_ready = time.process_time()
    print("READY " + json.dumps({"port": server.port, "topics": server.topics}), flush=True)
    while not stop.wait(0.5):
        pass
    notice = None
    if args.end_notice:
        try:
            from pathlib import Path
            notice = Path(args.end_notice).read_text().strip() or None
        except OSError:               # stopped by someone else than LiveView.close: the default
            pass
    stats = server.close(notice)
    # the whole process: Python, the SDK's server threads, DDS threads
    stats["process_serving_cpu_ms"] = round((time.process_time() - cpu_ready) * 1e3, 1)
    stats["priority"] = priority
    stats["process_serving_cpu_ms_per_message"] = round(
        stats["process_serving_cpu_ms"] / max(stats["forwarded"], 1), 4)
    print("STATS " + json.dumps(stats), flush=True)
    shutdown()
    return 0


# ---------------------------------------------------------------------------------- command line
def add_arguments(parser) -> None:
    """`--live [PORT]`, `--live-host`, `--live-rate`, `--live-source` for `run` and `serve`."""
    parser.add_argument("--live", type=int, nargs="?", const=DEFAULT_PORT, default=None,
                        metavar="PORT", help=f"serve a Foxglove live view on ws://HOST:PORT "
                                             f"(default port {DEFAULT_PORT}; 0 = any free port)")
    parser.add_argument("--live-host", default="127.0.0.1", metavar="HOST",
                        help="interface the live view binds (default loopback; 0.0.0.0 = all, "
                             "see docs/deployment.md)")
    parser.add_argument("--live-rate", type=_rate, default=DEFAULT_RATE_HZ, metavar="HZ",
                        help=f"live view: forward the newest message of each topic HZ times a "
                             f"second (default {DEFAULT_RATE_HZ:g}); 0 = every message (costs the "
                             f"loop CPU per message; the audit bag has every message either way)")
    parser.add_argument("--live-cpu-budget", type=_budget, default=DEFAULT_CPU_BUDGET_PCT,
                        metavar="PCT", help=f"live view, sampled: the view process's CPU, %% of "
                        f"one core (default {DEFAULT_CPU_BUDGET_PCT:g}): polls are spaced to fit "
                        f"it, never below {MIN_RATE_HZ:g} Hz; 0 = no budget")
    parser.add_argument("--live-source", choices=("auto", "bag", "dds"), default="auto",
                        help="live view, sampled: read what the audit recorder on this host "
                             "writes (bag: no DDS reader, costs the loop nothing) or subscribe "
                             "over DDS (dds); auto = bag when this host records, else dds")


def _rate(text: str) -> float:
    value = float(text)
    if not value >= 0:
        import argparse
        raise argparse.ArgumentTypeError(f"{text}: must be >= 0 (0 = every message)")
    return value


def _budget(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 100:
        import argparse
        raise argparse.ArgumentTypeError(f"{text}: a share of one core in %, 0..100 (0 = no budget)")
    return value


def source_for(args, records_here: bool) -> str:
    """'bag' or 'dds' from `--live-source` (auto: the bag when this host records and the view is
    sampled); a choice that cannot work is an error naming why."""
    source = getattr(args, "live_source", "auto")
    if source == "auto":
        return "bag" if records_here and args.live_rate else "dds"
    if source == "bag" and not records_here:
        raise SystemExit("--live-source bag: the audit recorder does not run on this host "
                         "(drop --no-record, add audit_recorder to --nodes, or use dds)")
    if source == "bag" and not args.live_rate:
        raise SystemExit("--live-source bag: --live-rate 0 (every message) reads over DDS")
    return source


def start_for_run(args, domain: int, namespace: str, cfg: dict, out, env: dict | None = None,
                  records_here: bool = False, prog: str = "glyco-guard run"):
    """Start the view if `--live` was given; print where to connect. A view that cannot start
    (port taken) stops the run before any node starts: the operator asked for it."""
    if getattr(args, "live", None) is None:
        return None
    from pathlib import Path
    source = source_for(args, records_here)
    try:
        view = LiveView(domain, namespace, port=args.live, host=args.live_host,
                        limits=limits_from_config(cfg), rate_hz=args.live_rate, env=env,
                        log_path=Path(out) / "logs" / "live_view.log",
                        bag_root=Path(out) if source == "bag" else None,
                        cpu_budget_pct=getattr(args, "live_cpu_budget", DEFAULT_CPU_BUDGET_PCT),
                        u_desired_type=getattr(args, "controller_type", None)
                        or cfg.get("safety_filter", {}).get("u_desired_type"))
    except RuntimeError as exc:
        raise SystemExit(f"{prog}: --live: {exc}") from exc
    view.report, view.prog = True, prog
    budget = getattr(args, "live_cpu_budget", DEFAULT_CPU_BUDGET_PCT)
    rate = (f"newest message per topic at <= {args.live_rate:g} Hz"
            + (f" within {budget:g} % of a core" if budget else "")) if args.live_rate else \
        "every message"
    what = "read from the audit bag" if source == "bag" else "over DDS"
    print(f"{prog}: live view on {view.url}, {rate}, {what} (Foxglove: Open connection -> "
          f"Foxglove WebSocket; layout config/foxglove_layout.json)", flush=True)
    return view


if __name__ == "__main__":
    import sys
    sys.exit(main())
