"""A minimal Foxglove WebSocket protocol client (websockets), for the live-view test and bench.

Why our own: it checks the wire protocol the way Foxglove speaks it — subprotocol negotiation,
`serverInfo`/`advertise` JSON, `subscribe`, binary MessageData frames (opcode 0x01, u32
subscription id, u64 log time, payload; little endian) — with nothing of the server's SDK.
"""
from __future__ import annotations

import asyncio
import json
import struct
import threading
import time

SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
MESSAGE_DATA = 0x01


class FoxgloveClient:
    """Connects in a background thread, subscribes to every advertised channel whose topic is in
    `topics` (None = all, including ones advertised later), and keeps every message received.

    Event-driven (it wakes only for a frame, a toggle of `watching` or `close()`): as a bench's
    stand-in for a viewer on another machine, its own CPU must be as small as it can be, and is
    reported (`cpu_s`: this thread's CPU; `toggles` carry it at each toggle)."""

    def __init__(self, url: str, topics=None, subprotocols=SUBPROTOCOLS, connect_timeout=30.0,
                 idle: bool = False):
        self.url, self.topics, self.subprotocols = url, topics, list(subprotocols)
        self.channels: dict[int, dict] = {}      # channel id -> advertised channel
        self.by_sub: dict[int, int] = {}         # subscription id -> channel id
        self.messages: list[tuple[str, int, bytes]] = []   # (topic, log_time ns, payload)
        self.server_info: dict | None = None
        self.subprotocol: str | None = None
        self.error: BaseException | None = None
        self.closed_by_server = False
        self._connect_timeout = connect_timeout
        self._watching = True
        # (time.monotonic() when sent, watching, this thread's CPU seconds then)
        self.toggles: list[tuple[float, bool, float]] = []
        self.cpu_s = 0.0
        self._subscribed = True
        self._next_sub = 1
        self._loop = None
        self._wake = None                         # asyncio.Event: a toggle or close()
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
        loop, wake = self._loop, self._wake
        if loop is not None and wake is not None:
            try:
                loop.call_soon_threadsafe(wake.set)
            except RuntimeError:          # the loop has ended
                pass

    def _run(self) -> None:
        if self._idle:    # a bench's stand-in for a viewer on another machine: only spare CPU
            import os
            os.sched_setscheduler(0, os.SCHED_IDLE, os.sched_param(0))   # this thread only
        try:
            asyncio.run(self._main())
        finally:
            self.cpu_s = time.thread_time()

    def wait_connected(self, timeout: float = 30.0) -> bool:
        return self._connected.wait(timeout)

    def of(self, topic: str) -> list[tuple[int, bytes]]:
        return [(t, p) for tp, t, p in list(self.messages) if tp == topic]

    def close(self) -> None:
        self._stop.set()
        self._poke()
        self._thread.join(10.0)

    async def _main(self) -> None:
        import websockets
        self._loop, self._wake = asyncio.get_running_loop(), asyncio.Event()
        deadline = time.monotonic() + self._connect_timeout
        while True:                      # the server may start after us: retry until the deadline
            try:
                ws = await websockets.connect(self.url, subprotocols=self.subprotocols,
                                              max_size=None, open_timeout=5)
                break
            except (OSError, asyncio.TimeoutError, websockets.InvalidHandshake) as exc:
                if time.monotonic() > deadline or self._stop.is_set():
                    self.error = exc
                    self._connected.set()
                    return
                await asyncio.sleep(0.2)
        self.subprotocol = ws.subprotocol
        self._connected.set()
        control = asyncio.create_task(self._control(ws))
        try:
            async for frame in ws:
                if isinstance(frame, bytes):
                    if frame[0] == MESSAGE_DATA:
                        sub_id, log_time = struct.unpack_from("<IQ", frame, 1)
                        ch = self.channels.get(self.by_sub.get(sub_id))
                        if ch is not None:
                            self.messages.append((ch["topic"], log_time, bytes(frame[13:])))
                    continue
                msg = json.loads(frame)
                if msg.get("op") == "serverInfo":
                    self.server_info = msg
                elif msg.get("op") == "advertise":
                    for ch in msg["channels"]:
                        self.channels[ch["id"]] = ch
                    if self._subscribed:
                        await self._subscribe(ws, msg["channels"])
            if not self._stop.is_set():
                self.closed_by_server = True  # the run ended and stopped its server
        except websockets.ConnectionClosedOK:
            self.closed_by_server = True
        except websockets.ConnectionClosed:
            if not self._stop.is_set():
                self.closed_by_server = True
        except Exception as exc:  # noqa: BLE001 - kept for the test to report
            self.error = exc
        finally:
            control.cancel()
            await ws.close()

    async def _control(self, ws) -> None:
        """Toggles and close(), without polling: wakes only when poked."""
        while True:
            if self._stop.is_set():
                await ws.close()
                return
            if self._watching != self._subscribed:
                await self._resubscribe(ws)
            await self._wake.wait()
            self._wake.clear()

    async def _subscribe(self, ws, channels: list[dict]) -> None:
        """Subscribe to each of `channels` whose topic is wanted."""
        subs = []
        for ch in channels:
            if self.topics is None or ch["topic"] in self.topics:
                self.by_sub[self._next_sub] = ch["id"]
                subs.append({"id": self._next_sub, "channelId": ch["id"]})
                self._next_sub += 1
        if subs:
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    async def _resubscribe(self, ws) -> None:
        """Drop every subscription, or subscribe again to every wanted channel (new ids)."""
        if self._subscribed:
            ids = list(self.by_sub)
            self.by_sub.clear()
            await ws.send(json.dumps({"op": "unsubscribe", "subscriptionIds": ids}))
        else:
            await self._subscribe(ws, list(self.channels.values()))
        self._subscribed = not self._subscribed
        self.toggles.append((time.monotonic(), self._subscribed, time.thread_time()))
