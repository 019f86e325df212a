"""The DCS's JSON-lines log (`--log FILE`): one object per line, flushed as written, so a test or an
engineer reads what the DCS saw even after a kill. Events: `start`, `sample` (k, the input applied
and where it came from), `setpoint` (value, setpoint_sample, sample at receipt), `mode`, `rejected`
(node, value, status, reason, sample), `event`, `endpoint_down`/`endpoint_up`, `done`, `stop`. Every
line has `wall` (UTC seconds) and `mono` (the DCS's monotonic clock, s)."""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path


class DcsLog:
    def __init__(self, path: Path | str | None):
        self._f = open(path, "a", encoding="utf-8") if path else None

    def write(self, event: str, **fields) -> None:
        if self._f is None:
            return
        rec = {"event": event, "wall": time.time(), "mono": time.monotonic(), **fields}
        self._f.write(json.dumps(rec, default=_default, allow_nan=False) + "\n")
        self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            self._f.close()
            self._f = None


def _default(v):
    return repr(v)


def read_log(path: Path | str) -> list[dict]:
    """Every event of a DCS log (a truncated last line, from a kill mid-write, is left out)."""
    out = []
    for line in Path(path).read_text(encoding="utf-8").splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            print(f"{path}: skipped a truncated line", file=sys.stderr)
    return out
