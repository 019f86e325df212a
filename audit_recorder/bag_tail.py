"""Following bags while the recorder writes them: the messages appended since the last look.

The recorder flushes every message to the kernel as its own indexed MCAP chunk (bag_writer.py), so
a reader on the same host sees each message as soon as `write()` returns, from the page cache,
without a DDS reader of its own: the loop's writers send nothing more and nothing in the loop waits
for it. The live view reads this way when the run records on its host (glyco_guard/live_view.py).

A look reads only the bytes appended since the previous one, up to the last complete record (a
record the writer is still appending is read at the next look). Every `*_<n>.mcap` under the
followed folders is read, so a segment rollover and a respawned recorder's new bag (`bag.1`, ...)
are picked up. Plain Python (no rclpy).
"""
from __future__ import annotations

import io
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from .segments import segment_paths

MAGIC_LEN = 8
RECORD_HEADER = struct.Struct("<BQ")   # MCAP record: opcode u8, content length u64


@dataclass
class TailedMessage:
    topic: str
    msgtype: str          # the schema's name, e.g. 'std_msgs/msg/Float64'
    data: bytes           # CDR as DDS delivered it
    log_time: int         # receive time at the recorder (ns)
    publish_time: int


@dataclass
class _Segment:
    path: Path
    pos: int = 0                                   # first byte not yet read
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)


class BagTail:
    """New messages of the bags in `roots` (bag folders, or folders holding bag folders)."""

    def __init__(self, *roots: Path, max_read_bytes: int = 64 * 2**20) -> None:
        self.roots = [Path(r) for r in roots]
        self.max_read_bytes = max_read_bytes      # per segment and look: a long backlog in steps
        self._segments: dict[Path, _Segment] = {}
        self.bytes_read = 0
        self.messages = 0

    def _paths(self) -> list[Path]:
        out = []
        for root in self.roots:
            if not root.is_dir():
                continue
            folders = [root] + sorted(p for p in root.iterdir() if p.is_dir())
            out += [p for folder in folders for p in segment_paths(folder)]
        return out

    def read_new(self) -> Iterator[TailedMessage]:
        """The messages appended since the previous call, in file order per segment."""
        for path in self._paths():
            seg = self._segments.setdefault(path, _Segment(path))
            yield from self._read(seg)

    def _read(self, seg: _Segment) -> Iterator[TailedMessage]:
        try:
            with open(seg.path, "rb") as f:
                f.seek(seg.pos)
                data = f.read(self.max_read_bytes)
        except OSError:
            return                        # vanished (moved by an operator): nothing to follow
        start = MAGIC_LEN if seg.pos == 0 else 0
        if seg.pos == 0 and len(data) < MAGIC_LEN:
            return
        end = _complete_records(data, start)
        if end <= start:
            return
        seg.pos += end
        self.bytes_read += end
        reader = StreamReader(io.BytesIO(data[start:end]), skip_magic=True)
        try:
            for record in reader.records:
                if isinstance(record, Schema):
                    seg.schemas[record.id] = record
                elif isinstance(record, Channel):
                    seg.channels[record.id] = record
                elif isinstance(record, Message):
                    channel = seg.channels.get(record.channel_id)
                    if channel is None:
                        continue
                    schema = seg.schemas.get(channel.schema_id)
                    self.messages += 1
                    yield TailedMessage(channel.topic, schema.name if schema else "",
                                        bytes(record.data), record.log_time, record.publish_time)
        except EndOfFile:
            pass                          # the footer's trailing magic, or the end of what was read


def _complete_records(data: bytes, start: int) -> int:
    """The offset just past the last complete record in `data` from `start`."""
    pos, n = start, len(data)
    while pos + RECORD_HEADER.size <= n:
        _, length = RECORD_HEADER.unpack_from(data, pos)
        nxt = pos + RECORD_HEADER.size + length
        if nxt > n:
            break
        pos = nxt
    return pos
