"""Where a resumed plant restarts: the recorded measurement of one sample (plain Python, no rclpy).

`glyco-guard run --resume` writes it (DIR/resume.<n>/plant_resume.json) from the stopped run's bag:
the sample, its time, the full state x.*, the input that acted last, the measured q_glc and P_G0,
and the disturbance_scale each earlier step was taken with (change points). The plant replays its
generator to that sample (`PerfusionSimulator.restore`) and checks that its own measurement of the
sample equals the recorded one, so a record from another seed or configuration is refused rather
than continued with other disturbances. Every value is checked on load; a bad one is named with
its file and field.
"""
from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

from perfusion_model.reactor import STATE_NAMES

FORMAT = "glyco_guard.plant.resume"
VERSION = 1
SAMPLE_MINUTES = 5.0
SOURCES = ("certified", "plan", "hold", "safe")   # glyco_ros.measurement_msg.INPUT_SOURCES


class ResumePointError(ValueError):
    """The resume file cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class ResumePoint:
    sample: int
    t_min: float
    x: list[float]                      # in STATE_NAMES order
    u_applied: float
    q_glc: float
    p_g0: float
    scales: list[tuple[int, float]]     # (first step index, disturbance_scale), ascending
    source: str = ""
    input_source: str | None = None     # where the input that produced the sample came from

    def scale_of(self, step: int) -> float:
        """The disturbance_scale step `step` -> `step`+1 was taken with."""
        value = self.scales[0][1]
        for first, scale in self.scales:
            if first > step:
                break
            value = scale
        return value

    def to_dict(self) -> dict:
        return {"format": FORMAT, "version": VERSION, "source": self.source, "sample": self.sample,
                "t_min": self.t_min, "x": dict(zip(STATE_NAMES, self.x)), "u_applied": self.u_applied,
                "q_glc": self.q_glc, "p_g0": self.p_g0, "scales": [list(s) for s in self.scales],
                "input_source": self.input_source}


def write_resume_point(path: Path, point: ResumePoint) -> None:
    Path(path).write_text(json.dumps(point.to_dict(), indent=1, allow_nan=False) + "\n")


def read_resume_point(path: Path | str) -> ResumePoint:
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ResumePointError(f"plant resume file {path}: cannot be read as JSON ({exc})") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT or d.get("version") != VERSION:
        raise ResumePointError(f"plant resume file {path}: not a {FORMAT} version {VERSION} file")

    def bad(field: str, why: str) -> ResumePointError:
        return ResumePointError(f"plant resume file {path}: field {field}: {why}")

    def number(field: str, value, least: float | None = None) -> float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise bad(field, f"must be a finite number, got {value!r}")
        if least is not None and value < least:
            raise bad(field, f"must be >= {least}, got {value!r}")
        return float(value)

    sample = d.get("sample")
    if isinstance(sample, bool) or not isinstance(sample, int) or sample < 0:
        raise bad("sample", f"must be an integer >= 0, got {sample!r}")
    t_min = number("t_min", d.get("t_min"))
    if t_min != sample * SAMPLE_MINUTES:
        raise bad("t_min", f"{t_min} is not sample {sample} x {SAMPLE_MINUTES} min")
    x = d.get("x")
    if not isinstance(x, dict) or set(x) != set(STATE_NAMES):
        raise bad("x", f"must map the {len(STATE_NAMES)} states {STATE_NAMES[:3]}... to values")
    xs = [number(f"x.{n}", x[n], least=0.0) for n in STATE_NAMES]
    u = number("u_applied", d.get("u_applied"), least=0.0)
    if u > 1.0:
        raise bad("u_applied", f"must be in [0, 1], got {u}")
    scales = d.get("scales")
    if not isinstance(scales, list) or not scales:
        raise bad("scales", "must be a non-empty list of [step, disturbance_scale]")
    out, last = [], -1
    for i, item in enumerate(scales):
        if not isinstance(item, list) or len(item) != 2 or isinstance(item[0], bool) or \
                not isinstance(item[0], int) or item[0] <= last:
            raise bad(f"scales[{i}]", f"must be [step, scale] with ascending steps, got {item!r}")
        out.append((item[0], number(f"scales[{i}][1]", item[1], least=0.0)))
        last = item[0]
    src = d.get("input_source")
    if src is not None and src not in SOURCES:
        raise bad("input_source", f"must be one of {SOURCES} or null, got {src!r}")
    return ResumePoint(sample, t_min, xs, u, number("q_glc", d.get("q_glc")),
                       number("p_g0", d.get("p_g0")), out, str(d.get("source", "")), src)
