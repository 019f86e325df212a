"""`glyco-guard run --resume DIR`: what a stopped run continues from, also when its supervisor was
killed and left no summary.json.

Sources, each validated on load (a bad value is refused naming file and field, exit 2, nothing
started and nothing in DIR changed but a recovered bag):
- the command: DIR/summary.json's `command`, else DIR/run.json (written before any node starts);
- the plant's last recorded sample: the run's bags (DIR/bag, bag.<n>, resume.<n>/bag...), a bag a
  killed recorder left unfinalised recovered first (audit_recorder.recover, as `glyco-guard bag
  recover`); the plant's measurement carries its full state x.*, t_min, the input that acted and
  the disturbance_scale of the step that produced it, so the plant restarts at that state and
  sample with its generator replayed (perfusion_sim/resume_point.py, PerfusionSimulator.restore);
- the adaptor: DIR/margin_adaptor_state.json and its journal (Adaptor.load), read here first so a
  corrupt file fails the resume before anything starts.

The resume sample is the bag's last plant sample, or the adaptor's last accounted sample when that
is earlier and recorded (a kill between the plant's measurement and the adaptor's journal line):
then plant and adaptor restart at the same sample and the later recorded samples are superseded
(named in summary.json). A run without a bag (--no-record) resumes only from a summary.json, with
the plant at its initial state (the old behaviour, said so on the console).
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

RUN_FILE = "run.json"
RUN_FORMAT = "glyco_guard.run"
STATE_FILE = "margin_adaptor_state.json"
PLANT_RESUME_FILE = "plant_resume.json"
MAX_GAP = 12          # consecutive recorded plant samples further apart end the chain (sample_index)


class ResumeError(ValueError):
    """The run in DIR cannot be resumed; one line naming the file and why."""


@dataclass
class ResumePlan:
    prev_dir: Path
    command: dict
    first_sample: int
    out: Path
    part: int
    point: object | None = None               # perfusion_sim.resume_point.ResumePoint
    theta: float | None = None                # the adaptor's standing request: the filter's start θ
    sources: dict = field(default_factory=dict)
    message: str = ""


def write_run_file(out: Path, command: dict, adaptor: bool) -> None:
    """DIR/run.json before any node starts: what --resume needs if no summary.json is ever written."""
    (out / RUN_FILE).write_text(json.dumps({"format": RUN_FORMAT, "version": 1, "command": command,
                                            "adaptor": adaptor}, indent=1) + "\n")


# command fields newer than the run format: a run written before them resumes with these values
ADDED_LATER = {"controller_node": "controller"}


def _command(prev_dir: Path, summary: dict | None, keys) -> tuple[dict, str, dict]:
    if summary is not None:
        doc, where = summary, prev_dir / "summary.json"
        command = summary.get("command")
    else:
        where = prev_dir / RUN_FILE
        try:
            doc = json.loads(where.read_text())
        except FileNotFoundError:
            raise ResumeError(f"--resume {prev_dir}: not a run folder: no summary.json and no {RUN_FILE} "
                              "(a run of an older version, or not a run)") from None
        except (OSError, ValueError) as exc:
            raise ResumeError(f"--resume {where}: cannot be read as JSON ({exc})") from None
        if not isinstance(doc, dict) or doc.get("format") != RUN_FORMAT:
            raise ResumeError(f"--resume {where}: not a {RUN_FORMAT} file")
        command = doc.get("command")
    if not isinstance(command, dict):
        raise ResumeError(f"--resume {where}: field command: missing")
    for key, default in ADDED_LATER.items():     # a run of an older version: its behaviour then
        command.setdefault(key, default)
    for key in list(keys) + ["total_samples"]:
        if key not in command:
            raise ResumeError(f"--resume {where}: field command.{key}: missing")
    total = command["total_samples"]
    if isinstance(total, bool) or not isinstance(total, int) or total < 1:
        raise ResumeError(f"--resume {where}: field command.total_samples: must be an integer >= 1, "
                          f"got {total!r}")
    if not isinstance(command["config"], list) or not all(isinstance(c, str) for c in command["config"]):
        raise ResumeError(f"--resume {where}: field command.config: must be a list of file names")
    if not isinstance(doc.get("adaptor", True), bool):
        raise ResumeError(f"--resume {where}: field adaptor: must be true or false")
    return command, str(where), doc


def _bags(prev_dir: Path) -> list[Path]:
    parts = [prev_dir] + sorted((p for p in prev_dir.glob("resume.*") if p.is_dir()),
                                key=lambda p: int(p.name[7:]) if p.name[7:].isdigit() else 0)
    return [b for d in parts for b in sorted(d.glob("bag*"))
            if b.is_dir() and (b.name == "bag" or b.name[4:].isdigit())]


def _recover(bags: list[Path]) -> list[str]:
    """Finalise the bags a killed recorder left (no metadata.yaml, or a segment without footer)."""
    from audit_recorder.recover import recover
    from audit_recorder.segments import is_finalised, segment_paths
    done = []
    for bag in bags:
        segments = segment_paths(bag)
        if segments and (not (bag / "metadata.yaml").exists() or
                         not all(is_finalised(p) for p in segments)):
            try:
                report = recover(bag)
            except (OSError, ValueError) as exc:
                raise ResumeError(f"--resume: bag {bag} cannot be recovered ({exc})") from None
            done.append(f"{bag} ({report.summary().splitlines()[0]})")
    return done


def plant_samples(bags: list[Path], topic: str) -> dict[int, list[dict]]:
    """{sample: [decoded plant measurements]} from the bags (a sample recorded twice with other
    values, e.g. a foreign copy, keeps both: the caller refuses to choose)."""
    from rosbags.typesys import Stores, get_typestore

    from audit_recorder.bag_tail import BagTail
    from glyco_ros.measurement_msg import MeasurementError, from_joint_state
    store = get_typestore(Stores.ROS2_JAZZY)
    out: dict[int, list[dict]] = {}
    tail = BagTail(*bags)
    try:
        for msg in tail.read_new():
            if msg.topic != topic or msg.msgtype != "sensor_msgs/msg/JointState":
                continue
            try:
                m = from_joint_state(store.deserialize_cdr(msg.data, msg.msgtype))
            except (MeasurementError, ValueError, TypeError, KeyError, IndexError):
                continue
            if m["invalid"]:
                continue
            seen = out.setdefault(m["sample"], [])
            if not any(_same(m, other) for other in seen):
                seen.append(m)
    finally:
        tail.close()
    return out


def _same(a: dict, b: dict) -> bool:
    return all(a[k] == b[k] for k in a if k not in ("x", "invalid")) and bool((a["x"] == b["x"]).all())


def last_chain_sample(samples: dict[int, list]) -> int | None:
    """The plant's last sample: the recorded indices from the lowest up, ended by a gap larger
    than MAX_GAP (a foreign index far ahead is not the plant's)."""
    last = None
    for k in sorted(samples):
        if last is not None and k > last + MAX_GAP:
            break
        last = k
    return last


def resume_point(samples: dict[int, list[dict]], sample: int, source: str):
    """The plant's ResumePoint at `sample`, with the disturbance_scale of every step before it."""
    from perfusion_sim.resume_point import ResumePoint
    if len(samples[sample]) != 1:
        raise ResumeError(f"--resume: the bags hold {len(samples[sample])} different measurements for "
                          f"sample {sample}; the plant's cannot be told from a foreign copy")
    m = samples[sample][0]
    first = samples.get(1, samples.get(0, [m]))[0]
    scales, current = [(0, float(first["disturbance_scale"]))], float(first["disturbance_scale"])
    for k in range(1, sample + 1):
        if k in samples and len(samples[k]) == 1:
            s = float(samples[k][0]["disturbance_scale"])
            if s != current:
                scales.append((k - 1, s))
                current = s
    from glyco_ros.measurement_msg import INPUT_SOURCES
    index = int(m["input_source"]) if m["input_source"] == m["input_source"] else -1
    return ResumePoint(sample=sample, t_min=float(m["t_min"]), x=[float(v) for v in m["x"]],
                       u_applied=float(m["u_applied"]), q_glc=float(m["q_glc"]),
                       p_g0=float(m["p_g0"]), scales=scales, source=source,
                       input_source=INPUT_SOURCES[index] if 0 <= index < len(INPUT_SOURCES) else None)


def _read_summary(prev_dir: Path) -> dict | None:
    """DIR/summary.json, or None when the supervisor was killed before writing it."""
    summary_path = prev_dir / "summary.json"
    if not summary_path.exists():
        return None
    try:
        summary = json.loads(summary_path.read_text())
    except (OSError, ValueError) as exc:
        raise ResumeError(f"--resume {summary_path}: cannot be read as JSON ({exc})") from None
    if not isinstance(summary, dict):
        raise ResumeError(f"--resume {summary_path}: not a run summary")
    return summary


def _resumed_parts(prev_dir: Path) -> list[Path]:
    """DIR/resume.<n> folders of earlier resumes, in order."""
    return sorted((p for p in prev_dir.glob("resume.*") if p.is_dir() and p.name[7:].isdigit()),
                  key=lambda p: int(p.name[7:]))


def _last_summary(parts: list[Path], summary: dict | None) -> dict | None:
    """The last stopped part's own account (a part killed before its summary has none)."""
    for part in reversed(parts):
        if (part / "summary.json").exists():
            try:
                return json.loads((part / "summary.json").read_text())
            except (OSError, ValueError):
                return None
    if parts == [] and summary is not None:
        return summary
    return None


def _adaptor_start(prev_dir: Path, adaptor_on: bool, sources: dict) -> tuple[int, float | None]:
    """(the adaptor's last accounted sample, its standing θ request), loaded so a corrupt state file
    fails the resume before anything starts; -1 and None when the run had no adaptor."""
    state_path = prev_dir / STATE_FILE
    if not adaptor_on:
        return -1, None
    if not state_path.exists():
        raise ResumeError(f"--resume {prev_dir}: no {STATE_FILE} to resume the adaptor from")
    from margin_adaptor_node.adaptor import Adaptor, StateFileError
    try:
        adaptor = Adaptor.load(state_path)
    except StateFileError as exc:
        raise ResumeError(f"--resume: {exc}") from None
    except OSError as exc:
        raise ResumeError(f"--resume: {state_path}: cannot be read ({exc})") from None
    last_adapted = adaptor.last_sample
    theta = adaptor.theta_request if isinstance(adaptor.theta_request, float) else None
    journal = adaptor.journal_path
    sources["adaptor_state"] = [str(state_path)] + ([str(journal)] if journal.exists() else [])
    sources["adaptor_last_sample"] = last_adapted
    return last_adapted, theta


def _plant_start(prev_dir: Path, namespace: str, last_adapted: int, last_summary: dict | None,
                 sources: dict) -> tuple[int, object | None, list[int], str]:
    """(first sample, the plant's ResumePoint or None, superseded samples, how it was found):
    from the bags when they hold the plant's measurements, else from the last part's summary."""
    bags = _bags(prev_dir)
    recovered = _recover(bags)
    samples = plant_samples(bags, f"{namespace}/measurement") if bags else {}
    if samples:
        recorded = last_chain_sample(samples)
        first, superseded = recorded, []
        if 0 <= last_adapted < recorded and last_adapted in samples:
            first = last_adapted        # plant and adaptor restart at the same sample
            superseded = [k for k in sorted(samples) if last_adapted < k <= recorded]
        point = resume_point(samples, first, ", ".join(str(b) for b in bags))
        how = (f"the plant from its recorded state at sample {first} ({len(bags)} bag(s)"
               f"{'; recovered ' + '; '.join(recovered) if recovered else ''})")
        sources.update(bags=[str(b) for b in bags], bags_recovered=recovered,
                       plant_sample=first, superseded_samples=superseded)
        return first, point, superseded, how
    if last_summary is not None:
        first = int(last_summary.get("first_sample", 0)) + int(last_summary["samples"])
        how = ("the plant restarted at its initial state with the disturbances of sample "
               f"{first} (no bag recorded its state)")
        sources["plant_sample"] = first
        return first, None, [], how
    raise ResumeError(f"--resume {prev_dir}: no summary.json and no bag with the plant's "
                      "measurements: nothing says where the run stopped")


def plan(args, keys, namespace: str) -> ResumePlan:
    """Everything the resumed part needs (raises ResumeError naming the file and field)."""
    prev_dir = Path(args.resume)
    if not prev_dir.is_dir():
        raise ResumeError(f"--resume {prev_dir}: no such folder")
    summary = _read_summary(prev_dir)
    command, command_source, doc = _command(prev_dir, summary, keys)
    total = command["total_samples"]
    parts = _resumed_parts(prev_dir)
    n_part = (int(parts[-1].name[7:]) if parts else 0) + 1
    sources: dict = {"command": command_source}
    last_summary = _last_summary(parts, summary)
    last_adapted, theta = _adaptor_start(prev_dir, doc.get("adaptor", True), sources)
    first, point, superseded, how = _plant_start(prev_dir, namespace, last_adapted, last_summary,
                                                 sources)
    if first >= total:
        raise ResumeError(f"--resume {prev_dir}: the run already has all {total} samples")
    out = prev_dir / f"resume.{n_part}"
    latest = parts[-1] if parts else prev_dir        # the part that stopped last
    killed = not (latest / "summary.json").exists()
    if killed:
        sources["killed_part"] = str(latest)
    what = (f"{latest.name if parts else 'its supervisor'} killed: no summary.json" if killed
            else (last_summary or {}).get("status", "stopped"))
    adaptor_text = (f"; the adaptor from {prev_dir / STATE_FILE} after sample {last_adapted}"
                    if "adaptor_state" in sources else "")
    message = (f"glyco-guard run: resuming {prev_dir} ({what}) "
               f"from sample {first}: {how}{adaptor_text}"
               f"{f'; samples {superseded[0]}-{superseded[-1]} recorded after the adaptor stopped are superseded' if superseded else ''}"
               f"; results in {out}")
    return ResumePlan(prev_dir, command, first, out, n_part, point, theta, sources, message)
