"""Reading a bag's MCAP segments in file order, tolerant of a crash-truncated tail.

Shared by recover, verify, info and export. Plain Python (no rclpy).
"""
from __future__ import annotations

import re
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.exceptions import EndOfFile, McapError
from mcap.reader import SeekingReader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

_SEGMENT_RE = re.compile(r"_(\d+)\.mcap$")


def segment_paths(bag_dir: Path) -> list[Path]:
    """The bag's `<name>_<n>.mcap` segments in index order, whatever the folder is called now.

    A bag must stay verifiable after it is copied or renamed (archives, evidence folders), so the
    folder's name is not used: every `*_<n>.mcap` in the folder is a segment. Reading every such
    file (rather than a list kept in metadata.yaml, which a tamperer could edit too) means a segment
    slipped into the folder is read, and `bag verify` reports its messages as inserted."""
    found = [(int(m.group(1)), p.name, p) for p in Path(bag_dir).glob("*.mcap")
             if (m := _SEGMENT_RE.search(p.name))]
    return [p for _, _, p in sorted(found)]


@dataclass
class SegmentScan:
    """What a sequential read of one segment found; `complete` is False for an unfinalised file."""

    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)
    metadata: list[Metadata] = field(default_factory=list)
    complete: bool = False
    error: str = ""


def iter_segment(path: Path, scan: SegmentScan) -> Iterator[tuple[Channel, Message]]:
    """Yield (channel, message) in file order, stopping cleanly at a truncated tail.

    Works on finalised and unfinalised (killed) segments alike: it streams records and stops at the
    first incomplete one, recording why in `scan.error`. `scan.complete` tells whether the footer was
    reached.
    """
    with open(path, "rb") as f:
        try:
            for record in StreamReader(f, record_size_limit=2**31).records:
                if isinstance(record, Schema):
                    scan.schemas[record.id] = record
                elif isinstance(record, Channel):
                    scan.channels[record.id] = record
                elif isinstance(record, Metadata):
                    scan.metadata.append(record)
                elif isinstance(record, Message):
                    yield scan.channels[record.channel_id], record
            scan.complete = True
        except (EndOfFile, McapError, struct.error, KeyError, ValueError) as exc:
            scan.error = f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


def is_finalised(path: Path) -> bool:
    """True if the segment has a valid footer and summary (i.e. was closed cleanly)."""
    try:
        with open(path, "rb") as f:
            return SeekingReader(f).get_summary() is not None
    except Exception:  # noqa: BLE001 - any parse failure of the footer means "not finalised"
        return False
