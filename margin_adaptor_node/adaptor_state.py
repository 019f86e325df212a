"""The adaptor's state file: written atomically (fsync, rename, fsync of the folder), read back only
if it is ours (format tag and version) and every number in it is finite, never overwritten when it
is not. A state that cannot be serialised (a non-finite value) is refused before the file is
touched, as a `StateWriteError` (an OSError: the node treats it like a full disk, not as a crash)."""
from __future__ import annotations

import json
import math
import os
import tempfile
from pathlib import Path

STATE_FORMAT = "glyco_guard.margin_adaptor.state"
STATE_VERSION = 1


class StateFileError(ValueError):
    """The state file cannot be resumed from (corrupt, foreign, or made with another config)."""


class StateWriteError(OSError):
    """The state cannot be written as JSON (a non-finite or foreign value); the file is untouched."""


def write_atomic(path: Path, payload: dict) -> None:
    try:
        text = json.dumps(payload, allow_nan=False)
    except (TypeError, ValueError) as exc:
        bad = non_finite_fields(payload)
        raise StateWriteError(f"state not written to {path}: "
                              f"{'non-finite ' + ', '.join(bad[:3]) if bad else exc}") from exc
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    dir_fd = os.open(path.parent, os.O_RDONLY)
    try:
        os.fsync(dir_fd)
    finally:
        os.close(dir_fd)


def non_finite_fields(value, where: str = "") -> list[str]:
    """The paths (`state.request[0]`) of every NaN/Infinity number in a JSON value."""
    if isinstance(value, float):
        return [] if math.isfinite(value) else [f"{where or 'value'} = {value}"]
    if isinstance(value, dict):
        return [p for k, v in value.items() for p in non_finite_fields(v, f"{where}.{k}" if where else str(k))]
    if isinstance(value, list):
        return [p for i, v in enumerate(value) for p in non_finite_fields(v, f"{where}[{i}]")]
    return []


def read_state_file(path: Path) -> dict:
    try:
        payload = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StateFileError(f"margin adaptor state file {path} cannot be read as JSON ({exc}); "
                             "it is left untouched - move it away to start fresh") from exc
    if not isinstance(payload, dict) or payload.get("format") != STATE_FORMAT:
        found = payload.get("format") if isinstance(payload, dict) else type(payload).__name__
        raise StateFileError(f"{path} is not a margin adaptor state file (format tag {found!r}, "
                             f"expected {STATE_FORMAT!r}); it is left untouched")
    if payload.get("version") != STATE_VERSION:
        raise StateFileError(f"margin adaptor state file {path} has version {payload.get('version')!r}, "
                             f"this adaptor reads version {STATE_VERSION}; it is left untouched")
    # the writer never writes NaN/Infinity (allow_nan=False): one here was put there by hand or by
    # corruption, and loading it would poison θ and crash the next write
    bad = non_finite_fields(payload)
    if bad:
        raise StateFileError(f"margin adaptor state file {path}: non-finite value in field "
                             f"{', '.join(bad[:3])}{' ...' if len(bad) > 3 else ''}; it is left "
                             "untouched - correct or move it away to start fresh")
    return payload
