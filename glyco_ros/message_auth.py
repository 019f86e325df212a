"""Message authentication for the messages that move the plant: HMAC-SHA256 under a shared key.

Why: pinning by node name (pinned_input.py) trusts the first writer under the name, and any process
on the domain can take a name first. A message authentication code under a key only the graph's own
nodes hold makes a squatter's or a forger's message fail however it is named or whatever GID it has.

What is MAC'd (`_mac_input`): a version label, the sender's fully-qualified node name, the resolved
topic, the sender's session (its start time, ns), a per-session counter (1, 2, ...), the sender's
wall-clock send time (ns), and a canonical byte encoding of the message's content (every field of
the standard message except the tag itself: strings length-prefixed UTF-8, float64 as IEEE bytes).

Where the tag travels, so that a bag reads without our code (the messages stay standard types):
- sensor_msgs/JointState: a suffix of header.frame_id, `<frame>|auth=v1:<session>:<n>:<t_ns>:<hex>`;
- diagnostic_msgs/DiagnosticStatus: the last key-value, key `auth`, the same `v1:...` text.
Readers strip it (`split_frame`, status_msg.values_of).

Replays: a receiver keeps per sender (node, topic) the last (session, counter) it accepted and
takes only later ones; a restarted sender has a later session. A message from another run fails the
MAC when the run has its own key (`glyco-guard run` makes one per run); with a shared key file
(`serve`, several hosts) a send time older than `max_age_s` (or as far in the future) is refused too.

This module is plain Python (no rclpy, no message imports): messages are read by attribute.
"""
from __future__ import annotations

import array
import hashlib
import hmac
import math
import os
import secrets
import stat
import struct
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

VERSION = "v1"
KEY_BYTES = 32
TAG_KEY = "auth"                       # DiagnosticStatus key-value
FRAME_SEP = f"|{TAG_KEY}="              # JointState header.frame_id suffix
ENV_KEY_FILE = "GLYCO_GUARD_KEY_FILE"   # path of the key file (never the key itself)
ENV_AUTH = "GLYCO_GUARD_AUTH"           # 'off': run unauthenticated (explicit, logged)
ENV_MAX_AGE = "GLYCO_GUARD_AUTH_MAX_AGE_S"
DEFAULT_MAX_AGE_S = 600.0
_LITTLE = sys.byteorder == "little"
_LABEL = b"glyco_guard message auth " + VERSION.encode() + b"\0"


class KeyFileError(ValueError):
    """A key file that cannot be used (missing, readable by others, wrong content); names the file."""


# ------------------------------------------------------------------------------------- key files
def write_key_file(path: str | os.PathLike, key: Optional[bytes] = None) -> Path:
    """Create `path` (mode 0600, not overwritten if it exists) with a new random key as 64 hex digits."""
    path = Path(path)
    key = secrets.token_bytes(KEY_BYTES) if key is None else key
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600)
    try:
        os.fchmod(fd, 0o600)                  # whatever the umask
        os.write(fd, key.hex().encode() + b"\n")
    finally:
        os.close(fd)
    return path


def read_key_file(path: str | os.PathLike) -> bytes:
    """The key in `path`; KeyFileError if it is not a regular file, if group or others may access
    it (mode & 0o077), or if it does not hold >= 32 bytes as hex."""
    path = Path(path)
    try:
        st = os.stat(path)
    except OSError as exc:
        raise KeyFileError(f"key file {path}: {exc.strerror}") from None
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {path}: not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(f"key file {path}: mode {stat.S_IMODE(st.st_mode):04o} lets group/others "
                           f"access it; refused (chmod 600 {path})")
    try:
        text = path.read_text().strip()
        key = bytes.fromhex(text)
    except (OSError, UnicodeDecodeError, ValueError):
        raise KeyFileError(f"key file {path}: not a key written by `glyco-guard key new` "
                           "(64 hex digits)") from None
    if len(key) < KEY_BYTES:
        raise KeyFileError(f"key file {path}: {len(key)} bytes, at least {KEY_BYTES} needed")
    return key


@dataclass(frozen=True)
class AuthSettings:
    """What a node runs with: a key (None: authentication explicitly off) and the freshness window."""

    key: Optional[bytes]
    source: str                       # for the log line: the key file, or why auth is off
    max_age_s: float = DEFAULT_MAX_AGE_S

    @property
    def enabled(self) -> bool:
        return self.key is not None


def settings_from_env(env=None) -> AuthSettings:
    """From $GLYCO_GUARD_KEY_FILE (+ $GLYCO_GUARD_AUTH_MAX_AGE_S); $GLYCO_GUARD_AUTH=off without a
    key file turns authentication off. Neither: KeyFileError (a node never runs open by default)."""
    env = os.environ if env is None else env
    try:
        max_age = float(env.get(ENV_MAX_AGE, DEFAULT_MAX_AGE_S))
    except ValueError:
        raise KeyFileError(f"${ENV_MAX_AGE}: not a number: {env.get(ENV_MAX_AGE)!r}") from None
    if not max_age > 0:
        raise KeyFileError(f"${ENV_MAX_AGE}: must be > 0 (inf: no window), got {max_age}")
    path = env.get(ENV_KEY_FILE)
    if path:
        return AuthSettings(read_key_file(path), f"key file {path}", max_age)
    if env.get(ENV_AUTH, "").lower() == "off":
        return AuthSettings(None, f"${ENV_AUTH}=off", max_age)
    raise KeyFileError(f"no key: set ${ENV_KEY_FILE} to a key file (`glyco-guard key new PATH`), or "
                       f"${ENV_AUTH}=off to run without message authentication")


# ------------------------------------------------------------------------------ canonical content
def _text(s: str) -> bytes:
    b = s.encode("utf-8")
    return struct.pack("<I", len(b)) + b


def _texts(items) -> bytes:
    """A list of strings in one piece: ROS strings hold no NUL (CDR ends them with one), so NUL
    separates them unambiguously; one with a NUL is not encoded (its message fails the check)."""
    joined = "\0".join(items)
    if joined.count("\0") != max(0, len(items) - 1):
        raise ValueError("a string with a NUL character")
    b = joined.encode("utf-8")
    return struct.pack("<II", len(items), len(b)) + b


def _floats(values) -> bytes:
    if isinstance(values, array.array) and values.typecode == "d":   # rclpy's float64[]
        data = values if _LITTLE else array.array("d", values)
        if not _LITTLE:
            data.byteswap()
        return struct.pack("<I", len(values)) + data.tobytes()
    n = len(values)
    return struct.pack(f"<I{n}d", n, *values)


def split_frame(frame_id: str) -> tuple[str, Optional[str]]:
    """('perfusion_reactor', 'v1:...') from 'perfusion_reactor|auth=v1:...'; (frame_id, None) untagged."""
    head, sep, tag = frame_id.rpartition(FRAME_SEP)
    return (head, tag) if sep else (frame_id, None)


def joint_state_content(msg) -> bytes:
    frame, _ = split_frame(msg.header.frame_id)
    stamp = msg.header.stamp
    return b"".join([b"JointState", struct.pack("<iI", stamp.sec, stamp.nanosec), _text(frame),
                     _texts(msg.name), _floats(msg.position), _floats(msg.velocity),
                     _floats(msg.effort)])


def status_content(msg) -> bytes:
    kvs = [(kv.key, kv.value) for kv in msg.values]
    flat = [x for key, value in kvs if key != TAG_KEY for x in (key, value)]
    return b"".join([b"DiagnosticStatus", bytes(msg.level),
                     _texts([msg.name, msg.message, msg.hardware_id]), _texts(flat)])


def _content(msg) -> bytes:
    if hasattr(msg, "position"):
        return joint_state_content(msg)
    if hasattr(msg, "hardware_id"):
        return status_content(msg)
    raise TypeError(f"no canonical encoding for {type(msg).__name__}")


def _mac_input(sender: str, topic: str, session: int, counter: int, t_ns: int, content: bytes) -> bytes:
    return b"".join([_LABEL, _text(sender), _text(topic), struct.pack("<QQQ", session, counter, t_ns),
                     content])


def _mac(key: bytes, data: bytes) -> str:
    return hmac.new(key, data, hashlib.sha256).hexdigest()


def _tag_of(msg) -> Optional[str]:
    if hasattr(msg, "position"):
        return split_frame(msg.header.frame_id)[1]
    tags = [kv.value for kv in msg.values if kv.key == TAG_KEY]
    return tags[0] if len(tags) == 1 else None


# ------------------------------------------------------------------------------------ sign/verify
class Signer:
    """Tags every message one sender publishes on one topic (the counter is per topic)."""

    def __init__(self, key: bytes, sender: str, topic: str, clock=time.time_ns) -> None:
        self._key, self.sender, self.topic, self._clock = key, sender, topic, clock
        self.session = clock()
        self.counter = 0

    def sign(self, msg, kv_type=None):
        """Add the tag to `msg` in place and return it. DiagnosticStatus: `kv_type` is KeyValue."""
        if _tag_of(msg) is not None or any(kv.key == TAG_KEY for kv in getattr(msg, "values", ())):
            raise ValueError("message already carries an auth tag")
        self.counter += 1
        t_ns = self._clock()
        mac = _mac(self._key, _mac_input(self.sender, self.topic, self.session, self.counter, t_ns,
                                         _content(msg)))
        tag = f"{VERSION}:{self.session}:{self.counter}:{t_ns}:{mac}"
        if hasattr(msg, "position"):
            msg.header.frame_id = f"{msg.header.frame_id}{FRAME_SEP}{tag}"
        else:
            msg.values.append(kv_type(key=TAG_KEY, value=tag))
        return msg


@dataclass(frozen=True)
class Verdict:
    """A verifier's answer: `reason` None when authentic; `accept()` records its counter."""

    reason: Optional[str]
    _verifier: "Verifier | None" = None
    _position: tuple = ()

    @property
    def ok(self) -> bool:
        return self.reason is None

    def accept(self) -> None:
        if self.ok and self._verifier is not None:
            self._verifier.last = max(self._verifier.last, self._position)


class Verifier:
    """Checks messages said to come from `sender` on `topic`; keeps the last (session, counter)."""

    def __init__(self, key: bytes, sender: str, topic: str, max_age_s: float = DEFAULT_MAX_AGE_S,
                 clock=time.time_ns) -> None:
        self._key, self.sender, self.topic = key, sender, topic
        self.max_age_ns = math.inf if math.isinf(max_age_s) else int(max_age_s * 1e9)
        self._clock = clock
        self.last: tuple = (0, 0)

    def check(self, msg) -> Verdict:
        """The verdict on `msg`, without accepting it (call `.accept()` once it is used)."""
        tag = _tag_of(msg)
        if tag is None:
            return Verdict("no auth tag")
        parts = tag.split(":")
        if len(parts) != 5 or parts[0] != VERSION:
            return Verdict(f"malformed auth tag {tag[:24]!r}")
        try:
            session, counter, t_ns = (int(p) for p in parts[1:4])
            if not all(0 <= v < 2**64 for v in (session, counter, t_ns)):
                raise ValueError
        except ValueError:
            return Verdict(f"malformed auth tag {tag[:24]!r}")
        try:
            content = _content(msg)
        except ValueError as exc:
            return Verdict(f"unencodable content ({exc})")
        want = _mac(self._key, _mac_input(self.sender, self.topic, session, counter, t_ns, content))
        if not hmac.compare_digest(want, parts[4]):
            return Verdict(f"bad MAC (not {self.sender} on {self.topic} under this run's key, "
                           "or altered)")
        if (session, counter) <= self.last:
            return Verdict(f"replay (counter {session}:{counter} not after {self.last[0]}:{self.last[1]})")
        age = self._clock() - t_ns
        if abs(age) > self.max_age_ns:
            return Verdict(f"stale (sent {age / 1e9:.1f} s ago by this host's clock; window "
                           f"{self.max_age_ns / 1e9:.0f} s)")
        return Verdict(None, self, (session, counter))
