"""Shared plumbing of the experiments: output folder, summary.json, report.md, figure style."""
from __future__ import annotations

import json
import math
import os
import platform
import sys
from pathlib import Path

import numpy as np

from perfusion_model.operating_point import P_G0_OPT

SAMPLE_MIN = 5.0


def __getattr__(name: str):
    """`plt` on first use: pyplot takes ~2 s to import, and most importers only write summaries."""
    if name == "plt":
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
        return plt
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def map_jobs(fn, work: list, jobs: int) -> list:
    """[fn(w) for w in work], `jobs` processes at a time (in this process when jobs <= 1); the
    experiments' independent runs (each a whole closed loop, so a process per run pays off)."""
    if jobs <= 1:
        return [fn(w) for w in work]
    from concurrent.futures import ProcessPoolExecutor
    with ProcessPoolExecutor(max_workers=jobs) as ex:
        return list(ex.map(fn, work))


def add_common_arguments(parser, default_seed: int = 0) -> None:
    parser.add_argument("--out", required=True, help="output folder (created)")
    parser.add_argument("--seed", type=int, default=default_seed, help="random seed")
    parser.add_argument("--config", action="append", default=[],
                        help="extra parameter file(s) overriding config/glyco_guard.yaml")


def prepare_out(path) -> Path:
    out = Path(path)
    out.mkdir(parents=True, exist_ok=True)
    if not os.access(out, os.W_OK):
        raise SystemExit(f"--out {out}: not writable")
    return out


def _jsonable(value):
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, (np.floating, float)):
        v = float(value)
        return v if math.isfinite(v) else None
    if isinstance(value, np.integer):
        return int(value)
    if isinstance(value, np.ndarray):
        return _jsonable(value.tolist())
    return value


def write_summary(out: Path, summary: dict) -> Path:
    """Write summary.json (adds the command line and Python version to `summary` in place)."""
    summary.setdefault("command", " ".join(["glyco-guard"] + sys.argv[1:]))
    summary.setdefault("python", platform.python_version())
    path = out / "summary.json"
    path.write_text(json.dumps(_jsonable(summary), indent=2) + "\n")
    return path


def write_report(out: Path, title: str, lines: list[str]) -> Path:
    path = out / "report.md"
    path.write_text(f"# {title}\n\n" + "\n".join(lines) + "\n")
    return path


def save_figure(fig, out: Path, name: str) -> Path:
    path = out / f"{name}.png"
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    __getattr__("plt").close(fig)
    return path


def minutes_to_band(p_g0, target: float = P_G0_OPT, band: float = 0.5):
    """First time (min) after which P_G0 stays within target +- band; None if it never settles."""
    inside = np.abs(np.asarray(p_g0) - target) <= band
    outside = np.flatnonzero(~inside)
    if outside.size == 0:
        return SAMPLE_MIN
    if outside[-1] == inside.size - 1:
        return None
    return float((outside[-1] + 2) * SAMPLE_MIN)


def progress_printer(label: str):
    def show(done, total, loop, elapsed):
        st = loop.adaptor.status() if loop.adaptor is not None else {}
        extra = f" phase={st.get('phase')} theta={loop.theta:.4f}" if st else ""
        print(f"[{label}] sample {done}/{total}{extra} ({elapsed:.1f} s)", flush=True)
    return show
