"""Who is calling this service? The client GUID of the request being handled, and its node name.

Why: θ of the safety filter may be set only by the margin adaptor, but rclpy's parameter callbacks
get no caller identity. The executor does take every request with its rmw_service_info_t header, so:

    executor = TakeExecutor(context=ctx)            # caller-aware; spin_node uses it for every node
                                                    # (CallerAwareExecutor: rclpy's single-threaded)
    ...
    caller = current_caller()                       # inside a service callback, e.g. the node's own
                                                    # ~/set_parameters -> on-set callback chain
    resolver.node_name(caller)                      # '/perfusion/margin_adaptor' or '<unknown>'

The rclpy internals this rests on (the copied `Executor._take_service` for CallerAwareExecutor; the
header TakeExecutor takes itself; the GUID read from the C
struct behind the pybind `rmw_request_id_t`, cross-checked per request; a mismatch gives `gid=None`,
which resolves to '<unknown>': fail closed) are in glyco_ros/_rclpy_internals.py, behind its version
gate. Fast DDS puts the client's **response reader** GUID in the header (related_sample_identity),
not its request writer GUID: it is the subscription endpoint on `rr/<service>Reply` (no_mangle=True)
in the graph; the resolver also looks at the publishers of `rq/<service>Request` for other RMWs.
A request whose GUID the graph does not name yet is held, not waited for: the resolver's steady
timer looks again until `retry_s`, then the callback runs with '<unknown>' (the executor never
sleeps for it).
A GUID is not authentication: any process on the domain can name its node '/perfusion/margin_adaptor',
and with Fast DDS the GUID in the header is the related_sample_identity the *sender* writes, so a raw
DDS writer can claim another client's reader GUID. Only SROS2 (DDS Security access control on
`rq/<node>/set_parameters*Request`) authenticates the setter; this is attribution and accident-proofing.
"""
from __future__ import annotations

import contextvars
import inspect
import time
from dataclasses import dataclass, replace
from typing import Callable

from rclpy.executors import SingleThreadedExecutor

from glyco_ros._rclpy_internals import ServiceHeaderMixin, writer_guid
from glyco_ros.gid_names import MAX_CACHED, GidNames, fqn

UNKNOWN = "<unknown>"

_CALLER: contextvars.ContextVar["CallerInfo | None"] = contextvars.ContextVar(
    "glyco_guard_caller", default=None)


@dataclass(frozen=True)
class CallerInfo:
    """The client of the request being handled: GUID bytes (None if unreadable), service, sequence,
    and its node name once the resolver has looked it up (None: not asked)."""

    gid: bytes | None
    service: str
    sequence_number: int
    node_name: str | None = None

    @property
    def gid_hex(self) -> str:
        return self.gid.hex() if self.gid is not None else "?"


def current_caller() -> CallerInfo | None:
    """The caller of the service callback running now; None outside one (a local call, a timer).

    A set_parameters the node's own code makes inside one of its service callbacks is attributed
    to that callback's caller (it is acting on that request)."""
    return _CALLER.get()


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


class CallerAwareMixin(ServiceHeaderMixin):
    """Executor mixin: service callbacks can read current_caller(). A node with a CallerResolver
    has its requests' callers named first; one the graph does not name yet is held by the
    resolver (its timer answers it later), so the executor goes on with other work meanwhile."""

    def _on_request(self, srv, request, header):
        caller = CallerInfo(writer_guid(header), srv.handle.name, header.request_id.sequence_number)
        resolver = self._resolver_of(srv) if caller.gid is not None else None
        if resolver is None:
            return self._answer(srv, request, header, caller)
        name = resolver.known(caller)
        if name is not None:
            return self._answer(srv, request, header, replace(caller, node_name=name))
        resolver.hold(caller, lambda named: self._answer_later(srv, request, header, named))
        return None

    def _resolver_of(self, srv):
        for node in self.get_nodes():
            resolver = getattr(node, "_caller_resolver", None)
            if resolver is not None and srv in node.services:
                return resolver
        return None

    def _answer(self, srv, request, header, caller: CallerInfo):
        """Run the callback with current_caller() set; a coroutine (async callback) is returned
        for the caller to await, else the response is sent now."""
        token = _CALLER.set(caller)
        try:
            response = srv.callback(request, srv.srv_type.Response())
        finally:
            _CALLER.reset(token)
        if not inspect.isawaitable(response):
            srv.send_response(response, header)
            return None

        async def finish():
            srv.send_response(await _BoundToCaller(response, caller), header)
        return finish()

    def _answer_later(self, srv, request, header, caller: CallerInfo) -> None:
        pending = self._answer(srv, request, header, caller)
        if pending is not None:
            self.create_task(pending)


class CallerAwareExecutor(CallerAwareMixin, SingleThreadedExecutor):
    """SingleThreadedExecutor whose service callbacks can read current_caller()."""


def is_caller_aware(node) -> bool:
    """True if `node` is spun by a caller-aware executor (else current_caller() is always None)."""
    return isinstance(node.executor, CallerAwareMixin)


class CallerResolver:
    """Client GUID -> fully qualified node name, from `node`'s view of the ROS graph; one per node
    (a caller-aware executor names the callers of that node's requests through it).

    Looks the GUID up among the subscriptions of `rr<service>Reply` (Fast DDS: the response reader)
    and the publishers of `rq<service>Request` (glyco_ros.gid_names: cached, never waits). `known()`
    is one look; a request whose GUID is not named yet is `hold()`-en and looked up again by a steady
    timer every `poll_s` (the node name can trail the request) until `retry_s`, then answered with
    '<unknown>'. A GUID that stayed unknown is not held again for `forget_s`: a stream of
    unresolvable requests is answered at once."""

    def __init__(self, node, retry_s: float = 0.5, poll_s: float = 0.02,
                 forget_s: float = 10.0) -> None:
        self._node, self._retry_s, self._poll_s, self._forget_s = node, retry_s, poll_s, forget_s
        self._by_service: dict[str, GidNames] = {}
        self._unresolved: dict[bytes, float] = {}     # GUID -> monotonic time it was given up on
        node._caller_resolver = self

    def _listing(self, service: str) -> list:
        node = self._node
        return [*node.get_subscriptions_info_by_topic(f"rr{service}Reply", no_mangle=True),
                *node.get_publishers_info_by_topic(f"rq{service}Request", no_mangle=True)]

    def _names(self, service: str) -> GidNames:
        names = self._by_service.get(service)
        if names is None:
            names = self._by_service[service] = GidNames(
                self._node, lambda: self._listing(service), self._release, poll_s=self._poll_s)
        return names

    def lookup(self, service: str) -> dict[bytes, str]:
        """GUID -> node name of every client endpoint of `service` in the graph now."""
        return {bytes(i.endpoint_gid): fqn(i) for i in self._listing(service)}

    def known(self, caller: CallerInfo) -> str | None:
        """The caller's node name from the cache or one look at the graph; None: not named yet
        (UNKNOWN for an unreadable GUID, or one given up on within `forget_s`)."""
        gid = caller.gid
        if gid is None:
            return UNKNOWN
        name = self._names(caller.service).resolve(gid)
        if name is not None:
            self._unresolved.pop(gid, None)
            return name
        given_up = self._unresolved.get(gid)
        if given_up is not None and time.monotonic() - given_up <= self._forget_s:
            return UNKNOWN
        return None

    def node_name(self, caller: CallerInfo) -> str:
        """The caller's node name now, without waiting: as the executor named it, else `known()`."""
        if caller.node_name is not None:
            return caller.node_name
        return self.known(caller) or UNKNOWN

    def hold(self, caller: CallerInfo, then: Callable[[CallerInfo], None]) -> None:
        """Call `then(caller with its node name)` from the timer once the graph names it, or with
        '<unknown>' after `retry_s`."""
        self._names(caller.service).hold(caller.gid, (caller, then), self._retry_s)

    def _release(self, item, name: str | None) -> None:
        caller, then = item
        if name is None:
            if len(self._unresolved) >= MAX_CACHED:
                self._unresolved.clear()
            self._unresolved[caller.gid] = time.monotonic()
        then(replace(caller, node_name=name or UNKNOWN))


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
