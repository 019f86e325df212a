"""Any ROS controller, as it comes (issue #25): the examples/ controllers through `glyco-guard run`.

One case per way a user brings a controller: the event-driven example under its own node name
handed to the run (`--controller-cmd`) or started by the user beside the run (`--nodes` without
the controller, named by `--controller-node`), the periodic example (a 20 ms timer) on sim time, on
the steady clock, stamped (sensor_msgs/JointState) and as Float64MultiArray, a crash at sample 50
respawned by the run or restarted by the user, a NaN answer; the first three also in real time.
`run_case` runs one over real DDS (every node its own process) and `measure` reads what it left:
summary.json, the filter's per-sample record (samples.jsonl) and the controller's own log.
test/test_controller_interop.py asserts `problems()` is empty for a subset; bench/controller_interop.py
runs them all.

followed: the fraction of the run's samples k whose u_desired — the `u_d` the filter's record for k
says it used (samples.jsonl `filter` lines; trajectory.csv's `u_desired` column is the same) —
equals the answer the controller logged for k (`answer sample=<k> u=<repr>`, examples/). A NaN
answer rejected by the filter is still the controller's answer (both NaN). stale_seen: the samples
whose u_d is the controller's answer to an earlier sample, counted here independently of the
run's own `controller.stale_answers`, so a run that is silent about stale answers is caught.
"""
from __future__ import annotations

import json
import math
import os
import re
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from glyco_guard.proc.supervision import Child

REPO = Path(__file__).resolve().parents[2]
EXAMPLES = REPO / "examples"
NAMESPACE = "/perfusion"
TIME_SCALE = 0.001          # real time: 5 min x 0.001 = 0.3 s per sample
SETTLE_S = 0.05             # --answer-settle for the unstamped periodic cases: > 2 periods of 20 ms
CRASH_AT = 50
NAN_AT = 30
RECOVERY_MAX = 3            # crash cases: on the controller's answers again within this many samples
STALE_REMEDIES = ("stamp your answers", "answer each measurement")
ANSWER = re.compile(r"^answer sample=(\d+) u=(\S+)\s*$")
EXAMPLE_FILES = {"event": "event_pi_controller.py", "periodic": "periodic_pi_controller.py"}
NODE_NAMES = {"event": "my_pi", "periodic": "periodic_pi"}
RUN_NODES = "perfusion_sim,safety_filter,margin_adaptor"     # --nodes: the controller left out
USER_RESTARTS = 3           # the user gives up on a controller that keeps dying


@dataclass(frozen=True)
class Case:
    name: str
    example: str                       # "event" | "periodic" (examples/)
    start: str = "cmd"                 # "cmd": --controller-cmd | "user": started beside the run |
    #                                    "ours": the run's own P controller (it logs no answers)
    mode: str = "lockstep"             # "lockstep" | "realtime"
    params: dict = field(default_factory=dict)      # the example's -p name:=value
    controller_type: str = "Float64"   # --controller-type
    settle_s: float = 0.0              # --answer-settle
    crash_at: int | None = None        # the controller exits there; the run (cmd) or the user restarts it
    expect_status: tuple = ("ok",)
    min_followed: float | None = 0.99  # None: judged by recovery (crash cases)
    controller_node: str | None = None  # --controller-node for a cmd case ('': trust on first use)


def _rt(case: Case) -> Case:
    """The same case in real time (no /clock there: no use_sim_time)."""
    return Case(**{**case.__dict__, "name": case.name + "_realtime", "mode": "realtime",
                   "params": {k: v for k, v in case.params.items() if k != "use_sim_time"}})


_FIRST = [
    Case("event_cmd", "event"),
    Case("event_user", "event", start="user"),
    # the run gives its controller use_sim_time in lockstep; said here too, so the case is on sim
    # time whatever the run's params file matches
    Case("periodic_sim_time", "periodic", params={"use_sim_time": True}, settle_s=SETTLE_S),
]
CASES = {c.name: c for c in _FIRST + [
    Case("periodic_steady", "periodic", start="user", settle_s=SETTLE_S),
    Case("periodic_stamped", "periodic", params={"stamped": True}, controller_type="JointState",
         min_followed=1.0),
    Case("periodic_multiarray", "periodic", params={"multiarray": True},
         controller_type="Float64MultiArray", settle_s=SETTLE_S),
    Case("crash_respawned", "event", params={"crash_at": CRASH_AT}, crash_at=CRASH_AT,
         expect_status=("degraded",), min_followed=None),
    Case("crash_user_restart", "event", start="user", params={"crash_at": CRASH_AT},
         crash_at=CRASH_AT, expect_status=("ok", "degraded"), min_followed=None),
    Case("nan_once", "event", params={"nan_at": NAN_AT}, expect_status=("degraded",)),
    # trust on first use: the respawned child (a new writer) is pinned again
    Case("crash_respawned_tofu", "event", params={"crash_at": CRASH_AT}, crash_at=CRASH_AT,
         controller_node="", expect_status=("degraded",), min_followed=None),
] + [_rt(c) for c in _FIRST] + [
    # issue #25 item 4: real time starts clean with our own controller (no fallback at sample 0)
    Case("ours_realtime", "event", start="ours", mode="realtime", min_followed=None),
]}
# what CI runs (test/test_controller_interop.py): one of each kind of risk, <= 60 samples each
# (+ the README lines: event_cmd, and the periodic example as the run starts it, on sim time)
CI_CASES = ("event_user", "periodic_stamped", "periodic_multiarray", "crash_respawned",
            "event_cmd_realtime", "ours_realtime")

EXIT_OK, EXIT_DEGRADED = 0, 1     # glyco_ros/exit_codes.py (the contract of issue #25)


def _ros_params(params: dict) -> list[str]:
    out = []
    for k, v in params.items():
        out += ["-p", f"{k}:={str(v).lower() if isinstance(v, bool) else v}"]
    return out


def example_argv(case: Case, python: str = sys.executable) -> list[str]:
    """The example's command line, as a user writes it (its own --ros-args, if any)."""
    argv = [python, str(EXAMPLES / EXAMPLE_FILES[case.example])]
    return argv + (["--ros-args", *_ros_params(case.params)] if case.params else [])


def run_argv(case: Case, out: Path, samples: int, domain: int, python: str = sys.executable) -> list[str]:
    argv = [python, "-m", "glyco_guard.cli", "run", "--scenario", "smoke", "--samples", str(samples),
            "--no-record", "--out", str(out), "--domain", str(domain), "--progress-every", "1",
            "--mode", case.mode]
    if case.mode == "realtime":
        argv += ["--time-scale", str(TIME_SCALE)]
    if case.controller_type != "Float64":
        argv += ["--controller-type", case.controller_type]
    if case.settle_s:
        argv += ["--answer-settle", str(case.settle_s)]
    if case.start == "ours":
        return argv
    if case.start == "cmd":
        # no -r __node: the run makes the child the trusted node whatever it calls itself
        argv += ["--controller-cmd", " ".join(example_argv(case, python)),
                 "--controller-remap", "cmd:=u_desired"]
        return argv + ([] if case.controller_node is None else ["--controller-node", case.controller_node])
    return argv + ["--nodes", RUN_NODES, "--controller-node", NODE_NAMES[case.example]]


def _user_controller(case: Case, domain: int, log: Path, python: str) -> Child:
    """The user's own process beside the run: the run's domain and namespace, `cmd` remapped."""
    argv = example_argv(case, python)
    if "--ros-args" not in argv:
        argv.append("--ros-args")
    argv += ["-r", f"__ns:={NAMESPACE}", "-r", "cmd:=u_desired"]
    env = {k: v for k, v in os.environ.items() if not k.startswith("GLYCO_GUARD_")}
    env.update(ROS_DOMAIN_ID=str(domain), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               RMW_IMPLEMENTATION=os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"))
    return Child(argv, env=env, log_path=log, cwd=REPO)


def run_case(case: Case, out: Path, samples: int = 60, domain: int | None = None,
             python: str = sys.executable, timeout: float = 400.0) -> dict:
    """Run `case` into `out` (a fresh folder: out/run is the run's --out); returns `measure(...)`."""
    from glyco_guard.run.output import free_domain
    if case.crash_at is not None and samples < case.crash_at + 2 * RECOVERY_MAX:
        raise ValueError(f"{case.name}: {samples} samples leave no room after the crash at {case.crash_at}")
    out.mkdir(parents=True, exist_ok=True)
    with free_domain() as free:
        did = free if domain is None else domain
        env = dict(os.environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
                   RMW_IMPLEMENTATION=os.environ.get("RMW_IMPLEMENTATION", "rmw_fastrtps_cpp"))
        env.pop("ROS_DOMAIN_ID", None)
        t0 = time.monotonic()
        run = Child(run_argv(case, out / "run", samples, did, python), env=env,
                    log_path=out / "run.log", cwd=REPO)
        users: list[Child] = []
        code = None
        try:
            if case.start == "user":
                users.append(_user_controller(case, did, out / "controller.0.log", python))
            deadline = t0 + timeout
            while run.poll() is None and time.monotonic() < deadline:
                # the user restarts a controller that died (the run does not own it)
                if case.start == "user" and users[-1].poll() is not None and len(users) <= USER_RESTARTS:
                    users[-1].stop()
                    users.append(_user_controller(case, did, out / f"controller.{len(users)}.log",
                                                  python))
                time.sleep(0.05)
            code = run.poll()
        finally:
            run.stop(timeout=20)
            for u in users:
                u.stop(timeout=10)
    # the controller's own log: the user's processes, or the run's child (controller.<n>.log per
    # respawn); our own controller logs no answers
    logs = {"user": sorted(out.glob("controller.*.log")), "ours": [],
            "cmd": sorted((out / "run" / "logs").glob("controller*.log"))}[case.start]
    return measure(case, out / "run", samples, code, time.monotonic() - t0, logs,
                   user_restarts=max(0, len(users) - 1))


# ------------------------------------------------------------------------------------ measures
def controller_answers(logs) -> dict[int, list[float]]:
    """sample -> the answers the controller logged for it (every process: a restart may answer the
    sample it died on)."""
    out: dict[int, list[float]] = {}
    for log in logs:
        for line in Path(log).read_text(errors="replace").splitlines():
            m = ANSWER.match(line)
            if m:
                out.setdefault(int(m.group(1)), []).append(float(m.group(2)))
    return out


def filter_u_d(run: Path) -> dict[int, float]:
    """sample -> the u_desired the filter used (its last record of the sample; NaN: none or rejected)."""
    out: dict[int, float] = {}
    path = run / "samples.jsonl"
    if not path.exists():
        return out
    for line in path.read_text(errors="replace").splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue          # a line cut by a kill
        if "filter" in rec:
            v = rec.get("u_d")
            out[int(rec["filter"])] = math.nan if v is None else float(v)
    return out


def _same(a: float, b: float) -> bool:
    return a == b or (math.isnan(a) and math.isnan(b))


def follow_record(u_d: dict[int, float], answers: dict[int, list[float]], samples: int) -> dict:
    """Per sample: followed (u_d is the controller's answer to it) and stale (u_d is its answer to
    an earlier sample, not to this one); `recovery` helpers below use the list."""
    followed, stale = [], []
    earlier: dict[float, int] = {}      # an answer value -> the latest sample it answered
    for k in range(samples):
        mine = answers.get(k, [])
        u = u_d.get(k, math.nan)
        ok = any(_same(u, a) for a in mine)
        followed.append(ok)
        stale.append(not ok and math.isfinite(u) and u in earlier)
        for a in mine:
            if math.isfinite(a):
                earlier[a] = k
    return {"followed": followed, "stale": stale}


def recovery_samples(followed: list[bool], since: int) -> int | None:
    """Samples from `since` to the first one from which every later sample is followed (None:
    never back)."""
    for k in range(since, len(followed)):
        if all(followed[k:]):
            return k - since
    return None


def measure(case: Case, run: Path, samples: int, code, wall_s: float, logs,
            user_restarts: int = 0) -> dict:
    summary = json.loads((run / "summary.json").read_text()) if (run / "summary.json").exists() else {}
    answers = controller_answers(logs)
    rec = follow_record(filter_u_d(run), answers, samples)
    ctl = summary.get("controller") or {}
    warnings = [w if isinstance(w, str) else json.dumps(w) for w in summary.get("warnings", [])]
    return {"case": case.name, "mode": case.mode, "start": case.start, "example": case.example,
            "controller_type": case.controller_type,
            "completed": summary.get("samples") == samples and summary.get("status") != "failed",
            "status": summary.get("status"), "exit_code": code,
            "uncertified_applied": summary.get("uncertified_applied"),
            "fallbacks": summary.get("fallbacks"),
            "stale_answers": ctl.get("stale_answers"),
            "followed": round(sum(rec["followed"]) / samples, 4) if samples and logs else None,
            "wall_s": round(wall_s, 1),
            "samples": summary.get("samples"), "samples_requested": samples,
            "stale_seen": sum(rec["stale"]),
            "not_followed": [k for k, ok in enumerate(rec["followed"]) if not ok][:20] if logs else [],
            "recovery_samples": recovery_samples(rec["followed"], case.crash_at)
            if case.crash_at is not None else None,
            "answers_logged": sum(len(v) for v in answers.values()),
            "controller": ctl, "restarts": summary.get("restarts"), "user_restarts": user_restarts,
            "stale_warning": any(r in w for w in warnings for r in STALE_REMEDIES),
            "warnings": warnings[:5],
            "errors": [f"{e.get('node')}: {e.get('reason')}" for e in summary.get("errors", [])][:5],
            "expected_status": list(case.expect_status)}


def problems(case: Case, r: dict) -> list[str]:
    """What the issue's acceptance says of `case` and its result `r`; empty when it holds."""
    out = []
    if not r["completed"]:
        out.append(f"did not complete: {r['samples']} of {r['samples_requested']} samples, "
                   f"status {r['status']}, errors {r['errors']}")
    if r["uncertified_applied"] != 0:
        out.append(f"uncertified inputs applied: {r['uncertified_applied']}")
    if r["status"] not in case.expect_status:
        out.append(f"status {r['status']}, expected {case.expect_status}: {r['warnings'] or r['errors']}")
    want_code = {"ok": EXIT_OK, "degraded": EXIT_DEGRADED}.get(r["status"])
    if want_code is not None and r["exit_code"] != want_code:
        out.append(f"exit code {r['exit_code']} for status {r['status']} (documented: {want_code})")
    if case.min_followed is not None and (r["followed"] or 0) < case.min_followed:
        out.append(f"followed {r['followed']} < {case.min_followed} (not followed: {r['not_followed']})")
    if case.crash_at is not None and (r["recovery_samples"] is None or
                                      r["recovery_samples"] > RECOVERY_MAX):
        out.append(f"back on the controller's answers {r['recovery_samples']} samples after the crash "
                   f"at {case.crash_at} (at most {RECOVERY_MAX}; not followed: {r['not_followed']})")
    if not r["controller"]:
        out.append("summary.json has no `controller` block (answers, stale_answers, ...)")
    if case.crash_at is not None and not ((r["restarts"] or {}).get("controller") or r["user_restarts"]):
        out.append(f"the controller did not crash and restart (restarts {r['restarts']})")
    stale = (r["stale_answers"] or 0) > 0 or r["stale_seen"] > 0
    if r["stale_seen"] > 0 and not (r["stale_answers"] or 0) > 0:
        out.append(f"{r['stale_seen']} samples decided on an earlier sample's answer, but summary.json "
                   f"controller.stale_answers = {r['stale_answers']}")
    if stale and not r["stale_warning"]:
        out.append(f"stale answers without a warning naming the remedy {STALE_REMEDIES}: {r['warnings']}")
    return out

