"""Who is calling this service? The client GUID of the request being handled, and its node name.

Why: θ of the safety filter may be set only by the margin adaptor, but rclpy's parameter callbacks
get no caller identity. The executor does take every request with its rmw_service_info_t header, so:

    executor = CallerAwareExecutor(context=ctx)     # spin_node uses it for every glyco_guard node
    ...
    caller = current_caller()                       # inside a service callback, e.g. the node's own
                                                    # ~/set_parameters -> on-set callback chain
    resolver.node_name(caller)                      # '/perfusion/margin_adaptor' or '<unknown>'

Pinned to rclpy 7.1.6 (ros-rclpy wheel; its egg-info says 7.1.5) / rmw_fastrtps_cpp, all measured:
* `Executor._take_service(srv)` takes `(request, header)` and returns an `async def _execute()` that
  calls the callback and sends the response. `CallerAwareExecutor` re-implements exactly that method
  and sets `current_caller()` only while the callback's own code runs (a sync callback: the call; an
  async one: each step between awaits), so it is right single-threaded and per worker thread.
  test_caller_identity.py fails if the source of that method changes.
* The pybind `rmw_request_id_t` exposes only `sequence_number`, not `writer_guid`. The 16 GUID bytes
  are read from the C struct behind the pybind object (ctypes), cross-checked on every request
  against the fields the binding does expose (both timestamps, sequence number, member offset); any
  mismatch gives `gid=None`, which resolves to '<unknown>' (fail closed).
* Fast DDS puts the client's **response reader** GUID there (related_sample_identity), not its
  request writer GUID: it is the subscription endpoint on `rr/<service>Reply` (no_mangle=True) in the
  graph. The resolver also looks at the publishers of `rq/<service>Request` for other RMWs.
A GUID is not authentication: any process on the domain can name its node '/perfusion/margin_adaptor',
and with Fast DDS the GUID in the header is the related_sample_identity the *sender* writes, so a raw
DDS writer can claim another client's reader GUID. Only SROS2 (DDS Security access control on
`rq/<node>/set_parameters*Request`) authenticates the setter; this is attribution and accident-proofing.
"""
from __future__ import annotations

import contextvars
import ctypes
import hashlib
import inspect
import time
from dataclasses import dataclass

from rclpy.exceptions import InvalidHandle
from rclpy.executors import Executor, SingleThreadedExecutor

UNKNOWN = "<unknown>"
PINNED_RCLPY = "7.1.6"
# sha256 of inspect.getsource(rclpy.executors.Executor._take_service) in ros-rclpy 7.1.6
PINNED_TAKE_SERVICE_SHA256 = "78800fe61c1d394000f86e5e6dc8a0b9616ad5e0f4e835e5f74b0e9454548e34"

_CALLER: contextvars.ContextVar["CallerInfo | None"] = contextvars.ContextVar(
    "glyco_guard_caller", default=None)


@dataclass(frozen=True)
class CallerInfo:
    """The client of the request being handled: GUID bytes (None if unreadable), service, sequence."""

    gid: bytes | None
    service: str
    sequence_number: int

    @property
    def gid_hex(self) -> str:
        return self.gid.hex() if self.gid is not None else "?"


def current_caller() -> CallerInfo | None:
    """The caller of the service callback running now; None outside one (a local call, a timer).

    A set_parameters the node's own code makes inside one of its service callbacks is attributed
    to that callback's caller (it is acting on that request)."""
    return _CALLER.get()


def take_service_fingerprint() -> str:
    """sha256 of the rclpy method CallerAwareMixin._take_service replaces."""
    return hashlib.sha256(inspect.getsource(Executor._take_service).encode()).hexdigest()


_PTR = ctypes.sizeof(ctypes.c_void_p)
_VALUE_OFFSET = 2 * _PTR        # pybind11 instance: PyObject_HEAD, then the value pointer


def _value_address(obj) -> int:
    return ctypes.c_void_p.from_address(id(obj) + _VALUE_OFFSET).value or 0


def writer_guid(header) -> bytes | None:
    """`header.request_id.writer_guid` (16 bytes), which the pybind binding does not expose.

    rmw_service_info_t = {int64 source_timestamp; int64 received_timestamp;
    rmw_request_id_t request_id = {int8 writer_guid[16]; int64 sequence_number}}. None unless the
    struct found behind `header` agrees with every field the binding exposes."""
    request_id = header.request_id
    base = _value_address(header)
    if not base or _value_address(request_id) != base + 16:
        return None
    i64 = lambda off: ctypes.c_int64.from_address(base + off).value  # noqa: E731
    if (i64(0), i64(8), i64(32)) != (header.source_timestamp, header.received_timestamp,
                                     request_id.sequence_number):
        return None
    return ctypes.string_at(base + 16, 16)


class _BoundToCaller:
    """Drive a coroutine with current_caller() set only while its code runs (not while suspended)."""

    def __init__(self, coro, caller: CallerInfo) -> None:
        self._coro, self._caller = coro, caller

    def __await__(self):
        step, arg = self._coro.send, None
        while True:
            token = _CALLER.set(self._caller)
            try:
                yielded = step(arg)
            except StopIteration as stop:
                return stop.value
            finally:
                _CALLER.reset(token)
            try:
                arg, step = (yield yielded), self._coro.send
            except BaseException as exc:      # thrown into us: pass it on to the callback
                arg, step = exc, self._coro.throw


class CallerAwareMixin:
    """Executor mixin: service callbacks can read current_caller(). Re-implements rclpy 7.1.6
    `Executor._take_service` (same take, same response; plus the caller around the callback)."""

    def _take_service(self, srv):
        try:
            with srv.handle:
                request, header = srv.handle.service_take_request(srv.srv_type.Request)
                service = srv.handle.name
        except InvalidHandle:         # destroyed meanwhile: nothing to do (as rclpy)
            return None
        if header is None:
            return None
        caller = CallerInfo(writer_guid(header), service, header.request_id.sequence_number)

        async def _execute():
            token = _CALLER.set(caller)
            try:
                response = srv.callback(request, srv.srv_type.Response())
            finally:
                _CALLER.reset(token)
            if inspect.isawaitable(response):     # async def callback
                response = await _BoundToCaller(response, caller)
            srv.send_response(response, header)
        return _execute


class CallerAwareExecutor(CallerAwareMixin, SingleThreadedExecutor):
    """SingleThreadedExecutor whose service callbacks can read current_caller()."""


def is_caller_aware(node) -> bool:
    """True if `node` is spun by a caller-aware executor (else current_caller() is always None)."""
    return isinstance(node.executor, CallerAwareMixin)


def _fqn(namespace: str, name: str) -> str:
    return f"{namespace.rstrip('/')}/{name}"


class CallerResolver:
    """Client GUID -> fully qualified node name, from `node`'s view of the ROS graph.

    Looks the GUID up among the subscriptions of `rr<service>Reply` (Fast DDS: the response reader)
    and the publishers of `rq<service>Request`; cached. An unknown GUID refreshes the graph until
    `retry_s` has passed (the node name, from ros_discovery_info, can trail the request), then
    '<unknown>'. A GUID that stayed unknown is looked up once per request, without the wait, for
    `forget_s`: a stream of unresolvable requests cannot stall the executor `retry_s` each."""

    MAX_CACHED = 1024

    def __init__(self, node, retry_s: float = 0.5, poll_s: float = 0.02,
                 forget_s: float = 10.0) -> None:
        self._node, self._retry_s, self._poll_s, self._forget_s = node, retry_s, poll_s, forget_s
        self._cache: dict[bytes, str] = {}
        self._unresolved: dict[bytes, float] = {}     # GUID -> monotonic time it was given up on

    def lookup(self, service: str) -> dict[bytes, str]:
        """GUID -> node name of every client endpoint of `service` in the graph now."""
        node, found = self._node, {}
        for info in node.get_subscriptions_info_by_topic(f"rr{service}Reply", no_mangle=True):
            found[bytes(info.endpoint_gid)] = _fqn(info.node_namespace, info.node_name)
        for info in node.get_publishers_info_by_topic(f"rq{service}Request", no_mangle=True):
            found[bytes(info.endpoint_gid)] = _fqn(info.node_namespace, info.node_name)
        return found

    def node_name(self, caller: CallerInfo) -> str:
        gid = caller.gid
        if gid is None:
            return UNKNOWN
        if gid in self._cache:
            return self._cache[gid]
        now = time.monotonic()
        given_up = self._unresolved.get(gid)
        wait = given_up is None or now - given_up > self._forget_s
        deadline = now + (self._retry_s if wait else 0.0)
        while True:
            name = self.lookup(caller.service).get(gid)
            if name is not None and not name.endswith("_NODE_NAME_UNKNOWN_"):
                if len(self._cache) >= self.MAX_CACHED:
                    self._cache.clear()
                self._cache[gid] = name
                self._unresolved.pop(gid, None)
                return name
            if time.monotonic() >= deadline:
                if wait:
                    if len(self._unresolved) >= self.MAX_CACHED:
                        self._unresolved.clear()
                    self._unresolved[gid] = time.monotonic()
                return UNKNOWN
            time.sleep(self._poll_s)


def setter_rejection(node, resolver: CallerResolver, allowed: str) -> str | None:
    """Why the parameter change now being validated must be rejected, or None to accept it.

    Accepted: no service caller (a local set by the node's own code: it is the node itself), or a
    caller that resolves to `allowed`. Rejected (fail closed): any other caller, an unreadable or
    unresolvable GUID, or a node not spun by a caller-aware executor (no identity available)."""
    caller = current_caller()
    if caller is None:
        if node.executor is not None and not is_caller_aware(node):
            return (f"cannot be checked: {type(node.executor).__name__} is not caller-aware, "
                    "so the caller is unknown")
        return None
    name = resolver.node_name(caller)
    if name == allowed:
        return None
    return f"may be set only by {allowed}, not {name} (gid {caller.gid_hex})"
