"""Every rclpy internal glyco_guard relies on, behind one door and one version gate.

Why one module: each piece below reaches past rclpy's public API of Jazzy (ros-rclpy 7.1.6), so an
rclpy upgrade can break it silently. `require_pinned_rclpy()` checks the wheel once, at the first use
of any of them (a node's start), and fails with a clear error naming what to re-verify; the
tripwires are test/test_rclpy_internals.py (no process: the fast set). What retires each piece
after Jazzy: docs/ros_graph.md, "rclpy internals".

* `SerializedTaker` — `rcl_take_serialized_message` through ctypes, for the publisher GID in
  `rmw_message_info_t` (rclpy 7.1's message info has none). Layouts (Jazzy, verified against a live
  graph by test/test_pinned_subscription.py): the GID is RMW_GID_STORAGE_SIZE = 16 bytes (24 before
  Iron), equal to the publisher's `endpoint_gid` in `get_publishers_info_by_topic`; the
  `implementation_identifier` at the head of `rmw_gid_t` is checked on every take as a guard against
  layout drift. `take_locked(..., accept=f)` asks `f(gid, size)` before the copy: a foreign or
  oversized message costs one rcl take and is never copied into Python (nor deserialised); a buffer
  grown past SHRINK_ABOVE by an oversized take is given back at once.
* `writer_guid(header)` — the client GUID of a service request, read from the C struct behind the
  pybind11 `rmw_service_info_t` (the binding hides `writer_guid`), cross-checked per request.
* `ServiceHeaderMixin` — a copy of the private `Executor._take_service`, pinned by its source hash,
  so an executor can run a service callback knowing the request's header.
* `WaitSet` (`_rclpy.WaitSet`) and `rcl_pointer` (`handle.pointer`) — an rcl wait set of our own.
* `ExcludedGroup` — a callback group used as a filter: the executor never takes its subscriptions.
* `take_message`, `take_request`, `take_response`, `fire_timer`, `clear_guard` — the per-entity
  pybind calls of rclpy's executor, for an executor of our own (glyco_ros/take_executor.py).
"""
from __future__ import annotations

import ctypes
import ctypes.util
import hashlib
import importlib.metadata
import inspect
import os
import threading
from dataclasses import dataclass
from typing import Any, Callable, Optional

from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.exceptions import InvalidHandle
from rclpy.executors import Executor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.serialization import deserialize_message
from rclpy.subscription import Subscription
from rclpy.utilities import get_rmw_implementation_identifier

PINNED_RCLPY = "7.1.6"
# sha256 of inspect.getsource(rclpy.executors.Executor._take_service) in ros-rclpy 7.1.6
PINNED_TAKE_SERVICE_SHA256 = "78800fe61c1d394000f86e5e6dc8a0b9616ad5e0f4e835e5f74b0e9454548e34"
WaitSet = _rclpy.WaitSet   # (subs, guards, timers, clients, services, events, context handle)


def take_service_fingerprint() -> str:
    """sha256 of the rclpy method ServiceHeaderMixin._take_service replaces."""
    return hashlib.sha256(inspect.getsource(Executor._take_service).encode()).hexdigest()


def pinned_rclpy_mismatch() -> Optional[str]:
    """None if this rclpy is the one every internal here was verified against, else what differs."""
    try:
        found = importlib.metadata.version("ros-rclpy")
    except importlib.metadata.PackageNotFoundError:
        found = "not installed as the ros-rclpy wheel"
    problems = []
    if found != PINNED_RCLPY:
        problems.append(f"ros-rclpy is {found}, not {PINNED_RCLPY}")
    if take_service_fingerprint() != PINNED_TAKE_SERVICE_SHA256:
        problems.append("rclpy's Executor._take_service source changed")
    from rclpy._rclpy_pybind11 import rmw_request_id_t
    if hasattr(rmw_request_id_t, "writer_guid"):
        problems.append("rmw_request_id_t now exposes writer_guid (read it, not the C struct)")
    return "; ".join(problems) or None


_gate_checked = False


def require_pinned_rclpy() -> None:
    """The one version gate: raise (once checked, free) unless rclpy is the pinned wheel."""
    global _gate_checked
    if _gate_checked:
        return
    problem = pinned_rclpy_mismatch()
    if problem is not None:
        raise RuntimeError(
            f"glyco_ros relies on rclpy internals verified against ros-rclpy {PINNED_RCLPY} "
            f"(glyco_ros/_rclpy_internals.py): {problem}. Re-verify each internal (docs/ros_graph.md, "
            "'rclpy internals'), then update PINNED_RCLPY / PINNED_TAKE_SERVICE_SHA256")
    _gate_checked = True


def rcl_pointer(entity) -> int:
    """The address of `entity`'s rcl struct (e.g. an rcl_subscription_t*: what `WaitSet`'s
    `get_ready_entities` lists and the ctypes take needs); hold `entity.handle` while rcl uses it."""
    return entity.handle.pointer


# The pybind calls rclpy's own executor makes on each ready entity (executors.py `_take_*`): an
# executor of ours (glyco_ros.take_executor) makes the same ones. The caller holds no handle: entities
# are created and destroyed only in the executor's thread, between waits.

def take_message(sub):
    """(msg, info dict) of `sub`'s next message, or None."""
    return sub.handle.take_message(sub.msg_type, sub.raw)


def take_request(srv):
    """(request, header) of `srv`'s next request; header None: nothing taken."""
    return srv.handle.service_take_request(srv.srv_type.Request)


def take_response(client):
    """(header, response) of `client`'s next response; header None: nothing taken."""
    return client.handle.take_response(client.srv_type.Response)


def fire_timer(timer) -> bool:
    """Call `timer` (rcl's bookkeeping of its period) if it is due: rcl may report a cancelled
    timer ready (rclpy checks again too)."""
    if not timer.handle.is_timer_ready():
        return False
    timer.handle.call_timer()
    return True


def clear_guard(gc) -> None:
    """A triggered guard condition is taken (rclpy's `_take_guard_condition`)."""
    gc._executor_triggered = False


class ExcludedGroup(ReentrantCallbackGroup):
    """Callback group whose entities of the `skip` types the executor never takes (rclpy leaves
    them out of its wait set): a subscription taken by someone else (a Waitable, a take loop)
    must not be raced by the executor. Its other entities (QoS event handlers) still run."""

    def __init__(self, skip: tuple = (Subscription,)) -> None:
        super().__init__()
        self._skip = skip

    def can_execute(self, entity) -> bool:
        return not isinstance(entity, self._skip) and super().can_execute(entity)

    def beginning_execution(self, entity) -> bool:
        return not isinstance(entity, self._skip) and super().beginning_execution(entity)


# --- service request headers (pybind11 memory read; copied Executor._take_service) ---------------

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


class ServiceHeaderMixin:
    """Executor mixin: re-implements rclpy 7.1.6 `Executor._take_service` (same take), except that
    the request goes to `self._on_request(srv, request, header)`, which sees its header (rclpy
    hands the callback only the request) and sends the response itself — now, from a coroutine it
    returns (awaited here), or later."""

    def __init__(self, *args, **kwargs) -> None:
        require_pinned_rclpy()
        super().__init__(*args, **kwargs)

    def _on_request(self, srv, request, header):   # rclpy's own behaviour; overridden
        response = srv.callback(request, srv.srv_type.Response())
        if not inspect.isawaitable(response):
            srv.send_response(response, header)
            return None

        async def finish():
            srv.send_response(await response, header)
        return finish()

    def _take_service(self, srv):
        try:
            with srv.handle:
                request, header = srv.handle.service_take_request(srv.srv_type.Request)
        except InvalidHandle:         # destroyed meanwhile: nothing to do (as rclpy)
            return None
        if header is None:
            return None

        async def _execute():
            pending = self._on_request(srv, request, header)
            if pending is not None:
                await pending
        return _execute


# --- the serialized take with the publisher's GID (ctypes) --------------------------------------

RMW_GID_STORAGE_SIZE = 16          # Jazzy rmw/types.h: `#define RMW_GID_STORAGE_SIZE 16u`
RCL_RET_OK = 0
RCL_RET_SUBSCRIPTION_TAKE_FAILED = 401
SHRINK_ABOVE = 1 << 20             # a take buffer grown past this (an oversized message) is freed


# --- C layouts (rcutils/allocator.h, rcutils/types/uint8_array.h, rmw/types.h; Jazzy) -----------

class _Allocator(ctypes.Structure):
    _fields_ = [("allocate", ctypes.c_void_p), ("deallocate", ctypes.c_void_p),
                ("reallocate", ctypes.c_void_p), ("zero_allocate", ctypes.c_void_p),
                ("state", ctypes.c_void_p)]


class _Uint8Array(ctypes.Structure):   # rcutils_uint8_array_t == rcl_serialized_message_t
    _fields_ = [("buffer", ctypes.POINTER(ctypes.c_uint8)), ("buffer_length", ctypes.c_size_t),
                ("buffer_capacity", ctypes.c_size_t), ("allocator", _Allocator)]


class _Gid(ctypes.Structure):
    _fields_ = [("implementation_identifier", ctypes.c_void_p),   # const char *
                ("data", ctypes.c_uint8 * RMW_GID_STORAGE_SIZE)]


class _MessageInfo(ctypes.Structure):
    _fields_ = [("source_timestamp", ctypes.c_int64), ("received_timestamp", ctypes.c_int64),
                ("publication_sequence_number", ctypes.c_uint64),
                ("reception_sequence_number", ctypes.c_uint64),
                ("publisher_gid", _Gid), ("from_intra_process", ctypes.c_bool)]


class _ErrorString(ctypes.Structure):
    _fields_ = [("str", ctypes.c_char * 1024)]   # RCUTILS_ERROR_MESSAGE_MAX_LENGTH


def _loaded_library(stem: str) -> str:
    """Path of the already-loaded `<stem>.so` (rclpy loaded it): /proc/self/maps first, so it is
    the very copy rclpy uses, then the linker's search path."""
    try:
        with open("/proc/self/maps", encoding="ascii", errors="replace") as maps:
            for line in maps:
                path = line.rsplit(" ", 1)[-1].strip()
                if os.path.basename(path) == f"{stem}.so":
                    return path
    except OSError:
        pass
    found = ctypes.util.find_library(stem[3:])
    if found is None:
        raise OSError(f"{stem}.so not found (is rclpy imported?)")
    return found


class _Lib:
    """The few rcl/rcutils functions used here, with their prototypes."""

    def __init__(self) -> None:
        rcl = ctypes.CDLL(_loaded_library("librcl"))
        rcutils = ctypes.CDLL(_loaded_library("librcutils"))
        self.take = rcl.rcl_take_serialized_message
        self.take.argtypes = [ctypes.c_void_p, ctypes.POINTER(_Uint8Array),
                              ctypes.POINTER(_MessageInfo), ctypes.c_void_p]
        self.take.restype = ctypes.c_int
        self.default_allocator = rcutils.rcutils_get_default_allocator
        self.default_allocator.argtypes = []
        self.default_allocator.restype = _Allocator
        self.zero_array = rcutils.rcutils_get_zero_initialized_uint8_array
        self.zero_array.argtypes = []
        self.zero_array.restype = _Uint8Array
        self.array_init = rcutils.rcutils_uint8_array_init
        self.array_init.argtypes = [ctypes.POINTER(_Uint8Array), ctypes.c_size_t,
                                    ctypes.POINTER(_Allocator)]
        self.array_init.restype = ctypes.c_int
        self.array_fini = rcutils.rcutils_uint8_array_fini
        self.array_fini.argtypes = [ctypes.POINTER(_Uint8Array)]
        self.array_fini.restype = ctypes.c_int
        self.error_string = rcutils.rcutils_get_error_string
        self.error_string.argtypes = []
        self.error_string.restype = _ErrorString
        self.reset_error = rcutils.rcutils_reset_error
        self.reset_error.argtypes = []
        self.reset_error.restype = None

    def last_error(self) -> str:
        """rcl's thread-local error message, then cleared (as rcl_reset_error would)."""
        text = self.error_string().str.decode(errors="replace")
        self.reset_error()
        return text


_lib: Optional[_Lib] = None
_lib_lock = threading.Lock()


def _get_lib() -> _Lib:
    global _lib
    with _lib_lock:
        if _lib is None:
            _lib = _Lib()
        return _lib


@dataclass(frozen=True)
class TakeInfo:
    """What rmw knows about one taken message: who sent it (GID) and when (wall-clock ns)."""

    publisher_gid: bytes              # RMW_GID_STORAGE_SIZE bytes, == the publisher's endpoint_gid
    source_timestamp_ns: int
    received_timestamp_ns: int
    publication_sequence_number: int
    size: int = 0                     # CDR bytes of the message (known before it is copied)

    @property
    def gid_hex(self) -> str:
        return self.publisher_gid.hex()


class SerializedTaker:
    """One reusable serialized-message buffer; `take` is one rcl_take_serialized_message call.
    Not thread-safe: one taker per thread."""

    def __init__(self, capacity: int = 256) -> None:
        require_pinned_rclpy()
        self._capacity = capacity
        self._lib = _get_lib()
        self._rmw = get_rmw_implementation_identifier().encode()
        self._array = self._lib.zero_array()
        allocator = self._lib.default_allocator()
        ret = self._lib.array_init(ctypes.byref(self._array), capacity, ctypes.byref(allocator))
        if ret != RCL_RET_OK:
            raise RuntimeError(f"rcutils_uint8_array_init failed ({ret}): {self._lib.last_error()}")
        self._info = _MessageInfo()
        self._array_ref, self._info_ref = ctypes.byref(self._array), ctypes.byref(self._info)
        self._checked_identifier: Optional[int] = None   # GID identifier pointer, once verified

    @property
    def last_info(self) -> _MessageInfo:
        """The C message info that each take fills in place (read it inside `accept`: the
        publication sequence number of the message being judged)."""
        return self._info

    def take(self, subscription: Subscription) -> Optional[tuple[bytes, TakeInfo]]:
        """(CDR bytes, info) of the next message, or None if there is none."""
        with subscription.handle:   # keeps the rcl subscription alive while rcl uses the pointer
            return self.take_locked(rcl_pointer(subscription), subscription.topic_name)

    def take_locked(self, pointer: int, topic: str,
                    accept: Optional[Callable[[bytes, int], bool]] = None
                    ) -> Optional[tuple[Optional[bytes], TakeInfo]]:
        """As `take`, on the rcl_subscription_t* `pointer`; the caller holds the handle. With
        `accept(gid, size)` False the bytes are not copied: (None, info)."""
        ret = self._lib.take(pointer, self._array_ref, self._info_ref, None)
        if ret == RCL_RET_SUBSCRIPTION_TAKE_FAILED:   # nothing to take (rcl sets no error)
            return None
        if ret != RCL_RET_OK:
            raise RuntimeError(f"rcl_take_serialized_message on {topic} failed ({ret}): "
                               f"{self._lib.last_error()}")
        info = self._info
        gid = info.publisher_gid
        if gid.implementation_identifier != self._checked_identifier:
            self._check_identifier(gid.implementation_identifier)
        size = self._array.buffer_length
        taken = TakeInfo(bytes(gid.data), info.source_timestamp, info.received_timestamp,
                         info.publication_sequence_number, size)
        data = None
        if accept is None or accept(taken.publisher_gid, size):
            data = ctypes.string_at(self._array.buffer, size)
        if self._array.buffer_capacity > SHRINK_ABOVE:
            self._shrink()
        return data, taken

    def _shrink(self) -> None:
        """Give an oversized buffer back (rmw grew it to the message's size) and start small."""
        self._lib.array_fini(ctypes.byref(self._array))
        self._array = self._lib.zero_array()
        allocator = self._lib.default_allocator()
        ret = self._lib.array_init(ctypes.byref(self._array), self._capacity, ctypes.byref(allocator))
        if ret != RCL_RET_OK:
            raise RuntimeError(f"rcutils_uint8_array_init failed ({ret}): {self._lib.last_error()}")
        self._array_ref = ctypes.byref(self._array)
        trim_heap()

    def _check_identifier(self, pointer: Optional[int]) -> None:
        """A wrong layout shows up first as a GID whose identifier is not the rmw's name."""
        found = ctypes.string_at(pointer) if pointer else None
        if found != self._rmw:
            raise RuntimeError(f"rmw_message_info_t layout mismatch: GID implementation "
                               f"identifier {found!r}, expected {self._rmw!r}")
        self._checked_identifier = pointer

    def close(self) -> None:
        if self._array is not None:
            self._lib.array_fini(ctypes.byref(self._array))
            self._array = None

    def __del__(self) -> None:
        try:
            self.close()
        except Exception:   # interpreter teardown: the library may be gone
            pass


_libc = None


def trim_heap() -> None:
    """Return freed heap to the OS (glibc `malloc_trim`): after an oversized message the freed
    pages would otherwise stay in the process's RSS (glibc raises its mmap threshold to the size of
    a freed mmapped block, so the next big buffer comes from the heap and stays there)."""
    global _libc
    try:
        if _libc is None:
            _libc = ctypes.CDLL("libc.so.6")
        _libc.malloc_trim(0)
    except (OSError, AttributeError):   # not glibc: nothing to trim with
        pass


def take_with_gid(subscription: Subscription) -> Optional[tuple[Any, TakeInfo]]:
    """Take one message of `subscription` with its publisher's GID: (msg, info), or None if there
    is nothing to take. Call it from the only thread that takes from this subscription (a
    subscription the executor also serves would race it: put it in an `ExcludedGroup`)."""
    taker = SerializedTaker()
    try:
        taken = taker.take(subscription)
    finally:
        taker.close()
    if taken is None:
        return None
    data, info = taken
    return deserialize_message(data, subscription.msg_type), info
