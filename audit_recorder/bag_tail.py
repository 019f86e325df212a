"""Following bags while the recorder writes them: the messages appended since the last look.

The recorder flushes every message to the kernel as its own indexed MCAP chunk (bag_writer.py), so
a reader on the same host sees each message as soon as `write()` returns, from the page cache,
without a DDS reader of its own: the loop's writers send nothing more and nothing in the loop waits
for it. The live view reads this way when the run records on its host (glyco_guard/live/bag_source.py).

A look reads only the bytes appended since the previous one, up to the last complete record (a
record the writer is still appending is read at the next look). Every `*_<n>.mcap` under the
followed folders is read, so a segment rollover and a respawned recorder's new bag (`bag.1`, ...)
are picked up. Plain Python (no rclpy).
"""
from __future__ import annotations

import io
import os
import struct
import time
from collections import deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.records import Channel, Schema
from mcap.stream_reader import breakup_chunk

from .segments import segment_paths

MAGIC_LEN = 8
RECORD_HEADER = struct.Struct("<BQ")   # MCAP record: opcode u8, content length u64
CHUNK_HEAD = struct.Struct("<QQQII")   # start, end, uncompressed size, crc, compression length
MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_U32 = struct.Struct("<I")


@dataclass
class TailedMessage:
    topic: str
    msgtype: str          # the schema's name, e.g. 'std_msgs/msg/Float64'
    data: bytes           # CDR as DDS delivered it
    log_time: int         # receive time at the recorder (ns)
    publish_time: int


@dataclass(eq=False)        # hashed by identity: a key of read_newest's spans
class _Segment:
    path: Path
    fd: int = -1
    pos: int = 0                                   # first byte not yet read
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    msgtypes: dict[int, str] = field(default_factory=dict)   # channel id -> its schema's name


class BagTail:
    """New messages of the bags in `roots` (bag folders, or folders holding bag folders).

    Segment files stay open between looks (a look is an fstat per segment, and a pread of what
    grew); the folders are listed again every `relist_s` (a new segment or bag is seen then)."""

    def __init__(self, *roots: Path, max_read_bytes: int = 64 * 2**20,
                 relist_s: float = 1.0) -> None:
        self.roots = [Path(r) for r in roots]
        self.max_read_bytes = max_read_bytes      # per segment and look: a long backlog in steps
        self.relist_s = relist_s
        self._segments: dict[Path, _Segment] = {}
        self._listed_at = -float("inf")
        self.bytes_read = 0
        self.messages = 0

    def close(self) -> None:
        for seg in self._segments.values():
            if seg.fd >= 0:
                os.close(seg.fd)
                seg.fd = -1

    def _list(self) -> list[_Segment]:
        now = time.monotonic()
        if now - self._listed_at >= self.relist_s:
            self._listed_at = now
            for root in self.roots:
                if not root.is_dir():
                    continue
                folders = [root] + sorted(p for p in root.iterdir() if p.is_dir())
                for path in (p for folder in folders for p in segment_paths(folder)):
                    if path not in self._segments:
                        self._segments[path] = _Segment(path)
        return list(self._segments.values())

    def read_new(self) -> Iterator[TailedMessage]:
        """The messages appended since the previous call, in file order per segment."""
        for seg in self._list():
            data, start = self._grown(seg)
            if data:
                yield from self._records(seg, data, start)

    def read_newest(self, depth: dict[str, int] | None = None) -> dict[str, list[TailedMessage]]:
        """Only the newest messages per topic of what was appended since the previous call
        (`depth[topic]`, default 1; oldest first): the rest is skipped without being decoded."""
        depth = depth or {}
        kept: dict[tuple[_Segment, int], deque] = {}
        grown: dict[_Segment, bytes] = {}
        out: dict[str, list[TailedMessage]] = {}
        for seg in self._list():
            data, start = self._grown(seg)
            if data:
                grown[seg] = data
                for m in self._records(seg, data, start, kept, depth):  # compressed chunks
                    out.setdefault(m.topic, []).append(m)
        several = len(grown) > 1
        for (seg, channel_id), spans in kept.items():
            channel = seg.channels[channel_id]
            data = grown[seg]
            for body, stop in spans:
                _, _, log_time, publish_time = MESSAGE_HEAD.unpack_from(data, body)
                out.setdefault(channel.topic, []).append(TailedMessage(
                    channel.topic, seg.msgtypes.get(channel_id, ""),
                    data[body + MESSAGE_HEAD.size:stop], log_time, publish_time))
        for topic, messages in out.items():      # across segments and bags: by receive time
            if several or len(messages) > depth.get(topic, 1):
                messages.sort(key=lambda m: m.log_time)
                del messages[:-depth.get(topic, 1)]
        return out

    def _grown(self, seg: _Segment) -> tuple[bytes, int]:
        """(bytes `seg` grew by, offset of its first record); b"" when nothing grew. `_records`
        moves `seg.pos` on by the complete records it walked."""
        try:
            if seg.fd < 0:
                seg.fd = os.open(seg.path, os.O_RDONLY)
            if os.fstat(seg.fd).st_size <= seg.pos:
                return b"", 0
            data = os.pread(seg.fd, self.max_read_bytes, seg.pos)
        except OSError:
            return b"", 0                 # vanished (moved by an operator): nothing to follow
        if seg.pos == 0:
            return (data, MAGIC_LEN) if len(data) >= MAGIC_LEN else (b"", 0)
        return data, 0

    def _records(self, seg: _Segment, data: bytes, pos: int, kept: dict | None = None,
                 depth: dict | None = None) -> list[TailedMessage]:
        """The messages of the complete records of `data` from `pos` (or, with `kept`, the spans
        of the newest per channel put there); `seg.pos` moves past the last complete record (one
        still being appended is read at the next look).

        The view walks every record of a watched run, so this is one flat loop over the record
        headers, with a chunk's records walked in place (our writer puts one message in each):
        ≈ 6 us per message here (a 55000-message bag), against 45 us with mcap's StreamReader.
        Schemas, channels and compressed chunks go through mcap's own record readers."""
        out: list[TailedMessage] = []
        unpack_record, u32 = RECORD_HEADER.unpack_from, _U32.unpack_from
        head, chunk_head, comp_at = RECORD_HEADER.size, CHUNK_HEAD.size + 8, CHUNK_HEAD.size - 4
        message, chunk, learnt = int(Opcode.MESSAGE), int(Opcode.CHUNK), (Opcode.SCHEMA,
                                                                         Opcode.CHANNEL)
        n = len(data)
        take = self._keep if kept is not None else self._decode
        while pos + head <= n:
            opcode, length = unpack_record(data, pos)
            body = pos + head
            nxt = body + length
            if nxt > n:                     # still being appended: read at the next look
                break
            if opcode == chunk:
                if u32(data, body + comp_at)[0]:     # compressed: not what our writer makes
                    got = self._objects(seg, breakup_chunk(_read(data, body, nxt, "Chunk")))
                    self.messages += len(got)
                    out += got
                else:
                    inner = body + chunk_head
                    while inner + head <= nxt:
                        opcode, length = unpack_record(data, inner)
                        stop = inner + head + length
                        if stop > nxt:      # overruns its chunk: the chunk's rest is skipped
                            break
                        if opcode == message:
                            take(seg, data, inner + head, stop, out, kept, depth)
                        elif opcode in learnt:
                            self._learn_record(seg, opcode, data, inner + head, stop)
                        inner = stop
            elif opcode == message:
                take(seg, data, body, nxt, out, kept, depth)
            elif opcode in learnt:
                self._learn_record(seg, opcode, data, body, nxt)
            pos = nxt
        seg.pos += pos
        self.bytes_read += pos
        return out

    def _keep(self, seg, data, body, stop, out, kept, depth) -> None:  # noqa: ARG002
        """read_newest: only where the message is; decoded if it stays among the newest."""
        channel_id = data[body] | data[body + 1] << 8
        spans = kept.get((seg, channel_id))
        if spans is None:
            channel = seg.channels.get(channel_id)
            if channel is None:
                return
            spans = kept[(seg, channel_id)] = deque(maxlen=depth.get(channel.topic, 1))
        spans.append((body, stop))
        self.messages += 1

    def _decode(self, seg, data, body, stop, out, kept, depth) -> None:  # noqa: ARG002
        channel_id, _, log_time, publish_time = MESSAGE_HEAD.unpack_from(data, body)
        channel = seg.channels.get(channel_id)
        if channel is not None:
            out.append(TailedMessage(channel.topic, seg.msgtypes.get(channel_id, ""),
                                     data[body + MESSAGE_HEAD.size:stop], log_time, publish_time))
            self.messages += 1

    def _learn_record(self, seg: _Segment, opcode: int, data: bytes, body: int, stop: int) -> None:
        self._learn(seg, _read(data, body, stop, "Schema" if opcode == Opcode.SCHEMA else "Channel"))

    def _objects(self, seg: _Segment, records) -> list[TailedMessage]:
        out = []
        for record in records:
            if isinstance(record, (Schema, Channel)):
                self._learn(seg, record)
            elif getattr(record, "channel_id", None) in seg.channels:
                out.append(TailedMessage(seg.channels[record.channel_id].topic,
                                         seg.msgtypes.get(record.channel_id, ""),
                                         bytes(record.data), record.log_time, record.publish_time))
        return out

    @staticmethod
    def _learn(seg: _Segment, record) -> None:
        if isinstance(record, Schema):
            seg.schemas[record.id] = record
        else:
            seg.channels[record.id] = record
        for cid, ch in seg.channels.items():
            schema = seg.schemas.get(ch.schema_id)
            seg.msgtypes[cid] = schema.name if schema else ""


def _read(data: bytes, body: int, end: int, kind: str):
    """One record's content as mcap's record object."""
    from mcap import records
    return getattr(records, kind).read(ReadDataStream(io.BytesIO(data[body:end])))
