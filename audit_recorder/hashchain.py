"""Tamper evidence for audit bags: a SHA-256 hash chain over every recorded message.

For record i (0, 1, … in write order across all segments)::

    digest_i = H(digest_{i-1} || u64 i || u32 len(topic) || topic || i64 log_time || i64 publish_time
                 || SHA-256(data))            with digest_{-1} = the random `genesis` of the chain

H is SHA-256, or HMAC-SHA256 with a secret key when one is configured. The chain lives next to the
segments in `<bag>/audit_chain.jsonl`: a header line, then one JSON line per record, appended and
flushed right after the MCAP record, so after a process crash it is at most one record behind the bag
(fsynced every `fsync_interval_s`; see bag_writer.py for the OS-crash contract).

What `verify()` proves, and what it does not (the attack model):

* Anyone who changes, deletes or inserts a message in an .mcap file without also fixing the chain is
  caught at the first affected record (`verify` names its index, topic and time).
* Editing only the chain file is caught too: each line's digest is recomputed from its fields.
* An attacker who can write *both* files can rewrite the bag and recompute a consistent plain SHA-256
  chain. The chain alone is then only as good as its anchors: the recorder publishes the current head on
  `/diagnostics` every second (so it lands in other logs, and in this bag) and prints it at close;
  segments also carry it in an MCAP `audit_chain` metadata record. `verify --expect-head HEX`
  checks the bag against a head that was written down elsewhere (e.g. a batch record, an e-signature).
* With an HMAC key (kept outside the bag, e.g. a file only the recorder service can read), a consistent
  chain cannot be recomputed without the key; verifying then needs the key too.
* Truncating the newest records from both files is only detectable against an anchor.
"""
from __future__ import annotations

import functools
import hashlib
import hmac
import json
import os
import secrets
import struct
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from .segments import SegmentScan, iter_segment, segment_paths

CHAIN_FILE = "audit_chain.jsonl"
FORMAT = "glyco_guard.audit_chain/1"


def record_digest(prev_hex: str, index: int, topic: str, log_time: int, publish_time: int,
                  data_sha256_hex: str, key: bytes | None = None) -> str:
    """Digest of one record, chained to the previous digest (hex in, hex out)."""
    topic_b = topic.encode()
    payload = (bytes.fromhex(prev_hex) + struct.pack("<QI", index, len(topic_b)) + topic_b
               + struct.pack("<qq", log_time, publish_time) + bytes.fromhex(data_sha256_hex))
    if key is not None:
        return hmac.new(key, payload, hashlib.sha256).hexdigest()
    return hashlib.sha256(payload).hexdigest()


@functools.lru_cache(maxsize=1024)
def _json_str(text: str) -> str:
    return json.dumps(text)


class ChainWriter:
    """Appends chain entries to `<bag>/audit_chain.jsonl`, flushed per record.

    fsynced when an append finds `fsync_interval_s` passed since the last fsync (0 = every record),
    on `sync()` and at `close()`; never with `fsync=False`. The header line is fsynced at once.
    """

    def __init__(self, bag_dir: Path, hmac_key: bytes | None = None, fsync: bool = True,
                 fsync_interval_s: float = 0.5) -> None:
        if fsync_interval_s < 0:
            raise ValueError(f"fsync_interval_s must be >= 0, not {fsync_interval_s}")
        if hmac_key is not None and not hmac_key:
            # an empty key file would give a 'sha256' header over HMAC digests: a bag no one
            # could ever verify (docs/security.md, audit key)
            raise ValueError("empty HMAC key (is the key file empty?)")
        self.path = Path(bag_dir) / CHAIN_FILE
        self._key = hmac_key
        self._fsync = fsync
        self.fsync_interval_s = fsync_interval_s
        self._last_fsync = time.monotonic()
        self._file = open(self.path, "x", encoding="utf8")
        genesis = secrets.token_hex(32)
        self._append({"format": FORMAT, "algorithm": "hmac-sha256" if hmac_key else "sha256",
                      "genesis": genesis, "created_ns": time.time_ns()}, sync=True)
        self.head = genesis
        self.count = 0

    def append(self, *, topic: str, data: bytes, log_time: int, publish_time: int,
               segment: str, sync: bool | None = None, flush: bool = True) -> str:
        """Chain one message; returns the new head.

        `sync`: None = fsync if the interval is due, True = fsync now, False = flush only (the
        caller, e.g. BagWriter, keeps the schedule)."""
        data_sha = hashlib.sha256(data).hexdigest()
        digest = record_digest(self.head, self.count, topic, log_time, publish_time, data_sha,
                               self._key)
        # the line json.dumps(entry, separators=(",", ":")) gives, without its per-call cost (the
        # recorder's hot path: a flood is thousands of records per second)
        self._write_line(f'{{"i":{self.count},"segment":{_json_str(segment)},"topic":'
                         f'{_json_str(topic)},"log_time":{int(log_time)},"publish_time":'
                         f'{int(publish_time)},"data_sha256":"{data_sha}","digest":"{digest}"}}\n',
                         sync=sync, flush=flush)
        self.head = digest
        self.count += 1
        return digest

    def sync(self) -> None:
        """fsync the chain file now (unless `fsync=False`)."""
        if self._fsync and not self._file.closed:
            self._file.flush()
            os.fsync(self._file.fileno())
        self._last_fsync = time.monotonic()

    def close(self) -> None:
        if not self._file.closed:
            self.sync()
            self._file.close()

    def flush(self) -> None:
        if not self._file.closed:
            self._file.flush()

    def _append(self, entry: dict, sync: bool | None, flush: bool = True) -> None:
        self._write_line(json.dumps(entry, separators=(",", ":")) + "\n", sync, flush)

    def _write_line(self, line: str, sync: bool | None, flush: bool = True) -> None:
        self._file.write(line)
        if flush or sync:
            self._file.flush()
        if sync is None:
            sync = time.monotonic() - self._last_fsync >= self.fsync_interval_s
        if sync:
            self.sync()


@dataclass(frozen=True)
class Observed:
    """One message as found in the bag (what the chain must attest)."""

    topic: str
    log_time: int
    publish_time: int
    data_sha256: str
    sequence: int
    segment: str


@dataclass
class VerifyResult:
    ok: bool
    message: str
    records: int = 0
    head: str = ""
    failed_index: int | None = None
    failed_topic: str | None = None


def read_chain(bag_dir: Path) -> tuple[dict, list[dict], list[str]]:
    """(header, records, problems) from the chain file; a torn last line (crash) is not a problem."""
    lines = (Path(bag_dir) / CHAIN_FILE).read_text(encoding="utf8").split("\n")
    torn = lines.pop()  # "" when the file ends with a newline
    header, records, problems = {}, [], []
    for n, line in enumerate(lines):
        try:
            entry = json.loads(line)
        except json.JSONDecodeError:
            problems.append(f"chain file line {n + 1} is not valid JSON")
            continue
        if n == 0:
            header = entry
        elif "i" in entry:
            records.append(entry)
    if torn:
        problems.append("chain file ends with a torn line (run `bag recover`)")
    return header, records, problems


def final_head(bag_dir: str | os.PathLike) -> tuple[str, int]:
    """(head, records) as the chain file ends: what `verify --expect-head` will check.

    Reads only the header and the last complete line, so a run's summary can anchor the head of a
    long bag cheaply once the recorder has stopped (its 1 Hz diagnostics lag the last records)."""
    path = Path(bag_dir) / CHAIN_FILE
    with open(path, "rb") as f:
        header = json.loads(f.readline())
        f.seek(0, os.SEEK_END)
        size = f.tell()
        f.seek(max(0, size - 4096))
        lines = f.read().split(b"\n")
    complete = lines[:-1]  # the part after the last newline is a torn line or ""
    last = json.loads(complete[-1]) if complete else {}
    if "digest" in last:
        return last["digest"], int(last["i"]) + 1
    return header["genesis"], 0


def observe(bag_dir: Path) -> Iterator[Observed]:
    """Messages of all segments in write order."""
    for path in segment_paths(Path(bag_dir)):
        for channel, msg in iter_segment(path, SegmentScan()):
            yield Observed(channel.topic, msg.log_time, msg.publish_time,
                           hashlib.sha256(msg.data).hexdigest(), msg.sequence, path.name)


def _matches(o: Observed, c: dict) -> bool:
    return (o.topic == c["topic"] and o.log_time == c["log_time"]
            and o.publish_time == c["publish_time"] and o.data_sha256 == c["data_sha256"]
            and o.sequence == c["i"] % 2**32)


def _describe(c: dict | Observed, index: int) -> str:
    topic = c["topic"] if isinstance(c, dict) else c.topic
    log_time = c["log_time"] if isinstance(c, dict) else c.log_time
    return f"record {index} (topic {topic}, log_time {log_time} ns)"


def verify(bag_dir: str | os.PathLike, *, key: bytes | None = None,
           expect_head: str | None = None) -> VerifyResult:
    """Check bag against chain; reports the first altered, removed or inserted record."""
    bag_dir = Path(bag_dir)
    try:
        header, chain, problems = read_chain(bag_dir)
    except OSError as exc:
        return VerifyResult(False, f"FAIL: cannot read the chain: {exc}")
    if problems:
        return VerifyResult(False, f"FAIL: {problems[0]}")
    if (header.get("algorithm") == "hmac-sha256") != (key is not None):
        return VerifyResult(False, f"FAIL: chain algorithm is {header.get('algorithm')!r}; "
                                   f"{'a key is needed' if key is None else 'no key expected'}")
    fail = _check_chain(header, chain, key)
    if fail is None:
        fail = _align(list(observe(bag_dir)), chain)
    if fail is not None:
        return fail
    head = chain[-1]["digest"] if chain else header["genesis"]
    if expect_head and expect_head.lower() != head:
        return VerifyResult(False, f"FAIL: chain head {head} differs from the anchor {expect_head} "
                                   "(bag and chain rewritten or truncated)", len(chain), head)
    return VerifyResult(True, f"OK: {len(chain)} records, chain head {head}", len(chain), head)


def _check_chain(header: dict, chain: list[dict], key: bytes | None) -> VerifyResult | None:
    prev = header.get("genesis", "")
    for n, c in enumerate(chain):
        expected = record_digest(prev, n, c["topic"], c["log_time"], c["publish_time"],
                                 c["data_sha256"], key)
        if c["i"] != n or c["digest"] != expected:
            return VerifyResult(False, f"FAIL: chain file altered at {_describe(c, n)}: "
                                       "its digest does not follow from the previous one",
                                failed_index=n, failed_topic=c["topic"])
        prev = c["digest"]
    return None


def _align(bag: list[Observed], chain: list[dict]) -> VerifyResult | None:
    """Walk bag and chain together; one record of look-ahead tells removed from inserted."""
    j = k = 0
    while j < len(bag) or k < len(chain):
        if j < len(bag) and k < len(chain) and _matches(bag[j], chain[k]):
            j, k = j + 1, k + 1
            continue
        if k >= len(chain):
            return _fail(f"inserted: bag has {_describe(bag[j], k)} in {bag[j].segment} "
                         "that the chain does not attest", k, bag[j].topic)
        if j >= len(bag):
            return _fail(f"removed: {_describe(chain[k], k)} is in the chain but not in the bag", k,
                         chain[k]["topic"])
        if j + 1 < len(bag) and _matches(bag[j + 1], chain[k]):
            return _fail(f"inserted: bag has an extra message before {_describe(chain[k], k)}: "
                         f"topic {bag[j].topic}, log_time {bag[j].log_time} ns in {bag[j].segment}",
                         k, bag[j].topic)
        if k + 1 < len(chain) and _matches(bag[j], chain[k + 1]):
            return _fail(f"removed: {_describe(chain[k], k)} is missing from {chain[k]['segment']}",
                         k, chain[k]["topic"])
        fields = [name for name, a, b in (
            ("topic", bag[j].topic, chain[k]["topic"]),
            ("log_time", bag[j].log_time, chain[k]["log_time"]),
            ("publish_time", bag[j].publish_time, chain[k]["publish_time"]),
            ("data", bag[j].data_sha256, chain[k]["data_sha256"]),
            ("sequence", bag[j].sequence, chain[k]["i"] % 2**32)) if a != b]
        return _fail(f"altered: {_describe(chain[k], k)} in {chain[k]['segment']} differs in "
                     f"{', '.join(fields)}", k, chain[k]["topic"])
    return None


def _fail(text: str, index: int, topic: str) -> VerifyResult:
    return VerifyResult(False, f"FAIL: {text}", failed_index=index, failed_topic=topic)


def append_entries(bag_dir: Path, entries: Iterable[Observed], key: bytes | None) -> int:
    """Chain messages that reached the bag but not the chain (a crash between the two writes).

    Used by recover only; the entries are marked `"recovered": true` so an auditor sees that the
    recorder itself never attested them.
    """
    header, chain, _ = read_chain(bag_dir)
    head = chain[-1]["digest"] if chain else header["genesis"]
    n = len(chain)
    with open(Path(bag_dir) / CHAIN_FILE, "a", encoding="utf8") as f:
        for o in entries:
            head = record_digest(head, n, o.topic, o.log_time, o.publish_time, o.data_sha256, key)
            f.write(json.dumps({"i": n, "segment": o.segment, "topic": o.topic,
                                "log_time": o.log_time, "publish_time": o.publish_time,
                                "data_sha256": o.data_sha256, "digest": head, "recovered": True},
                               separators=(",", ":")) + "\n")
            n += 1
        f.flush()
        os.fsync(f.fileno())
    return n
