"""Crash-tolerant rosbag2 (MCAP storage) bag directory writer.

Why not `rosbags.rosbag2.Writer`: it keeps a 1 MiB chunk in memory and writes `metadata.yaml` only on
close, so a SIGKILL loses the whole run. Here every message is flushed to the kernel before the next
one is accepted, and appended to the bag's hash chain (`hashchain.py`). After a crash, `recover.py`
finalises what is on disk.

Durability contract (`fsync_interval_s`, default 0.5 s):

* Process crash (SIGKILL, segfault, OOM kill, an uncaught exception): at most the message being
  written is lost (of what the node handed over; the node's `coalesce_s` says what it may not have
  handed over yet). `write()` returns only after the message and its chain line have been handed to
  the kernel (`flush()`); the page cache survives the death of the process, so `bag recover` finds
  every message whose `write()` returned (and the one in flight if it got as far as the bag file).
* OS crash, kernel panic, power loss: at most the messages of the last `fsync_interval_s` are lost
  (strictly: those since the last fsync, which is never older than `fsync_interval_s` plus the
  node's executor tick, 0.1 s). Both files (segment first, then chain) are fsynced when a write
  finds that `fsync_interval_s` has passed since the last fsync, and on `sync_if_due()`, which the
  node calls at every tick so a message followed by silence does not stay unsynced; always at
  segment rollover and at close.
  Beyond the last fsync either file may have lost a different tail, so `bag verify` after
  `bag recover` can then report the newest records as removed or unattested: that tail is lost.
* `fsync_interval_s=0` fsyncs both files on every message (the strictest contract: a disk flush per
  message, too slow for a lockstep run on a VM disk; docs/performance.md). `fsync=False` never fsyncs (tests, benches).

One chunk per message (`new_writer`): `use_chunking=False` would be the obvious choice, but an
unchunked MCAP has no message index, and rosbags then refuses any file whose log times are not in
file order ("Unindexed MCAP messages are not in timestamp order"), which is normal as soon as two
topics are recorded (the executor does not take messages in receive order). An uncompressed chunk,
closed by the per-message `flush()`, costs ~100 bytes and keeps the file indexed.

Layout (rosbag2 conventions, as rosbag2_storage_mcap writes them)::

    <bag>/metadata.yaml            rosbag2_bagfile_information v9, written on clean close / by recover
    <bag>/<bag>_0.mcap, _1.mcap …  segments, split by size and/or time
    <bag>/audit_chain.jsonl        the tamper-evidence chain (see hashchain.py)

Each segment is self-contained (its own schemas and channels) with profile `ros2`, `ros2msg` schemas
from the rosbags Jazzy typestore, channel metadata `offered_qos_profiles` + `topic_type_hash`,
log_time = receive time and publish_time = source time. The MCAP `sequence` field carries the chain index
(mod 2**32). At segment close an MCAP metadata record `audit_chain` stores the chain head.

No rclpy here: the node hands over bytes, times and `rosbags.interfaces.Qos` profiles.
"""
from __future__ import annotations

import errno
import io
import os
import struct
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
from mcap.reader import FOOTER_SIZE
from mcap.records import Channel, ChunkIndex, Footer, Schema, Statistics, SummaryOffset
from mcap.stream_reader import MAGIC_SIZE, StreamReader
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer
from rosbags.interfaces import Qos
from rosbags.rosbag2.metadata import dump_qos_v9, parse_qos
from rosbags.typesys import Stores, get_typestore
from ruamel.yaml import YAML

from .hashchain import ChainWriter
from .segments import segment_paths

LIBRARY = "glyco_guard.audit_recorder"
CHAIN_METADATA_NAME = "audit_chain"
TYPESTORE = get_typestore(Stores.ROS2_JAZZY)


def new_writer(f, index_dir: Path | None = None) -> Writer:
    """An MCAP writer whose every `flush()` closes an uncompressed, indexed chunk of messages.

    `index_dir`: keep the chunk indexes in a temporary file there, not in memory (`_SpilledIndexes`)."""
    writer = Writer(f, use_chunking=True, chunk_size=2**62, compression=CompressionType.NONE)
    if index_dir is not None:
        writer._Writer__chunk_indices = _SpilledIndexes(index_dir)   # mcap 1.6.0 (requirements.txt)
    writer.start(profile="ros2", library=LIBRARY)
    return writer


class _SpilledIndexes:
    """The MCAP writer's list of chunk indexes, kept in an unlinked temporary file instead of memory.

    Why: one chunk per message (`new_writer`) makes mcap's Writer hold one ChunkIndex object per
    message until `finish()` writes them into the summary: ~530 B of RSS per message, +4.8 MB per
    1000 lockstep samples in the recorder (bench/soak.py). Here each is serialised (~90 B) to a
    temporary file (unlinked at once, so a crash leaves nothing: `bag recover` rebuilds the
    indexes from the data) and read back when `finish()` iterates over them."""

    def __init__(self, directory: Path) -> None:
        self._file = tempfile.TemporaryFile(dir=directory)
        self._count = 0

    def append(self, index: ChunkIndex) -> None:
        builder = RecordBuilder()
        index.write(builder)
        self._file.write(builder.end())
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self):
        self._file.seek(0)
        for _ in range(self._count):
            _opcode, length = struct.unpack("<BQ", self._file.read(9))
            yield ChunkIndex.read(ReadDataStream(io.BytesIO(self._file.read(length))))
        self._file.seek(0, io.SEEK_END)

    def close(self) -> None:
        self._file.close()


def qos_yaml(profiles: Sequence[Qos]) -> str:
    """`offered_qos_profiles` as the YAML string rosbag2 stores in MCAP channel metadata."""
    stream = io.StringIO()
    _yaml().dump(dump_qos_v9(list(profiles)), stream)
    return stream.getvalue()


def _yaml() -> YAML:
    yaml = YAML(typ="safe")
    yaml.default_flow_style = False
    yaml.width = 4096  # keep digests on one line
    return yaml


@dataclass
class _Segment:
    path: Path
    file: io.BufferedWriter
    writer: Writer
    opened_at_ns: int
    first_chain_index: int
    channels: dict[str, int] = field(default_factory=dict)
    schemas: dict[str, int] = field(default_factory=dict)


@dataclass
class _Topic:
    msgtype: str
    offered_qos: list[Qos]
    count: int = 0


class BagWriter:
    """Append-only, crash-tolerant writer of one rosbag2 bag directory.

    `write()` returns only after the message and its chain entry are flushed to the kernel, so a process
    crash loses at most the message being written; both files are fsynced every `fsync_interval_s`
    (0 = after every message), at segment rollover and at close (see the module docstring for the
    OS-crash contract). `close()` finalises the current segment and writes `metadata.yaml`. Call
    `add_topic()` before the first `write()` on a topic.

    `segment_max_bytes` / `segment_max_seconds` (0 = no limit) start a new segment when either is reached.
    `hmac_key` switches the chain from plain SHA-256 to HMAC-SHA256 (see hashchain.py).
    `fail_after` is fault injection for tests: every `write()` after that many messages raises OSError.
    """

    def __init__(self, bag_dir: str | os.PathLike, *, segment_max_bytes: int = 0,
                 segment_max_seconds: float = 0.0, hmac_key: bytes | None = None,
                 fsync: bool = True, fsync_interval_s: float = 0.5,
                 fail_after: int | None = None) -> None:
        self.bag_dir = Path(bag_dir)
        if self.bag_dir.exists() and (segment_paths(self.bag_dir)
                                      or (self.bag_dir / "metadata.yaml").exists()):
            raise FileExistsError(errno.EEXIST, "bag already exists, not overwriting", str(self.bag_dir))
        self.bag_dir.mkdir(parents=True, exist_ok=True)
        self.segment_max_bytes = segment_max_bytes
        self.segment_max_seconds = segment_max_seconds
        if fsync_interval_s < 0:
            raise ValueError(f"fsync_interval_s must be >= 0, not {fsync_interval_s}")
        self._fsync = fsync
        self.fsync_interval_s = fsync_interval_s
        self._last_fsync = time.monotonic()
        self._dirty = False  # written since the last fsync
        self._fail_after = fail_after
        self._topics: dict[str, _Topic] = {}
        self._segment_index = -1
        self._segment: _Segment | None = None
        self.message_count = 0
        self.bytes_written = 0
        self.chain = ChainWriter(self.bag_dir, hmac_key=hmac_key, fsync=fsync,
                                 fsync_interval_s=fsync_interval_s)
        self._open_segment()

    # -- public API -------------------------------------------------------------------------------
    @property
    def segment_path(self) -> Path:
        """The segment currently written."""
        assert self._segment is not None
        return self._segment.path

    @property
    def topic_counts(self) -> dict[str, int]:
        return {name: t.count for name, t in self._topics.items()}

    def add_topic(self, topic: str, msgtype: str, offered_qos: Sequence[Qos] = ()) -> None:
        """Declare a topic; `msgtype` like 'std_msgs/msg/Float64' must be in the Jazzy typestore."""
        if topic in self._topics:
            raise ValueError(f"topic {topic!r} already added")
        if msgtype not in TYPESTORE.fielddefs:
            raise KeyError(f"{msgtype!r} is not a standard Jazzy message type")
        self._topics[topic] = _Topic(msgtype, list(offered_qos))

    @property
    def fsync_due(self) -> bool:
        """True when the next write (or `sync_if_due`) must fsync both files."""
        return self._fsync and time.monotonic() - self._last_fsync >= self.fsync_interval_s

    def write(self, topic: str, data: bytes, log_time_ns: int, publish_time_ns: int,
              flush: bool = True) -> str:
        """Write one CDR-serialised message (flushed, unless `flush=False`: then the caller calls
        `flush()` after its batch; fsynced when due); returns the new chain head."""
        if self._fail_after is not None and self.message_count >= self._fail_after:
            raise OSError(errno.EIO, f"injected write failure after {self._fail_after} messages",
                          str(self.segment_path))
        self._maybe_rotate(log_time_ns)
        seg = self._segment
        assert seg is not None
        channel_id = seg.channels.get(topic) or self._register(seg, topic)
        index = self.chain.count
        seg.writer.add_message(channel_id, log_time=log_time_ns, data=data,
                               publish_time=publish_time_ns, sequence=index % 2**32)
        due = self.fsync_due
        if flush or due:
            self._sync(seg, fsync=due)  # segment first: the chain is never ahead of the bag
        head = self.chain.append(topic=topic, data=data, log_time=log_time_ns,
                                 publish_time=publish_time_ns, segment=seg.path.name, sync=due,
                                 flush=flush or due)
        if due:
            self._last_fsync, self._dirty = time.monotonic(), False
        else:
            self._dirty = True
        self._topics[topic].count += 1
        self.message_count += 1
        self.bytes_written += len(data)
        return head

    def flush(self) -> None:
        """Hand what `write(..., flush=False)` buffered to the kernel: segment first, then chain."""
        if self._segment is not None:
            self._sync(self._segment, fsync=False)
        self.chain.flush()

    def sync_if_due(self) -> bool:
        """fsync both files if `fsync_interval_s` has passed since the last fsync; True if it did.

        For a periodic timer, so the OS-crash window stays bounded while no message arrives."""
        if not (self._dirty and self.fsync_due) or self._segment is None:
            return False
        self.sync()
        return True

    def sync(self) -> None:
        """fsync the current segment, then the chain, now (unless `fsync=False`)."""
        if self._segment is not None:
            self._sync(self._segment)
        self.chain.sync()
        self._last_fsync, self._dirty = time.monotonic(), False

    def close(self, custom_data: dict[str, str] | None = None) -> str:
        """Finalise the current segment, write metadata.yaml (with `custom_data` added to the
        chain's entries); returns the chain head digest."""
        if self._segment is not None:
            self._close_segment()
        self.chain.close()
        write_metadata(self.bag_dir, custom_data={**(custom_data or {}),
                                                  "audit_chain_head": self.chain.head,
                                                  "audit_chain_records": str(self.chain.count)})
        return self.chain.head

    # -- segments ---------------------------------------------------------------------------------
    def _maybe_rotate(self, now_ns: int) -> None:
        seg = self._segment
        assert seg is not None
        too_big = self.segment_max_bytes > 0 and seg.file.tell() >= self.segment_max_bytes
        too_old = (self.segment_max_seconds > 0
                   and now_ns - seg.opened_at_ns >= self.segment_max_seconds * 1e9)
        if (too_big or too_old) and seg.channels:
            self._close_segment()
            self._open_segment()

    def _open_segment(self) -> None:
        self._segment_index += 1
        path = self.bag_dir / f"{self.bag_dir.name}_{self._segment_index}.mcap"
        f = open(path, "xb")
        writer = new_writer(f, index_dir=self.bag_dir)
        self._segment = _Segment(path, f, writer, time.time_ns(), self.chain.count)
        self._sync(self._segment)
        _fsync_dir(self.bag_dir)

    def _close_segment(self) -> None:
        seg = self._segment
        assert seg is not None
        seg.writer.add_metadata(CHAIN_METADATA_NAME, {
            "first_index": str(seg.first_chain_index),
            "count": str(self.chain.count - seg.first_chain_index),
            "head": self.chain.head})
        seg.writer.finish()
        self._sync(seg)
        seg.file.close()
        seg.writer._Writer__chunk_indices.close()
        self._segment = None
        self.chain.sync()
        self._last_fsync, self._dirty = time.monotonic(), False

    def _register(self, seg: _Segment, topic: str) -> int:
        info = self._topics.get(topic)
        if info is None:
            raise KeyError(f"topic {topic!r} was not added")
        schema_id = seg.schemas.get(info.msgtype)
        if schema_id is None:
            msgdef, _ = TYPESTORE.generate_msgdef(info.msgtype, ros_version=2)
            schema_id = seg.writer.register_schema(info.msgtype, "ros2msg", msgdef.encode())
            seg.schemas[info.msgtype] = schema_id
        channel_id = seg.writer.register_channel(topic, "cdr", schema_id, metadata={
            "offered_qos_profiles": qos_yaml(info.offered_qos),
            "topic_type_hash": TYPESTORE.hash_rihs01(info.msgtype)})
        seg.channels[topic] = channel_id
        return channel_id

    def _sync(self, seg: _Segment, fsync: bool = True) -> None:
        seg.writer.flush()
        if fsync and self._fsync:
            os.fsync(seg.file.fileno())


def _fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def read_metadata(bag_dir: str | os.PathLike) -> dict:
    """`rosbag2_bagfile_information` of a finalised bag's metadata.yaml (OSError if it has none)."""
    text = (Path(bag_dir) / "metadata.yaml").read_text()
    return YAML(typ="safe").load(text)["rosbag2_bagfile_information"]


def segment_summary(f) -> Summary:
    """A finalised segment's statistics, channels and schemas, without its chunk indexes.

    Why not `SeekingReader.get_summary()`: it parses every chunk index into an object, one per
    message here (`new_writer`): a 50,000-sample bag's ~450,000 took the recorder from 88 to 344 MB
    at close (bench/soak.py). The summary offsets lead to the three groups needed; without them
    the summary is streamed and the chunk indexes skipped."""
    f.seek(-(FOOTER_SIZE + MAGIC_SIZE), io.SEEK_END)
    footer = next(StreamReader(f, skip_magic=True).records)
    summary = Summary()
    if not isinstance(footer, Footer) or footer.summary_start == 0:
        raise McapError(f"{getattr(f, 'name', 'segment')}: no MCAP summary (not finalised)")
    if footer.summary_offset_start:
        f.seek(footer.summary_offset_start)
        wanted = [r for r in StreamReader(f, skip_magic=True).records if isinstance(r, SummaryOffset)
                  and r.group_opcode in (Opcode.STATISTICS, Opcode.CHANNEL, Opcode.SCHEMA)]
        groups = []
        for group in wanted:
            f.seek(group.group_start)
            groups.append(io.BytesIO(f.read(group.group_length)))
    else:
        f.seek(footer.summary_start)
        groups = [f]
    for stream in groups:
        try:
            for record in StreamReader(stream, skip_magic=True).records:
                if isinstance(record, Statistics):
                    summary.statistics = record
                elif isinstance(record, Schema):
                    summary.schemas[record.id] = record
                elif isinstance(record, Channel):
                    summary.channels[record.id] = record
        except EndOfFile:           # the end of a group
            pass
    return summary


def write_metadata(bag_dir: Path, custom_data: dict[str, str] | None = None) -> dict:
    """(Re)build `metadata.yaml` from the finalised segments' MCAP summaries; returns its content."""
    bag_dir = Path(bag_dir)
    topics: dict[str, dict] = {}
    files = []
    start_all, end_all, total = None, None, 0
    for path in segment_paths(bag_dir):
        with open(path, "rb") as f:
            summary = segment_summary(f)
        stats = summary.statistics
        count = stats.message_count if stats else 0
        start, end = (stats.message_start_time, stats.message_end_time) if count else (0, 0)
        for cid, channel in summary.channels.items():
            schema = summary.schemas[channel.schema_id]
            entry = topics.setdefault(channel.topic, {
                "topic_metadata": {
                    "name": channel.topic, "type": schema.name, "serialization_format": "cdr",
                    "offered_qos_profiles": dump_qos_v9(
                        parse_qos(channel.metadata.get("offered_qos_profiles", ""))),
                    "type_description_hash": channel.metadata.get("topic_type_hash", "")},
                "message_count": 0})
            entry["message_count"] += stats.channel_message_counts.get(cid, 0) if stats else 0
        files.append({"path": path.name, "starting_time": {"nanoseconds_since_epoch": start},
                      "duration": {"nanoseconds": end - start}, "message_count": count})
        if count:
            start_all = start if start_all is None else min(start_all, start)
            end_all = end if end_all is None else max(end_all, end)
            total += count
    info = {
        "version": 9,
        "storage_identifier": "mcap",
        "relative_file_paths": [f["path"] for f in files],
        "duration": {"nanoseconds": (end_all - start_all) if total else 0},
        "starting_time": {"nanoseconds_since_epoch": start_all or 0},
        "message_count": total,
        "topics_with_message_count": list(topics.values()),
        "compression_format": "",
        "compression_mode": "",
        "files": files,
        "custom_data": custom_data or {},
        "ros_distro": "jazzy",
    }
    tmp = bag_dir / "metadata.yaml.tmp"
    with open(tmp, "w", encoding="utf8") as f:
        _yaml().dump({"rosbag2_bagfile_information": info}, f)
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, bag_dir / "metadata.yaml")
    return info
