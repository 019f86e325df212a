"""`glyco-guard run --out DIR` and `--domain D`: checked before any node starts.

Why any non-empty folder is refused (unless `--force`), not only one holding a previous run: a run's
output is evidence (bag, chain head, summary), and a folder mixing it with other files is ambiguous
to whoever archives it; worse, a previous run's `margin_adaptor_state.json` would be *resumed* by
the adaptor and its `bag/` makes the recorder refuse to start. The one exception is `run.log`: a
console log the caller tees into the folder before the run starts (the tests and benches do).
`--force` removes a previous run's artefacts (the names below, nothing else) and leaves foreign
files alone.

Errors are one line (`OutputDirError`, `DomainError`); `run()` prints them and exits 2.
"""
from __future__ import annotations

import contextlib
import os
import shutil
import tempfile
from pathlib import Path

CALLER_FILES = {"run.log"}
# what a previous `glyco-guard run` leaves (glyco-guard run, the case-study analysis, the adaptor)
RUN_ARTEFACTS = {"summary.json", "report.md", "params.yaml", "trajectory.csv", "sample_times.json",
                 "samples.jsonl",
                 "bag", "logs", "margin_adaptor_state.json", "margin_adaptor_state.json.journal",
                 "pids.json", ".space_reserve", "run.json", "plant_resume.json"}
DOMAIN_MAX = 232   # the largest ROS_DOMAIN_ID the default DDS port mapping allows


class OutputDirError(ValueError):
    """--out cannot be used; the message is one line naming the path and why."""


class DomainError(ValueError):
    """--domain / ROS_DOMAIN_ID is not a usable domain id."""


def _is_artefact(p: Path) -> bool:
    return p.name in RUN_ARTEFACTS or (p.suffix == ".png" and p.is_file()) or \
        (p.name.startswith("bag.") and p.name[4:].isdigit() and p.is_dir())   # a restarted recorder


def prepare_out(out: Path | str, force: bool = False) -> Path:
    """Create `out` (and out/logs) for a run, or raise OutputDirError; returns the path."""
    out = Path(out)
    if out.exists() and not out.is_dir():
        raise OutputDirError(f"--out {out}: is a file, not a folder")
    if out.is_dir():
        present = sorted(p for p in out.iterdir() if p.name not in CALLER_FILES)
        if present and not force:
            previous = [p.name for p in present if _is_artefact(p)]
            what = (f"already holds a run ({', '.join(previous[:4])})" if previous else
                    f"is not empty ({', '.join(p.name for p in present[:4])}"
                    f"{', ...' if len(present) > 4 else ''})")
            raise OutputDirError(f"--out {out}: {what}; choose a new or empty folder, or pass --force")
        for p in present:
            if _is_artefact(p):
                try:
                    shutil.rmtree(p) if p.is_dir() and not p.is_symlink() else p.unlink()
                except OSError as exc:
                    raise OutputDirError(f"--out {out}: --force cannot remove {p.name} "
                                         f"({exc.strerror})") from None
    try:
        (out / "logs").mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=out, prefix=".write_probe_"):
            pass
    except OSError as exc:
        raise OutputDirError(f"--out {out}: cannot write there ({exc.strerror or exc})") from None
    return out


def _parse_domain(value, source: str) -> int:
    try:
        d = int(str(value).strip())
    except ValueError:
        raise DomainError(f"{source} {value!r}: must be an integer in 0..{DOMAIN_MAX}") from None
    if not 0 <= d <= DOMAIN_MAX:
        raise DomainError(f"{source} {d}: must be in 0..{DOMAIN_MAX}")
    return d


def requested_domain(arg: int | None, environ=None) -> tuple[int | None, str]:
    """(domain, source): `--domain`, else a non-empty ROS_DOMAIN_ID, else (None, 'domain_coordinator')."""
    environ = os.environ if environ is None else environ
    if arg is not None:
        return _parse_domain(arg, "--domain"), "--domain"
    if environ.get("ROS_DOMAIN_ID", "").strip():
        return _parse_domain(environ["ROS_DOMAIN_ID"], "ROS_DOMAIN_ID"), "ROS_DOMAIN_ID"
    return None, "domain_coordinator"


@contextlib.contextmanager
def ros_domain(requested: int | None):
    """The run's domain: the requested one as is (the user may share it with other nodes on
    purpose), else a free one held by domain_coordinator for the run."""
    if requested is not None:
        yield requested
        return
    with free_domain() as domain:
        yield domain


@contextlib.contextmanager
def free_domain():
    """A ROS_DOMAIN_ID in 1..100 no other process holds, reserved as domain_coordinator reserves it
    (a bound TCP port 32768 + id, so the two interoperate), but tried from a random start: the
    library always starts at 1, so the next test took the domain a SIGKILLed node had just left,
    and the graph still listed that node until its DDS lease ran out ("2 nodes named
    /perfusion/safety_filter"); and its generator took an OSError raised in the caller's block
    for a busy port and tried the next id ("generator didn't stop after throw()")."""
    import random
    import socket
    first = random.randrange(100)
    for i in range(100):
        domain = (first + i) % 100 + 1
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            sock.bind(("", 32768 + domain))
        except OSError:
            sock.close()
            continue
        try:
            yield domain
        finally:
            sock.close()
        return
    raise RuntimeError("no free ROS domain id in 1..100")
