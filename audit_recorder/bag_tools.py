"""Read-side bag tools: a summary (`info`) and a CSV export for spreadsheets (`export_csv`).

`info` opens the bag exactly as a rosbag2 user's tool would (rosbags `AnyReader` on metadata.yaml), so
it doubles as a compatibility check. `export_csv` streams the segments and deserialises each message
with the rosbags Jazzy typestore into one long CSV (one row per leaf field), which keeps every topic in
one file whatever its message shape; pivot on `topic`/`field` in the spreadsheet.
"""
from __future__ import annotations

import csv
import dataclasses
import os
from datetime import datetime, timezone
from pathlib import Path
from typing import Any, Iterator

from rosbags.highlevel import AnyReader
from .bag_writer import TYPESTORE, read_metadata
from .completeness import LOST_BY_TOPIC_KEY, LOST_TOTAL_KEY
from .segments import SegmentScan, iter_segment, segment_paths


def _iso(ns: int) -> str:
    return datetime.fromtimestamp(ns / 1e9, tz=timezone.utc).isoformat(timespec="milliseconds")


def info(bag_dir: str | os.PathLike) -> str:
    """Human-readable summary: files, time span, and per topic its type, count and QoS."""
    bag_dir = Path(bag_dir)
    if not (bag_dir / "metadata.yaml").exists():
        raise FileNotFoundError(f"{bag_dir}/metadata.yaml is missing: the recorder did not close "
                                f"cleanly; run `bag recover {bag_dir}` first")
    meta = read_metadata(bag_dir)
    with AnyReader([bag_dir], default_typestore=TYPESTORE) as reader:
        lines = [f"bag:      {bag_dir}",
                 f"files:    {', '.join(meta['relative_file_paths'])}",
                 f"messages: {reader.message_count}"]
        if reader.message_count:
            lines += [f"start:    {_iso(reader.start_time)} ({reader.start_time} ns)",
                      f"end:      {_iso(reader.end_time)} ({reader.end_time} ns)",
                      f"duration: {reader.duration / 1e9:.3f} s"]
        custom = meta.get("custom_data") or {}
        if "audit_chain_head" in custom:
            lines.append(f"chain:    {custom['audit_chain_records']} records, "
                         f"head {custom['audit_chain_head']}"
                         + (" (bag was recovered)" if custom.get("recovered") else ""))
        if LOST_TOTAL_KEY in custom:
            lines.append(f"lost:     {custom[LOST_TOTAL_KEY]} before recording (publisher sequence "
                         f"gaps: {custom[LOST_BY_TOPIC_KEY]})")
        lines.append("topics:")
        width = max((len(c.topic) for c in reader.connections), default=0)
        for c in sorted(reader.connections, key=lambda c: c.topic):
            qos = c.ext.offered_qos_profiles
            qos_text = ", ".join(f"{q.reliability.name.lower()}/{q.durability.name.lower()}"
                                 for q in qos) or "-"
            lines.append(f"  {c.topic:<{width}}  {c.msgtype}  count {c.msgcount}  qos {qos_text}")
    return "\n".join(lines)


def _flatten(value: Any, prefix: str = "") -> Iterator[tuple[str, Any]]:
    if dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            yield from _flatten(getattr(value, f.name), f"{prefix}.{f.name}" if prefix else f.name)
    elif isinstance(value, (list, tuple)) or getattr(value, "ndim", 0) == 1:
        for i, item in enumerate(value):
            yield from _flatten(item, f"{prefix}.{i}")
    else:
        yield prefix, value.item() if hasattr(value, "item") else value


def export_csv(bag_dir: str | os.PathLike, out: str | os.PathLike) -> int:
    """Write every message's leaf fields to `out`; returns the number of messages exported.

    Columns: index, topic, type, log_time_ns, publish_time_ns, log_time_iso, field, value. Reads
    unfinalised segments too (up to their last complete message).
    """
    n = 0
    with open(out, "w", newline="", encoding="utf8") as f:
        w = csv.writer(f)
        w.writerow(["index", "topic", "type", "log_time_ns", "publish_time_ns", "log_time_iso",
                    "field", "value"])
        for path in segment_paths(Path(bag_dir)):
            scan = SegmentScan()
            for channel, msg in iter_segment(path, scan):
                msgtype = scan.schemas[channel.schema_id].name
                decoded = TYPESTORE.deserialize_cdr(msg.data, msgtype)
                for name, value in _flatten(decoded):
                    w.writerow([n, channel.topic, msgtype, msg.log_time, msg.publish_time,
                                _iso(msg.log_time), name, value])
                n += 1
    return n
