"""Read-side bag tools: a summary (`info`) and CSV exports for spreadsheets (`export_csv`, `export_wide`).

`info` opens the bag exactly as a rosbag2 user's tool would (rosbags `AnyReader` on metadata.yaml), so
it doubles as a compatibility check. Both exports stream the segments (unfinalised ones too, up to
their last complete message) and deserialise each message with the rosbags Jazzy typestore. `long`
(`export_csv`): one row per leaf field of every message, every topic in one file whatever its shape.
`wide` (`export_wide`): one row per sample, the loop's record side by side with typed values
(EXPORT_HELP says what each column is; `glyco-guard bag export --help` prints it).
"""
from __future__ import annotations

import csv
import dataclasses
import json
import math
import os
import re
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
    """(field path, value) of every leaf; rosbags' own `__msgtype__` field is left out (the row's
    `type` says it, and a nested message's type is in its schema)."""
    if dataclasses.is_dataclass(value):
        for f in dataclasses.fields(value):
            if f.name != "__msgtype__":
                yield from _flatten(getattr(value, f.name),
                                    f"{prefix}.{f.name}" if prefix else f.name)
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


EXPORT_HELP = """\
formats:
  long (default)  one row per leaf field of every message, every topic:
                  index, topic, type, log_time_ns, publish_time_ns, log_time_iso, field, value
                  (index = the message's position in the bag; pivot on topic/field)
  wide            one row per sample k of the loop, columns:
                  sample, plant_time_s (the measurement's header stamp), t_min,
                  recorded_at (when the recorder received measurement k, UTC),
                  q_glc, p_g0 (measurement k), u_desired (the controller's answer the filter
                  used for k), u_applied (the filter's certified input for k, its u_applied
                  message), plant_input and input_source (what the plant applied over k..k+1,
                  from measurement k+1: certified | plan | hold | safe), theta (the margin in
                  force for k), fallback, fallback_step, certified, modified, failure,
                  input_flags, solver_status, delta_u, max_slack, solve_ms, total_ms (the
                  filter's record of k), adaptor_theta, adaptor_phase (the adaptor's record),
                  then every other entry: measurement.<name> (e.g. mu, x.Glc), filter.<key>,
                  adaptor.<key>, plan.<i> (the certified plan after u_applied)
                  values typed: numbers as numbers (nan/inf kept), true/false, lists and maps
                  as JSON text; empty = not in the bag (a sample without that record); a
                  record recorded twice for one sample: the later one
"""

INPUT_SOURCES = ("certified", "plan", "hold", "safe")   # glyco_ros/measurement_msg.py (no rclpy here)
# leading columns of the wide table, then the rest by prefix in order of first appearance
WIDE_LEAD = ("sample", "plant_time_s", "t_min", "recorded_at", "q_glc", "p_g0", "u_desired",
             "u_applied", "plant_input", "input_source", "theta", "fallback", "fallback_step",
             "certified", "modified", "failure", "input_flags", "solver_status", "delta_u",
             "max_slack", "solve_ms", "total_ms", "adaptor_theta", "adaptor_phase")
_FILTER_LEAD = {"u_d": "u_desired", "theta": "theta"} | {k: k for k in WIDE_LEAD[11:22]}
_FILTER_SKIP = {"sample", "u_applied"}     # the row's key; u_applied: the filter's message's own
_MEASUREMENT_SKIP = {"sample", "t_min", "q_glc", "p_g0", "u_applied", "input_source"}
_INT = re.compile(r"[+-]?[0-9]+")


def typed(text: str):
    """A status value (text on the wire) as the value it is: int, float (nan/inf too), bool, None
    for "None" or empty, else the text (a JSON list or map stays its text)."""
    if text in ("", "None"):
        return None
    if text in ("True", "False"):
        return text == "True"
    if _INT.fullmatch(text):
        return int(text)
    try:
        return float(text)
    except ValueError:
        return text


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        return repr(value) if math.isfinite(value) else ("inf" if value > 0 else "-inf")
    if isinstance(value, (list, dict)):
        return json.dumps(value)
    return str(value)


_ROLES = {"/measurement": "measurement", "/u_applied": "u_applied",
          "/safety_filter/status": "filter", "/margin_adaptor/status": "adaptor"}


def _loop_messages(bag_dir: Path) -> list[tuple[str, str, bytes, int]]:
    """(role, msgtype, CDR, log time) of the loop's four per-sample topics, in file order; the
    loop's namespace is the one whose `measurement` the bag holds (exactly one)."""
    paths = segment_paths(bag_dir)
    if not paths:
        raise FileNotFoundError(f"{bag_dir}: no bag segments (*.mcap)")
    found, topics = [], set()
    for path in paths:
        scan = SegmentScan()
        for channel, msg in iter_segment(path, scan):
            topics.add(channel.topic)
            for suffix, role in _ROLES.items():
                if channel.topic.endswith(suffix):
                    found.append((channel.topic[:-len(suffix)], role,
                                  scan.schemas[channel.schema_id].name, msg.data, msg.log_time))
                    break
    spaces = sorted({t[:-len("/measurement")] for t in topics if t.endswith("/measurement")})
    if len(spaces) != 1:
        raise ValueError(f"{bag_dir}: a wide export needs the bag of one loop: measurement topics "
                         f"{[ns + '/measurement' for ns in spaces]}")
    return [(role, msgtype, data, t) for ns, role, msgtype, data, t in found if ns == spaces[0]]


def wide_rows(bag_dir: str | os.PathLike) -> tuple[list[str], list[dict]]:
    """(columns, rows) of the wide table: one row per sample, as EXPORT_HELP describes."""
    rows: dict[int, dict] = {}
    extra: dict[str, None] = {}          # further columns, in order of first appearance

    def row(k: int) -> dict:
        return rows.setdefault(k, {"sample": k})

    def put(r: dict, column: str, value) -> None:
        r[column] = value
        if column not in WIDE_LEAD:
            extra.setdefault(column, None)

    sources: dict[int, tuple[float, float]] = {}   # sample k -> (u, source) the plant applied for k-1
    for role, msgtype, data, log_time in _loop_messages(Path(bag_dir)):
        decoded = TYPESTORE.deserialize_cdr(data, msgtype)
        if role in ("measurement", "u_applied"):
            values = dict(zip(decoded.name, (float(v) for v in decoded.position)))
            if not math.isfinite(values.get("sample", math.nan)):
                continue
            r = row(int(values["sample"]))
            if role == "u_applied":
                put(r, "u_applied", values.get("u_applied"))
                for name, v in values.items():
                    if name.startswith("plan."):
                        put(r, name, v)
                continue
            stamp = decoded.header.stamp
            put(r, "plant_time_s", stamp.sec + stamp.nanosec * 1e-9)
            put(r, "recorded_at", _iso(log_time))
            for name in ("t_min", "q_glc", "p_g0"):
                put(r, name, values.get(name))
            for name, v in values.items():
                if name not in _MEASUREMENT_SKIP:
                    put(r, f"measurement.{name}", v)
            sources[r["sample"]] = (values.get("u_applied"), values.get("input_source"))
            continue
        values = {kv.key: typed(kv.value) for kv in decoded.values}
        k = values.get("sample")
        if not isinstance(k, int):
            continue
        r = row(k)
        for key, v in values.items():
            if role == "adaptor":
                if key != "sample":
                    put(r, {"theta": "adaptor_theta", "phase": "adaptor_phase"}.get(
                        key, f"adaptor.{key}"), v)
            elif key not in _FILTER_SKIP:
                put(r, _FILTER_LEAD.get(key, f"filter.{key}"), v)
    for k, r in rows.items():            # what the plant applied for k: measurement k+1 says
        u, src = sources.get(k + 1, (None, None))
        r["plant_input"] = u
        r["input_source"] = INPUT_SOURCES[int(src)] if src is not None and \
            0 <= src < len(INPUT_SOURCES) else None
    return list(WIDE_LEAD) + list(extra), [rows[k] for k in sorted(rows)]


def export_wide(bag_dir: str | os.PathLike, out: str | os.PathLike) -> int:
    """Write the wide table (one row per sample) to `out`; returns the number of rows."""
    columns, rows = wide_rows(bag_dir)
    with open(out, "w", newline="", encoding="utf8") as f:
        w = csv.writer(f)
        w.writerow(columns)
        for r in rows:
            w.writerow([_cell(r.get(c)) for c in columns])
    return len(rows)
