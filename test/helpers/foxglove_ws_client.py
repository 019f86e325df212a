"""A minimal Foxglove WebSocket protocol client (websockets), for the live-view test and bench.

Why our own: it checks the wire protocol the way Foxglove speaks it — subprotocol negotiation,
`serverInfo`/`advertise` JSON, `subscribe`, binary MessageData frames (opcode 0x01, u32
subscription id, u64 log time, payload; little endian) — with nothing of the server's SDK.

Why websockets' sans-I/O protocol over a blocking socket, not its asyncio client: as the bench's
stand-in for a viewer on another machine it shares this host's two cores with the loop, so its CPU
is charged to the view. The asyncio client cost ≈ 160 µs of CPU per frame here (event loop,
futures, the message queue); one thread that selects on the socket and feeds websockets' own frame
parser costs a fraction of that (bench/live_view_overhead.py reports the figure).
"""
from __future__ import annotations

import json
import os
import select
import socket
import struct
import threading
import time
from urllib.parse import urlparse

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01
_SUB_AND_TIME = struct.Struct("<IQ")


class FoxgloveClient:
    """Connects in a background thread, subscribes to every advertised channel whose topic is in
    `topics` (None = all, including ones advertised later), and keeps every message received.

    Event-driven (it wakes only for data, a toggle of `watching` or `close()`); its own CPU is
    reported (`cpu_s`: this thread's CPU; `toggles` carry it at each toggle)."""

    def __init__(self, url: str, topics=None, subprotocols=SUBPROTOCOLS, connect_timeout=30.0,
                 idle: bool = False):
        self.url, self.topics, self.subprotocols = url, topics, list(subprotocols)
        self.channels: dict[int, dict] = {}      # channel id -> advertised channel
        self.messages: list[tuple[str, int, bytes]] = []   # (topic, log_time ns, payload)
        self.server_info: dict | None = None
        self.subprotocol: str | None = None
        self.error: BaseException | None = None
        self.closed_by_server = False
        self.close_code: int | None = None        # the server's close frame (1005: it had no code)
        self.statuses: list[dict] = []            # status messages, each with how many messages
                                                  # had arrived before it ("after_messages")
        self._connect_timeout = connect_timeout
        self._watching = True
        # (time.monotonic() when sent, watching, this thread's CPU seconds then)
        self.toggles: list[tuple[float, bool, float]] = []
        self.cpu_s = 0.0
        self._subscribed = True
        self._next_sub = 1
        self._topic_of_sub: dict[int, str] = {}   # subscription id -> its channel's topic
        self._wake_r, self._wake_w = os.pipe()
        self._stop = threading.Event()
        self._connected = threading.Event()
        self._idle = idle
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    @property
    def watching(self) -> bool:
        return self._watching

    @watching.setter
    def watching(self, value: bool) -> None:
        """Set False/True: unsubscribe/resubscribe everything (from any thread)."""
        self._watching = bool(value)
        self._poke()

    def _poke(self) -> None:
        try:
            os.write(self._wake_w, b"x")
        except OSError:                   # closed: the thread has ended
            pass

    def wait_connected(self, timeout: float = 30.0) -> bool:
        return self._connected.wait(timeout)

    def of(self, topic: str) -> list[tuple[int, bytes]]:
        return [(t, p) for tp, t, p in list(self.messages) if tp == topic]

    def close(self) -> None:
        self._stop.set()
        self._poke()
        self._thread.join(10.0)

    # -- thread --------------------------------------------------------------------------------
    def _run(self) -> None:
        if self._idle:    # a bench's stand-in for a viewer on another machine: only spare CPU
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))   # this thread only
        sock = None
        try:
            sock, proto, events = self._connect()
            if sock is not None:
                self._serve(sock, proto, events)
        except (ConnectionResetError, BrokenPipeError):
            if not self._stop.is_set():   # the server's process ended without a close frame
                self.closed_by_server = True
        except Exception as exc:  # noqa: BLE001 - kept for the test to report
            self.error = exc
        finally:
            self.cpu_s = time.thread_time()
            self._connected.set()
            if sock is not None:
                sock.close()
            for fd in (self._wake_r, self._wake_w):
                os.close(fd)

    def _connect(self):
        """(socket, protocol, events after the handshake); retries until the deadline (the
        server may start after us)."""
        from websockets.client import ClientProtocol
        from websockets.typing import Subprotocol
        from websockets.uri import parse_uri

        parts = urlparse(self.url)
        deadline = time.monotonic() + self._connect_timeout
        while True:
            sock = None
            try:
                sock = socket.create_connection((parts.hostname, parts.port), timeout=5)
                proto = ClientProtocol(parse_uri(self.url), max_size=None,
                                       subprotocols=[Subprotocol(s) for s in self.subprotocols])
                proto.send_request(proto.connect())
                _flush(sock, proto)
                events = []
                while not events:
                    data = sock.recv(65536)
                    if not data:
                        raise ConnectionError("closed during the handshake")
                    proto.receive_data(data)
                    events = proto.events_received()
                if proto.handshake_exc is not None:
                    raise proto.handshake_exc
                sock.settimeout(None)
                self.subprotocol = proto.subprotocol
                self._connected.set()
                return sock, proto, events[1:]    # events[0] is the handshake's Response
            except Exception as exc:  # noqa: BLE001 - OSError, InvalidHandshake, ...: retried
                if sock is not None:
                    sock.close()
                if time.monotonic() > deadline or self._stop.is_set():
                    self.error = exc
                    return None, None, []
                time.sleep(0.2)

    def _serve(self, sock, proto, events) -> None:
        from websockets.frames import Opcode

        binary, text, close = Opcode.BINARY, Opcode.TEXT, Opcode.CLOSE
        unpack = _SUB_AND_TIME.unpack_from
        append = self.messages.append
        while True:
            for ev in events:
                if ev.opcode is binary:
                    data = ev.data
                    if data[0] == MESSAGE_DATA:
                        sub_id, log_time = unpack(data, 1)
                        topic = self._topic_of_sub.get(sub_id)
                        if topic is not None:
                            append((topic, log_time, bytes(data[13:])))
                elif ev.opcode is text:
                    self._on_text(sock, proto, json.loads(ev.data))
                elif ev.opcode is close:
                    if not self._stop.is_set():
                        self.closed_by_server = True
                        self.close_code = proto.close_rcvd.code if proto.close_rcvd else None
            _flush(sock, proto)               # pongs, the close handshake
            if proto.state.name == "CLOSED":
                return
            ready, _, _ = select.select([sock, self._wake_r], [], [])
            if self._wake_r in ready:
                os.read(self._wake_r, 4096)
                if self._stop.is_set():
                    proto.send_close()
                    _flush(sock, proto)
                    return
                if self._watching != self._subscribed:
                    self._resubscribe(sock, proto)
            events = []
            if sock in ready:
                data = sock.recv(1 << 20)
                if not data:
                    proto.receive_eof()
                    if not self._stop.is_set():
                        self.closed_by_server = True
                    return
                proto.receive_data(data)
                events = proto.events_received()

    def _on_text(self, sock, proto, msg: dict) -> None:
        if msg.get("op") == "serverInfo":
            self.server_info = msg
        elif msg.get("op") == "status":
            self.statuses.append(dict(msg, after_messages=len(self.messages)))
        elif msg.get("op") == "advertise":
            for ch in msg["channels"]:
                self.channels[ch["id"]] = ch
            if self._subscribed:
                self._subscribe(sock, proto, msg["channels"])

    def _subscribe(self, sock, proto, channels: list[dict]) -> None:
        """Subscribe to each of `channels` whose topic is wanted."""
        subs = []
        for ch in channels:
            if self.topics is None or ch["topic"] in self.topics:
                self._topic_of_sub[self._next_sub] = ch["topic"]
                subs.append({"id": self._next_sub, "channelId": ch["id"]})
                self._next_sub += 1
        if subs:
            proto.send_text(json.dumps({"op": "subscribe", "subscriptions": subs}).encode())
            _flush(sock, proto)

    def _resubscribe(self, sock, proto) -> None:
        """Drop every subscription, or subscribe again to every wanted channel (new ids)."""
        if self._subscribed:
            ids = list(self._topic_of_sub)
            self._topic_of_sub.clear()
            proto.send_text(json.dumps({"op": "unsubscribe", "subscriptionIds": ids}).encode())
            _flush(sock, proto)
        else:
            self._subscribe(sock, proto, list(self.channels.values()))
        self._subscribed = not self._subscribed
        self.toggles.append((time.monotonic(), self._subscribed, time.thread_time()))


def _flush(sock, proto) -> None:
    for chunk in proto.data_to_send():
        if chunk:
            sock.sendall(chunk)
        # an empty chunk is websockets' "half-close now" (after a close frame): the socket is
        # closed by the caller
