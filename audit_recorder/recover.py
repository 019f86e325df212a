"""Finalise a bag left behind by a killed recorder (the job `ros2 bag reindex` does for rosbag2).

Every segment without a valid MCAP footer is streamed record by record (`segments.iter_segment`, which
stops at a truncated last record) and copied into a new, finalised MCAP file that then atomically
replaces it. Every complete message is kept, with its log/publish times and sequence number, so the
hash chain still verifies. A torn last line of the chain file is cut, and messages that reached the
bag but not the chain (the crash fell between the two fsyncs: at most one) are chained and marked
`recovered`.
Finally metadata.yaml is rebuilt from all segments.
"""
from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

from . import hashchain
from .bag_writer import new_writer, write_metadata
from .segments import SegmentScan, is_finalised, iter_segment, segment_paths


@dataclass
class RecoverReport:
    segments_rewritten: list[str] = field(default_factory=list)
    messages_kept: int = 0
    truncated_tails: list[str] = field(default_factory=list)
    chained_by_recover: int = 0
    chain_head: str = ""

    def summary(self) -> str:
        lines = [f"rewrote {len(self.segments_rewritten)} unfinalised segment(s): "
                 f"{', '.join(self.segments_rewritten) or '-'}; kept {self.messages_kept} message(s)"]
        lines += [f"  dropped incomplete tail: {t}" for t in self.truncated_tails]
        if self.chained_by_recover:
            lines.append(f"chained {self.chained_by_recover} message(s) written just before the crash "
                         "(marked recovered)")
        lines.append(f"chain head {self.chain_head}")
        return "\n".join(lines)


def finalise_segment(path: Path) -> tuple[int, str]:
    """Copy the complete messages of an unfinalised segment into a finalised one in place.

    Returns (messages kept, why the copy stopped before a footer, or "").
    """
    tmp = path.with_name(path.name + ".recovering")
    scan = SegmentScan()
    kept = 0
    with open(tmp, "wb") as f:
        writer = new_writer(f)
        schema_ids: dict[int, int] = {}
        channel_ids: dict[int, int] = {}
        for channel, msg in iter_segment(path, scan):
            if channel.id not in channel_ids:
                if channel.schema_id not in schema_ids:
                    s = scan.schemas[channel.schema_id]
                    schema_ids[channel.schema_id] = writer.register_schema(s.name, s.encoding, s.data)
                channel_ids[channel.id] = writer.register_channel(
                    channel.topic, channel.message_encoding, schema_ids[channel.schema_id],
                    dict(channel.metadata))
            writer.add_message(channel_ids[channel.id], log_time=msg.log_time, data=msg.data,
                               publish_time=msg.publish_time, sequence=msg.sequence)
            kept += 1
        for meta in scan.metadata:
            writer.add_metadata(meta.name, dict(meta.metadata))
        writer.finish()
        f.flush()
        os.fsync(f.fileno())
    os.replace(tmp, path)
    return kept, scan.error


def _cut_torn_chain_line(bag_dir: Path) -> None:
    path = bag_dir / hashchain.CHAIN_FILE
    data = path.read_bytes()
    if data and not data.endswith(b"\n"):
        with open(path, "r+b") as f:
            f.truncate(data.rfind(b"\n") + 1)
            os.fsync(f.fileno())


def recover(bag_dir: str | os.PathLike, *, key: bytes | None = None) -> RecoverReport:
    """Make a killed recorder's bag readable and verifiable again; safe to run on a clean bag."""
    bag_dir = Path(bag_dir)
    if not segment_paths(bag_dir):
        raise FileNotFoundError(f"no <name>_<n>.mcap segments in {bag_dir}")
    report = RecoverReport()
    for path in segment_paths(bag_dir):
        if not is_finalised(path):
            kept, why = finalise_segment(path)
            report.segments_rewritten.append(path.name)
            report.messages_kept += kept
            if why:
                report.truncated_tails.append(f"{path.name}: {why}")
    _cut_torn_chain_line(bag_dir)
    header, chain, _ = hashchain.read_chain(bag_dir)
    unattested = list(hashchain.observe(bag_dir))[len(chain):]
    if len(unattested) == 1:  # a crash leaves at most one; more is for verify to report
        hashchain.append_entries(bag_dir, unattested, key)
        report.chained_by_recover = 1
    _, chain, _ = hashchain.read_chain(bag_dir)
    report.chain_head = chain[-1]["digest"] if chain else header["genesis"]
    custom = {"audit_chain_head": report.chain_head, "audit_chain_records": str(len(chain))}
    if report.segments_rewritten or report.chained_by_recover:
        custom["recovered"] = "true"
    write_metadata(bag_dir, custom_data=custom)
    return report
