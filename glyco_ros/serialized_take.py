"""Take a message with its publisher's GID: `rcl_take_serialized_message` through ctypes.

rclpy 7.1 (Jazzy) hands out message info without the publisher GID, but rcl's `rmw_message_info_t`
has it. Layouts (Jazzy, verified against a live graph by test/test_pinned_subscription.py): the GID
is RMW_GID_STORAGE_SIZE = 16 bytes (it was 24 before Iron), equal to the publisher's `endpoint_gid`
in `get_publishers_info_by_topic`; the `implementation_identifier` at the head of `rmw_gid_t` is
checked on every take as a guard against layout drift. The CDR bytes are deserialized with
`rclpy.serialization` (one extra copy per message). `take_locked(..., accept=f)` asks `f(gid, size)`
before that copy: a foreign or oversized message costs one rcl take and is never copied into Python
(nor deserialised); a buffer grown past SHRINK_ABOVE by an oversized take is given back at once.
"""
from __future__ import annotations

import ctypes
import ctypes.util
import os
import threading
from dataclasses import dataclass
from typing import Any, Callable, Optional

from rclpy.serialization import deserialize_message
from rclpy.subscription import Subscription
from rclpy.utilities import get_rmw_implementation_identifier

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
            return self.take_locked(subscription.handle.pointer, subscription.topic_name)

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
    subscription the executor also serves would race it: put it in a `PinnedGroup`)."""
    taker = SerializedTaker()
    try:
        taken = taker.take(subscription)
    finally:
        taker.close()
    if taken is None:
        return None
    data, info = taken
    return deserialize_message(data, subscription.msg_type), info
