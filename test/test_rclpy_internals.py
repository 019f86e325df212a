"""Tripwires of the rclpy internals glyco_ros relies on (glyco_ros/_rclpy_internals.py).

No process and no DDS: these run in the fast set, so an rclpy upgrade trips them at once. The
checks that need a live graph (the GID a take reports is the publisher's endpoint GID; the service
header's GUID is the client's reply reader) stay in test_pinned_subscription.py and
test_caller_identity.py.
"""
from __future__ import annotations

import asyncio
import ctypes
import importlib.metadata
import re
from pathlib import Path

import pytest
from rclpy.subscription import Subscription
from rclpy.timer import Timer

from glyco_ros import _rclpy_internals as internals

ROOT = Path(__file__).resolve().parents[1]


def test_the_installed_rclpy_is_the_pinned_one():
    assert importlib.metadata.version("ros-rclpy") == internals.PINNED_RCLPY
    assert internals.take_service_fingerprint() == internals.PINNED_TAKE_SERVICE_SHA256
    from rclpy._rclpy_pybind11 import rmw_request_id_t
    # the binding still hides writer_guid (else read it directly instead of through ctypes)
    assert not hasattr(rmw_request_id_t, "writer_guid")
    assert internals.pinned_rclpy_mismatch() is None
    internals.require_pinned_rclpy()


@pytest.mark.parametrize("what", ["version", "source"])
def test_a_different_rclpy_is_refused_at_start_with_what_to_reverify(monkeypatch, what):
    if what == "version":
        monkeypatch.setattr(importlib.metadata, "version", lambda _name: "7.2.0")
    else:
        monkeypatch.setattr(internals, "PINNED_TAKE_SERVICE_SHA256", "0" * 64)
    monkeypatch.setattr(internals, "_gate_checked", False)
    with pytest.raises(RuntimeError) as err:
        internals.require_pinned_rclpy()
    text = str(err.value)
    assert "ros-rclpy 7.1.6" in text and "_rclpy_internals.py" in text
    assert ("ros-rclpy is 7.2.0" if what == "version" else "_take_service source changed") in text
    with pytest.raises(RuntimeError):     # every internal passes the gate: the take, the executor
        internals.SerializedTaker()
    with pytest.raises(RuntimeError):
        type("Ex", (internals.ServiceHeaderMixin, object), {})()


def test_the_c_layouts_are_jazzys():
    """rmw_message_info_t of Jazzy: two int64 stamps, two uint64 sequence numbers, rmw_gid_t
    (identifier pointer + 16 bytes), bool from_intra_process; rcutils_uint8_array_t with its
    allocator (five pointers)."""
    ptr = ctypes.sizeof(ctypes.c_void_p)
    assert internals.RMW_GID_STORAGE_SIZE == 16
    assert internals._MessageInfo.publisher_gid.offset == 32
    assert ctypes.sizeof(internals._Gid) == ptr + 16
    assert internals._MessageInfo.from_intra_process.offset == 32 + ptr + 16
    assert ctypes.sizeof(internals._Uint8Array) == ptr + 2 * ctypes.sizeof(ctypes.c_size_t) + 5 * ptr


def test_the_rcl_functions_resolve_and_a_take_buffer_round_trips():
    """The symbols exist in the librcl/librcutils rclpy loaded, and a buffer is made and freed."""
    lib = internals._get_lib()
    for fn in (lib.take, lib.array_init, lib.array_fini, lib.zero_array):
        assert callable(fn)
    taker = internals.SerializedTaker(capacity=64)
    assert taker._array.buffer_capacity == 64
    taker.close()
    assert taker._array is None


def test_excluded_group_keeps_the_executor_off_its_subscriptions_only():
    group = internals.ExcludedGroup()
    sub, timer = Subscription.__new__(Subscription), Timer.__new__(Timer)
    assert not group.can_execute(sub) and not group.beginning_execution(sub)
    assert group.can_execute(timer)


class _Srv:
    """Quacks like rclpy's Service for the mixin: callback, srv_type, send_response."""

    def __init__(self, callback) -> None:
        self.callback, self.sent = callback, []
        self.srv_type = type("T", (), {"Response": dict})

    def send_response(self, response, header) -> None:
        self.sent.append((response, header))


@pytest.mark.parametrize("is_async", [False, True])
def test_the_default_request_path_is_rclpys(is_async):
    """ServiceHeaderMixin._on_request as rclpy's `_take_service` does it: the callback's
    response, awaited if it is a coroutine, sent with the request's header."""
    def sync_cb(request, response):
        response["echo"] = request
        return response

    async def async_cb(request, response):
        response["echo"] = request
        return response
    srv = _Srv(async_cb if is_async else sync_cb)
    pending = internals.ServiceHeaderMixin._on_request(None, srv, "req", "hdr")
    if is_async:
        assert srv.sent == []
        asyncio.run(pending)
    else:
        assert pending is None
    assert srv.sent == [({"echo": "req"}, "hdr")]


INTERNAL = re.compile(r"rclpy\.impl|_rclpy_pybind11|rclpy_implementation|def _take_service|"
                      r"handle\.pointer|\.rcl_take|ctypes\.CDLL\(.*rcl|from_address")


def test_no_other_module_reaches_into_rclpy():
    """The one door: every rclpy internal is used through glyco_ros/_rclpy_internals.py."""
    packages = ("glyco_ros", "glyco_guard", "audit_recorder", "safety_filter_node", "perfusion_sim",
                "margin_adaptor_node", "controller_node", "bench", "scripts")
    found = [f"{path.relative_to(ROOT)}:{n}" for pkg in packages for path in (ROOT / pkg).rglob("*.py")
             if path.name != "_rclpy_internals.py"
             for n, line in enumerate(path.read_text().splitlines(), 1) if INTERNAL.search(line)]
    assert found == []
