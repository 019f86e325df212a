"""A CDR diagnostic_msgs/DiagnosticStatus read by hand: the live view's status channels.

Why by hand: rclpy's deserialize_message builds ~30 KeyValue objects per status; this reads the
strings straight from the buffer. Plain Python, no ROS.
"""
from __future__ import annotations

import struct

_U32 = struct.Struct("<I")


def status_from_cdr(data: bytes) -> tuple[str, list[tuple[str, str]]]:
    """(message, [(key, value)]) of a CDR diagnostic_msgs/DiagnosticStatus (little endian).

    Layout: 4-byte encapsulation header; byte level; strings name, message, hardware_id;
    sequence<KeyValue{string key, value}>; a string is a uint32 length (with the NUL) aligned to 4 from the body's start."""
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
