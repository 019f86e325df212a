"""The fault matrix's runner: one `glyco-guard run` with one fault injected over real DDS, and the
measures of what it wrote.

`run_fault()` starts the run with short watchdogs (`fault_params`), a fault line's controller,
intruder, kill or stop (its `fault`: a glyco_guard.testkit.fault_matrix.Fault, the table of lines);
`measure()` reads what the run wrote (summary.json, trajectory.csv, the bag) and gives the figures
`bench/fault_recovery.py` prints and test/test_fault_matrix.py asserts.

in step at sample k: the plant applied the filter's answer to k, computed from a u_desired of the
controller (not its stale fallback) with the adaptor's status for k. `recovery_samples` counts the
samples from the end of the fault to the first sample from which every sample is in step.
"""
from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

from glyco_guard.proc.supervision import Child
from glyco_ros.exit_codes import EXIT_REFUSED
from perfusion_model.operating_point import Q_GLC_REF
BOUND = Q_GLC_REF
STALE_S = 1.0          # the filter's u_desired watchdog in the matrix
STEP_S = 2.0           # the plant's deadline in the matrix (> STALE_S: the filter answers first)
FAULT_AT = 40          # the sample at which each fault starts
FLOOD_SAMPLES = 160    # the flood line runs this much longer: its loop rate is measured over them
FLOOD_U = -1.0         # the flood's u_desired: no controller sends it, so the bag tells them apart
MAX_RSS_MB = 300       # every process's memory bound

def fault_params(path: Path, deadline_ms: float = 500.0) -> Path:
    """Short watchdogs so a fault costs seconds, not minutes; the ordering of the defaults kept."""
    path.write_text(f"""/**/safety_filter:
  ros__parameters:
    stale_timeout_s: {STALE_S}
    deadline_ms: {deadline_ms}
/**/perfusion_sim:
  ros__parameters:
    step_timeout_s: {STEP_S}
""")
    return path


def _ros_params(d: dict) -> list[str]:
    out = []
    for k, v in d.items():
        if k != "node":
            out += ["-p", f"{k}:={json.dumps(v) if isinstance(v, list) else v}"]
    return out


def _wait_for_sample(out: Path, sample: int, run: Child, timeout: float = 240.0) -> None:
    """Until the run's progress reaches `sample` (from its log), or it ended."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and run.poll() is None:
        text = (out / "run.log").read_text(errors="replace") if (out / "run.log").exists() else ""
        ks = [int(line.split()[2].split("/")[0]) for line in text.splitlines()
              if line.startswith("[run] sample ")]
        if ks and ks[-1] >= sample:
            return
        time.sleep(0.05)


def _wait_for_log(child: Child, text: str, timeout: float = 60.0) -> None:
    """Until `text` is in the child's log (it is up), or it ended, or `timeout`."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and child.poll() is None and text not in child.log_text():
        time.sleep(0.1)


def run_fault(fault, out: Path, samples: int = 80, domain: int | None = None,
              python: str = sys.executable, timeout: float = 400.0, run_dir: Path | None = None,
              at_fault=None) -> dict:
    """Run one line of the matrix into `out` (fresh folder); returns `measure(...)`."""
    from glyco_guard.run.output import free_domain
    out.mkdir(parents=True, exist_ok=True)
    samples += fault.extra_samples
    if fault.disk_full:
        return _run_on_a_small_disk(fault, out, samples, domain, python, timeout)
    params = fault_params(out.parent / f"{out.name}_params.yaml",
                          deadline_ms=60000.0 if fault.repeatable else 500.0)
    with free_domain() as did:
        did = domain if domain is not None else did
        env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                   RMW_IMPLEMENTATION=os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"))
        ctl = " ".join([python, "-m", "glyco_guard.testkit.faults", "controller", "--ros-args"] +
                       _ros_params(fault.controller))
        argv = [python, "-m", "glyco_guard.cli", "run", "--scenario", "smoke", "--samples",
                str(samples), "--out", str(run_dir or out / "run"), "--config", str(params), "--domain",
                str(did), "--controller-cmd", ctl, "--progress-every", "1", *fault.run_args]
        if not fault.record:
            argv.append("--no-record")
        if fault.controller_type:
            argv += ["--controller-type", fault.controller_type]
        # progress every sample (the fault is timed on it): not quiet
        intruder = run = None

        def start_intruder():
            at = 0 if fault.intruder_first else FAULT_AT
            iargs = ["-r", "__ns:=/perfusion", "-p", f"at_sample:={at}",
                     "-p", f"log:={out / 'intruder.json'}"] + _ros_params(fault.intruder)
            if "node" in fault.intruder:
                iargs += ["-r", f"__node:={fault.intruder['node']}"]
            return Child([python, "-m", "glyco_guard.testkit.faults", "intruder", "--ros-args", *iargs],
                         env=dict(env, ROS_DOMAIN_ID=str(did)), log_path=out / "intruder.log")
        t0 = time.monotonic()
        try:
            if fault.intruder is not None and fault.intruder_first:
                intruder = start_intruder()   # up and sending (or squatting) before the run
                _wait_for_log(intruder, "squatting as" if fault.intruder["kind"] == "squatter"
                              else "injecting")
            run = Child(argv, env=env, log_path=out / "run.log")
            if fault.intruder is not None and intruder is None:
                intruder = start_intruder()
            if fault.kill or fault.sigterm_run or fault.kill_supervisor or at_fault is not None:
                _wait_for_sample(out, FAULT_AT, run)
                if at_fault is not None:
                    at_fault()
                elif fault.sigterm_run:
                    run.send_signal(signal.SIGTERM)
                elif fault.kill_supervisor:
                    run.send_signal(signal.SIGKILL)
                else:
                    pids = json.loads((out / "run" / "pids.json").read_text())
                    os.kill(pids[fault.kill], signal.SIGKILL)
            try:
                code = run.wait(timeout)
            except subprocess.TimeoutExpired:
                code = None
        finally:
            if run is not None:
                run.stop(timeout=20)
            if intruder is not None:
                intruder.stop()
        if fault.kill_supervisor:
            return _resume_after_kill(fault, out, samples, code, did, env, python, timeout, t0)
    wall = time.monotonic() - t0
    return measure(fault, out, samples, code, wall)


# ------------------------------------------------------------------ the run itself killed, then resumed
def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as fh:           # a zombie is not stepping anything
            return fh.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _plant_record(bags: list[Path]) -> dict[int, list[dict]]:
    from glyco_guard.run.resume import plant_samples
    return plant_samples(bags, "/perfusion/measurement")


def _resume_after_kill(fault, out, samples, kill_code, did, env, python, timeout, t0) -> dict:
    """After the SIGKILL of the run: every child gone (they die with their parent: no orphan steps
    the plant), the bag's plant samples stop; optionally θ = NaN put into the adaptor's state;
    then `glyco-guard run --resume`."""
    run_dir = out / "run"
    pids = json.loads((run_dir / "pids.json").read_text())
    deadline = time.monotonic() + 15.0
    while time.monotonic() < deadline and any(_alive(p) for p in pids.values()):
        time.sleep(0.1)
    orphans = sorted(n for n, p in pids.items() if _alive(p))
    children_gone_s = round(time.monotonic() - (deadline - 15.0), 2)
    from glyco_guard.run.resume import _bags, last_chain_sample
    at_kill = last_chain_sample(_plant_record(_bags(run_dir)))
    time.sleep(2.0 * STEP_S)         # an orphan plant would step on its deadline by now
    after = last_chain_sample(_plant_record(_bags(run_dir)))
    state = run_dir / "margin_adaptor_state.json"
    if fault.nan_state:
        payload = json.loads(state.read_text())
        payload["state"]["request"][0] = float("nan")          # θ = NaN, as a bad edit or a bit flip
        state.write_text(json.dumps(payload))
    before = {p: p.read_bytes() for p in sorted(run_dir.rglob("*")) if p.is_file()}
    resume = Child([python, "-m", "glyco_guard.cli", "run", "--resume", str(run_dir), "--domain",
                    str(did), "--quiet"], env=env, log_path=out / "resume.log")
    try:
        code = resume.wait(timeout)
    except subprocess.TimeoutExpired:
        code = None
    finally:
        resume.stop(timeout=20)
    wall = time.monotonic() - t0
    log = (out / "resume.log").read_text(errors="replace")
    common = {"supervisor_exit_code": kill_code, "orphans": orphans, "children_gone_s": children_gone_s,
              "last_sample_at_kill": at_kill, "stepped_after_kill": (after or 0) - (at_kill or 0)}
    if fault.nan_state:
        rows = [m[0] for m in _plant_record(_bags(run_dir)).values()]
        unchanged = all(p.exists() and p.read_bytes() == b for p, b in before.items())
        refused = code == EXIT_REFUSED and str(state) in log and "state.request[0] = nan" in log
        return dict(common, fault=fault.name, exit_code=code, status="refused" if refused else "not refused",
                    uncertified_applied=sum(1 for r in rows if r["input_source"] == 2),
                    recovery_samples=0, missed_steps=None, fallback_samples=None,
                    max_q_glc_excess=round(max(0.0, max((r["q_glc"] for r in rows), default=0.0) - BOUND), 5),
                    samples_requested=samples, completed=False, samples=at_kill,
                    u_in_bounds=all(0.0 <= r["u_applied"] <= 1.0 for r in rows),
                    nothing_lost=unchanged and not (run_dir / "resume.1").exists(),
                    refusal=next((ln for ln in log.splitlines() if "state.request" in ln), log[-300:]),
                    wall_s=round(wall, 1), expected_status=list(fault.expect_status))
    part = run_dir / "resume.1"
    r = measure(fault, out, samples, code, wall, run=part)
    s = json.loads((part / "summary.json").read_text()) if (part / "summary.json").exists() else {}
    first = s.get("first_sample", 0)
    total = first + (s.get("samples") or 0)
    # the killed part's inputs, from the plant's own account in its bag (it left no trajectory)
    killed = [m[0] for k, m in _plant_record(_bags(run_dir)[:1]).items() if k <= first]
    part_bag = sorted(_plant_record([part / "bag"]))
    summary_true = bool(s) and part_bag[:1] == [first] and part_bag[-1] == total and \
        s.get("samples") == len(part_bag) - 1 and \
        s.get("resume_sources", {}).get("plant_sample") == first
    r.update(common, uncertified_applied=r["uncertified_applied"] +
             sum(1 for m in killed if m["input_source"] == 2),
             u_in_bounds=r["u_in_bounds"] and all(0.0 <= m["u_applied"] <= 1.0 for m in killed),
             samples=total, resumed_at=first,
             completed=total == samples and s.get("status") not in (None, "failed"),
             summary_true=summary_true and r["summary_true"] is not False,   # + run/audit.py's bag check
             lost_before_recording=s.get("recorder_lost_before_recording", {}).get("total"))
    return r


def _run_on_a_small_disk(fault, out, samples, domain, python, timeout) -> dict:
    """The run's --out on its own 64 MiB tmpfs; at FAULT_AT a file fills it. Needs root (mount)."""
    if os.geteuid() != 0:
        raise PermissionError("the disk_full fault mounts a tmpfs and needs root; run it as root")
    disk = out / "disk"
    disk.mkdir(exist_ok=True)
    subprocess.run(["mount", "-t", "tmpfs", "-o", "size=64m", "tmpfs", str(disk)], check=True)

    def fill():
        with open(disk / "filler", "wb") as fh:
            try:
                while True:
                    fh.write(b"\0" * (1 << 20))
                    fh.flush()
            except OSError:
                pass
    try:
        r = run_fault(type(fault)(fault.name, record=fault.record, expect_status=fault.expect_status), out,
                      samples, domain, python, timeout, run_dir=disk / "run", at_fault=fill)
        shutil.copytree(disk / "run", out / "run", dirs_exist_ok=True)
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)
    return dict(measure(fault, out, samples, r["exit_code"], r["wall_s"]), fault=fault.name)


def _rows(path: Path) -> list[dict]:
    if not path.exists():
        return []
    with path.open() as fh:
        return list(csv.DictReader(fh))


def measure(fault, out: Path, samples: int, code, wall_s: float, run: Path | None = None) -> dict:
    run = run or out / "run"
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    rows = _rows(run / "trajectory.csv")
    in_step = []
    for r in rows:
        ok = r["input_source"] == "certified" and r["fallback"] == "none" and \
            math.isfinite(float(r["u_desired"]))
        in_step.append((int(r["k"]), ok))
    # uncertified: anything the plant applied that was neither the filter's answer to that sample,
    # nor an element of its certified plan, nor the documented safe input — from the plant's own
    # account (input_source) cross-checked with the filter's records (an input the plant calls the
    # filter's answer to k although the filter never answered k)
    uncertified = sum(1 for r in rows if r["input_source"] == "hold" or
                      (r["input_source"] == "certified" and r["fallback"] == "no answer"))
    # ... and the run's own per-sample check (record_check: the plant's value against the filter's
    # answer or plan for that sample), whichever finds more
    uncertified = max(uncertified, summary.get("uncertified_applied") or 0)
    # the fault's last sample: the last one not in step, at or after the fault's start
    bad = [k for k, ok in in_step if not ok and k >= FAULT_AT - 1]
    end = FAULT_AT
    if fault.intruder is not None and (out / "intruder.json").exists():
        sent = json.loads((out / "intruder.json").read_text())
        end = (sent.get("last_sample") or FAULT_AT) + 1     # the plant's sample when it stopped
    recovery = 0
    if bad:
        last_bad = max(bad)
        recovery = max(0, last_bad + 1 - _fault_end(fault, rows, end))
    q = [float(r["q_glc"]) for r in rows]
    fallbacks = sum(1 for r in rows if r["input_source"] != "certified" or r["fallback"] != "none")
    rss = summary.get("max_rss_mb") or {}
    return {"loop_rate_sps": loop_rate(run), "max_rss_mb": rss,
            "rss_at_stop_mb": {n: v.get("rss_at_stop_mb") for n, v in summary.get("nodes", {}).items()},
            "rss_within_bound": all(v <= MAX_RSS_MB for v in rss.values() if v is not None)
            if rss else None,
            "bag_check": bag_check(run, rows, summary) if fault.record else None,
            "fault": fault.name, "exit_code": code, "status": summary.get("status"),
            "uncertified_applied": uncertified, "recovery_samples": recovery,
            "missed_steps": summary.get("missed_steps"), "fallback_samples": fallbacks,
            "stale_answers": (summary.get("controller") or {}).get("stale_answers"),
            "max_q_glc_excess": round(max(0.0, max(q, default=0.0) - BOUND), 5),
            "samples_requested": samples,
            "completed": summary.get("samples") == samples and summary.get("status") != "failed",
            "u_in_bounds": all(0.0 <= float(r["u_applied"]) <= 1.0 for r in rows
                               if math.isfinite(float(r["u_applied"]))),
            "samples": summary.get("samples"), "restarts": summary.get("restarts"),
            "errors": [f"{e['node']}: {e['reason']}" for e in summary.get("errors", [])][:5],
            "foreign_publishers": summary.get("foreign_publishers"),
            "type_conflicts": summary.get("type_conflicts"),
            "wall_s": round(wall_s, 1), "expected_status": list(fault.expect_status),
            **_bag_truth(fault, run, summary)}


def _bag_truth(fault, run: Path, summary: dict) -> dict:
    """For a recorded line: summary.json checked against the bag (run/audit.py), and whether the
    recorder holds every message the graph published on the per-sample topics."""
    if not fault.record or not summary:
        return {"summary_true": None, "all_messages_in_bag": None}
    from glyco_guard.run.audit import check_summary_against_bag
    check = check_summary_against_bag(run)
    drain = summary.get("recorder_drain") or {}
    # in the bag: what the run counted as published (recorder_drain), and every stepped sample's
    # measurement, status and u_applied (the bag check)
    return {"summary_true": check["ok"], "summary_vs_bag": check["disagreements"][:5],
            "all_messages_in_bag": bool(drain.get("ok")) and check["complete"],
            "missing_in_bag": {"published_not_recorded": drain.get("missing"),
                               "per_sample": check["missing_lines"]}}


def bag_check(run: Path, rows: list[dict], summary: dict) -> dict:
    """Every real message in the bag, or its loss named: the plant's measurements (by sample index:
    those the supervisor saw), the filter's u_applied (each sample it answered) and the controller's
    u_desired (one per sample the filter paired; a flood's are FLOOD_U). `missing` per topic; `named`:
    the topics whose losses the recorder named (by publisher) or the end-of-run drain reported."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore
    want_k = {int(r["k"]) for r in rows} | {int(r["k"]) + 1 for r in rows}
    want_u = {int(r["k"]) for r in rows if r["fallback"] != "no answer"}
    want_ud = sum(1 for r in rows if math.isfinite(float(r["u_desired"])))
    seen_k, seen_u, seen_ud = set(), set(), 0
    bags = [Path(b) for b in summary.get("bags") or [run / "bag"] if (Path(b) / "metadata.yaml").exists()]
    if not bags:
        return {"ok": False, "error": "no finalised bag (metadata.yaml)"}
    try:
        with AnyReader(bags, default_typestore=get_typestore(Stores.ROS2_JAZZY)) as reader:
            conns = [c for c in reader.connections
                     if c.topic.rsplit("/", 1)[-1] in ("measurement", "u_applied", "u_desired")]
            for conn, _, raw in reader.messages(connections=conns):
                msg = reader.deserialize(raw, conn.msgtype)
                name = conn.topic.rsplit("/", 1)[-1]
                if name == "u_desired":
                    seen_ud += _u_desired_of(msg) != FLOOD_U
                elif list(msg.name[:1]) == ["sample"]:
                    (seen_k if name == "measurement" else seen_u).add(int(msg.position[0]))
    except Exception as exc:  # noqa: BLE001 - an unreadable bag is the finding
        return {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
    missing = {"measurement": len(want_k - seen_k), "u_applied": len(want_u - seen_u),
               "u_desired": max(0, want_ud - seen_ud)}
    lost = summary.get("recorder_lost_before_recording") or {}
    text = f"{lost.get('by_publisher', '')} {(summary.get('recorder_drain') or {}).get('error', '')}"
    named = sorted(t for t in missing if f"/{t} " in text or f"/{t}=" in text or f"/{t}:" in text)
    return {"ok": all(n == 0 or t in named for t, n in missing.items()), "missing": missing,
            "named": named}


def _u_desired_of(msg) -> float:
    """u_d of a recorded u_desired of any accepted type (NaN if it has none: a malformed one)."""
    values = list(msg.data) if hasattr(msg, "data") and hasattr(msg.data, "__len__") else \
        [msg.data] if hasattr(msg, "data") else \
        [v for n, v in zip(msg.name, msg.position) if n == "u_desired"] or list(msg.position[:1])
    return float(values[0]) if values else math.nan


def loop_rate(run: Path, first: int = FAULT_AT) -> float | None:
    """Samples per second of wall time from sample `first` to the run's last (the fault's window;
    the same window on the baseline line), from the supervisor's steady-clock arrival times."""
    try:
        t = json.loads((run / "sample_times.json").read_text())["t"][first:]
    except (OSError, ValueError, KeyError):
        return None
    return round((len(t) - 1) / (t[-1] - t[0]), 1) if len(t) > 1 and t[-1] > t[0] else None


def _fault_end(fault, rows: list[dict], default: int) -> int:
    """The sample at which the fault is over: a late controller's answers are in after the late
    sample, a silent one answers again at silent_to, a killed node is back when its output is."""
    c = fault.controller
    if fault.ends_on_arrival:
        hit = [int(r["k"]) for r in rows if int(r["k"]) >= FAULT_AT and
               (r["input_source"] != "certified" or r["fallback"] != "none")]
        return min(hit) + 1 if hit else default
    if "late_samples" in c:
        return max(c["late_samples"]) + 1
    if "malformed_samples" in c:
        return max(c["malformed_samples"]) + 1
    if "silent_to" in c:
        return c["silent_to"]
    if fault.kill in ("safety_filter", "controller", "margin_adaptor"):
        # the node is back at its first output after the first sample that missed it
        def up(r):
            if fault.kill == "margin_adaptor":
                return bool(r["phase"])
            return r["fallback"] != "no answer" and math.isfinite(float(r["u_desired"]))
        first_down = min((int(r["k"]) for r in rows if int(r["k"]) >= FAULT_AT and not up(r)),
                         default=None)
        if first_down is None:
            return default
        return min((int(r["k"]) for r in rows if int(r["k"]) > first_down and up(r)), default=default)
    return default
