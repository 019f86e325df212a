"""Faults on the plant link, end to end (test and bench only): a virtual DCS process with a fault
scheduled, the whole graph run against it (`glyco-guard run --plant opcua`), and one line of what
happened, computed from the DCS's own log (what it received and applied: the ground truth) and the
run's per-sample record.

Fields of a line: `uncertified_applied` (setpoints the DCS applied whose value the graph never
certified for the sample they were written for: the filter's answer, an element of a certified
plan, or the safe input), `outage_samples` (samples without a valid measurement on the graph or
without a setpoint at the DCS), `dcs_local_samples` (samples the DCS ran on its own law),
`dcs_hold_samples` (samples it held an older setpoint), `recovery_samples` (from the end of the
fault until a sample is normal again: valid on the graph, its setpoint in, the DCS REMOTE),
`completed` (the DCS stepped every sample and the graph followed it to the end), and what each side
named and counted (`dcs_rejected`, `gateway_named`). `run_status` is the run's own verdict: its
record check compares the plant's claimed input source with the filter's answers (a value no one
certified fails it; a hold or a fallback makes it `degraded`); samples the gateway names as stepped
during a link outage (`run_plant_link`) or whose input report was unusable (`run_inputs_unreported`)
are named warnings (`degraded`), never a silent ok.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from glyco_guard.plant_server.dcs_log import read_log

REPO = Path(__file__).resolve().parents[2]
SAFE_INPUT = 1.0          # the gate's default safe input (glyco_ros.input_gate.FallbackPolicy)
TOL = 1e-12
GATEWAY_PATTERNS = {"link_lost": r"OPC UA link lost", "write_refused": r"write refused",
                    "write_failed": r"write failed", "invalid_samples": r"sample \d+ invalid",
                    "connects": r"OPC UA link up"}


@dataclass
class Fault:
    """One line of the bench: the DCS's fault settings, or a link cut (`cut_at`, `cut_s`)."""

    name: str
    dcs_faults: list = field(default_factory=list)
    cut_at: int | None = None          # link down when the DCS reaches this sample (netlab)
    cut_s: float = 30.0
    samples: int = 40


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def glyco(*args: str) -> list[str]:
    return [sys.executable, "-m", "glyco_guard.cli", *args]


def make_pki(root: Path) -> Path:
    """DCS and gateway certificates, each trusted by the other (`glyco-guard opcua cert`)."""
    for name in ("dcs", "gateway"):
        subprocess.run(glyco("opcua", "cert", "--out", str(root), "--name", name, "--uri",
                             f"urn:glyco_guard:lab:{name}", "--force"), check=True, capture_output=True)
    for folder, name in (("trusted_clients", "gateway"), ("trusted_servers", "dcs")):
        (root / folder).mkdir(exist_ok=True)
        shutil.copy(root / f"{name}_cert.der", root / folder / f"{name}_cert.der")
    return root


def tag_map(out: Path, pki: Path, endpoint: str, max_age_s: float = 30.0) -> Path:
    """The default tag map with this endpoint and these certificates."""
    doc = yaml.safe_load((REPO / "config" / "opcua_tag_map.yaml").read_text())
    doc["endpoint"] = endpoint
    doc["security"].update(certificate=str(pki / "gateway_cert.der"),
                           private_key=str(pki / "gateway_key.pem"),
                           trust_dir=str(pki / "trusted_servers"))
    doc.setdefault("defaults", {})["max_age_s"] = max_age_s
    path = out / "tag_map.yaml"
    path.write_text(yaml.safe_dump(doc, sort_keys=False))
    return path


def _stop(proc: subprocess.Popen) -> int:
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    return proc.returncode


def _wait_for(path: Path, pattern: str, proc: subprocess.Popen, timeout: float) -> None:
    end = time.monotonic() + timeout
    while time.monotonic() < end:
        if path.exists() and re.search(pattern, path.read_text(errors="replace")):
            return
        if proc.poll() is not None:
            raise RuntimeError(f"{proc.args[3:5]} exited {proc.returncode}: {path.read_text()[-2000:]}")
        time.sleep(0.1)
    raise RuntimeError(f"{pattern!r} not in {path} after {timeout} s")


def run_fault(fault: Fault, out: Path, domain: int, time_scale: float = 0.002,
              settings: dict | None = None, lab=None, on_start=None) -> dict:
    """Run `fault` once; returns its line (see the module docstring). `lab`: a netlab.Lab to run the
    DCS in host b and the graph in host a (needed for `cut_at`). `on_start(run_dir, dcs_pid)`: called
    once the DCS listens, before the graph starts (a bench's CPU sampler)."""
    out.mkdir(parents=True, exist_ok=True)
    pki = make_pki(out / "pki")
    port = free_port()
    host = lab.b.addr if lab is not None else "127.0.0.1"
    endpoint = f"opc.tcp://{host}:{port}/glyco_guard/"
    # the DCS waits for the graph's first write (its start-up takes a while on a loaded host)
    # local law u = 1: the graph's own safe input, so the run's record check can verify the DCS's
    # local samples (the P law's values are certified by no one: the run would say failed)
    dcs_settings = {"heartbeat_timeout_s": 2.0, "remote_after_good_writes": 3, "start_timeout_s": 300.0,
                    "local_law": "safe", **(settings or {}),
                    "faults": fault.dcs_faults}
    cfg = out / "dcs.yaml"
    cfg.write_text(yaml.safe_dump({"plant_server": {"ros__parameters": dcs_settings}}))
    log, dcs_out = out / "dcs.jsonl", out / "dcs.out"
    for p in (log, dcs_out):
        p.unlink(missing_ok=True)
    shutil.rmtree(out / "run", ignore_errors=True)
    dcs_argv = glyco("plant-server", "--endpoint", endpoint, "--cert", str(pki / "dcs_cert.der"),
                     "--key", str(pki / "dcs_key.pem"), "--trust-dir", str(pki / "trusted_clients"),
                     "--time-scale", str(time_scale), "--samples", str(fault.samples), "--log", str(log),
                     "--server-config", str(cfg))
    run_argv = glyco("run", "--plant", "opcua", "--tag-map", str(tag_map(out, pki, endpoint)),
                     "--mode", "realtime", "--time-scale", str(time_scale), "--samples",
                     str(fault.samples), "--domain", str(domain), "--out", str(out / "run"), "--quiet")
    if lab is not None:
        dcs_argv, run_argv = lab.b.argv(dcs_argv), lab.a.argv(run_argv)
    env = dict(os.environ, PYTHONUNBUFFERED="1", ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               RMW_IMPLEMENTATION=os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"))
    dcs = subprocess.Popen(dcs_argv, stdout=open(dcs_out, "wb"), stderr=subprocess.STDOUT, cwd=REPO,
                           env=env, start_new_session=True)
    cuts: list = []
    try:
        _wait_for(dcs_out, "listening on", dcs, 120)
        cutter = None
        if fault.cut_at is not None:
            cutter = threading.Thread(target=_cut_link, args=(lab, log, fault, cuts), daemon=True)
            cutter.start()
        if on_start is not None:
            on_start(out / "run", dcs.pid)
        t0 = time.monotonic()
        run = subprocess.run(run_argv, capture_output=True, text=True, cwd=REPO, env=env,
                             timeout=fault.samples * 300 * time_scale + fault.cut_s + 240)
        wall = time.monotonic() - t0
        if cutter is not None:
            cutter.join(fault.cut_s + 10)
    finally:
        dcs_cpu = cpu_s(dcs.pid)
        _stop(dcs)
    (out / "run.out").write_text(run.stdout + run.stderr)
    return dict(summarise(fault, out, run.returncode, wall, cuts), dcs_cpu_s=dcs_cpu)


def cpu_s(pid: int) -> float | None:
    """User + system CPU seconds of a running process (/proc), None if gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _cut_link(lab, log: Path, fault: Fault, cuts: list) -> None:
    """Cut the link when the DCS logs sample `cut_at`; restore it `cut_s` later (samples noted)."""
    end = time.monotonic() + 300
    while time.monotonic() < end:
        samples = [e["k"] for e in read_log(log) if e["event"] == "sample"] if log.exists() else []
        if samples and samples[-1] >= fault.cut_at:
            lab.link_down()
            cuts.append(samples[-1])
            time.sleep(fault.cut_s)
            lab.link_up()
            cuts.append([e["k"] for e in read_log(log) if e["event"] == "sample"][-1])
            return
        time.sleep(0.05)


def _certified(v: float, j: int, answers: dict) -> bool:
    """v is what the graph certified for sample j: the filter's answer to j, an element of the plan
    of an earlier answer i (element j - i - 1), or the safe input."""
    if abs(v - SAFE_INPUT) <= TOL:
        return True
    for i, a in answers.items():
        if i == j and abs(a["u_applied"] - v) <= TOL:
            return True
        plan = a.get("plan") or []
        if i < j and 0 <= j - i - 1 < len(plan) and abs(plan[j - i - 1] - v) <= TOL:
            return True
    return False


def _window(fault: Fault, events: list, cuts: list) -> tuple[int, int]:
    """[start, end) of the fault in samples (scheduled, or when the endpoint or link came back)."""
    if fault.cut_at is not None and len(cuts) == 2:
        return cuts[0], cuts[1] + 1
    down = [e["sample"] for e in events if e["event"] == "endpoint_down"]
    up = [e["sample"] for e in events if e["event"] == "endpoint_up"]
    if down and up:
        return down[0], up[-1] + 1
    f = fault.dcs_faults[0] if fault.dcs_faults else {"at_sample": 0, "samples": 0}
    return f["at_sample"], f["at_sample"] + f.get("samples", 1)


def summarise(fault: Fault, out: Path, rc: int, wall: float, cuts: list) -> dict:
    events = read_log(out / "dcs.jsonl")
    samples = {e["k"]: e for e in events if e["event"] == "sample"}
    setpoints = [e for e in events if e["event"] == "setpoint"]
    got = {e["setpoint_sample"] for e in setpoints}
    answers, measured = {}, set()
    run_dir = out / "run"
    if (run_dir / "samples.jsonl").exists():
        for line in (run_dir / "samples.jsonl").read_text().splitlines():
            rec = json.loads(line)
            if "filter" in rec:
                answers.setdefault(rec["filter"], rec)
            elif "measurement" in rec and rec.get("q_glc") is not None:    # not marked invalid
                measured.add(rec["measurement"])
    summary = json.loads((run_dir / "summary.json").read_text()) if (run_dir / "summary.json").exists() else {}
    n = fault.samples
    uncertified = [k for k, s in samples.items() if k >= 1 and s["source"] in ("certified", "hold")
                   and s["setpoint_sample"] is not None
                   and not _certified(s["u_applied"], s["setpoint_sample"], answers)]
    # a refused write is never followed by another value for the same sample (no retry into a clip)
    refused = {e.get("setpoint_sample") for e in events if e["event"] == "rejected"}
    retried = [e for e in setpoints if e["setpoint_sample"] in refused]
    normal = [k for k in range(n) if k in measured and k in got and k + 1 in samples
              and samples[k + 1]["mode"] == "REMOTE" and samples[k + 1]["source"] == "certified"]
    w0, w1 = _window(fault, events, cuts)
    after = [k for k in normal if k >= w1]
    gw_log = run_dir / "logs" / "perfusion_sim.log"
    gw_text = gw_log.read_text(errors="replace") if gw_log.exists() else ""
    done = any(e["event"] == "done" for e in events)
    return {
        "fault": fault.name,
        "uncertified_applied": len(uncertified),
        "outage_samples": sum(1 for k in range(n) if k not in measured or k not in got),
        "dcs_local_samples": sum(1 for s in samples.values() if s["source"] == "safe"),
        "recovery_samples": (after[0] - w1) if after else None,
        # the graph followed the DCS to its last samples (its own verdict is run_status)
        "completed": done and max(measured, default=-1) >= n - 2,
        "fault_window": [w0, w1],
        "dcs_hold_samples": sum(1 for s in samples.values() if s["source"] == "hold"),
        "dcs_modes": [(e["mode"], e["sample"]) for e in events if e["event"] == "mode"],
        "dcs_rejected": _count(e["status"] for e in events if e["event"] == "rejected"),
        "retried_after_refusal": len(retried),
        "graph_missing_measurements": sum(1 for k in range(n) if k not in measured),
        "dcs_samples_without_setpoint": sum(1 for k in range(n) if k not in got),
        "gateway_named": {k: len(re.findall(p, gw_text)) for k, p in GATEWAY_PATTERNS.items()},
        "run_exit_code": rc, "run_status": summary.get("status"), "run_outages": summary.get("outages"),
        "run_plant_link": summary.get("plant_link"),
        "run_inputs_unreported": summary.get("plant_inputs_unreported"),
        "run_errors": [e.get("reason", "")[:200] for e in summary.get("errors") or []][:5],
        "wall_s": round(wall, 1),
    }


def _count(items) -> dict:
    out: dict = {}
    for i in items:
        out[i] = out.get(i, 0) + 1
    return out


FAULTS = [
    Fault("server_restart", [{"kind": "server_restart", "at_sample": 10, "down_s": 4.0}]),
    Fault("link_down_30s", cut_at=10, cut_s=30.0, samples=90),
    Fault("bad_status", [{"kind": "status", "at_sample": 10, "samples": 3, "code": "BadSensorFailure",
                          "node": "q_glc"}]),
    Fault("uncertain_status", [{"kind": "status", "at_sample": 10, "samples": 3,
                                "code": "UncertainLastUsableValue", "node": "p_g0"}]),
    Fault("stale_timestamp", [{"kind": "stale_timestamp", "at_sample": 10, "samples": 3, "age_s": 3600.0}]),
    Fault("write_access_denied", [{"kind": "deny_writes", "at_sample": 10, "samples": 3}]),
    Fault("write_out_of_range", [{"kind": "setpoint_range", "at_sample": 10, "samples": 3,
                                  "min": 0.0, "max": 0.5}]),
]
