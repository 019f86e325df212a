"""The adaptor's state file: written atomically (fsync, rename, fsync of the folder), read back only
if it is ours (format tag and version), never overwritten when it is not."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path

STATE_FORMAT = "glyco_guard.margin_adaptor.state"
STATE_VERSION = 1


class StateFileError(ValueError):
    """The state file cannot be resumed from (corrupt, foreign, or made with another config)."""


def write_atomic(path: Path, payload: dict) -> None:
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w") as f:
            json.dump(payload, f, allow_nan=False)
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
    return payload
