"""`run --resume` without processes: what the resume reads, and that every persisted value is checked
on load (the ROS side is in test/test_fault_matrix.py: kill_supervisor_then_resume, nan_in_state_file)."""
import argparse
import json

import pytest

from glyco_guard.run import resume as run_resume
from glyco_guard.run.plan import RESUMED_ARGS
from margin_adaptor_node.adaptor import Adaptor, AdaptorConfig
from perfusion_model.reactor import STATE_NAMES
from perfusion_sim.resume_point import ResumePoint, ResumePointError, read_resume_point, write_resume_point


def _point(**over):
    d = dict(sample=3, t_min=15.0, x=[1.0] * len(STATE_NAMES), u_applied=0.8, q_glc=1.5, p_g0=35.0,
             scales=[(0, 1.0), (2, 0.7)], source="bag", input_source="certified")
    d.update(over)
    return ResumePoint(**d)


def test_the_resume_point_round_trips_and_gives_each_steps_scale(tmp_path):
    write_resume_point(tmp_path / "p.json", _point())
    p = read_resume_point(tmp_path / "p.json")
    assert p == _point() and [p.scale_of(j) for j in range(4)] == [1.0, 1.0, 0.7, 0.7]


@pytest.mark.parametrize("edit, field", [
    (lambda d: d["x"].__setitem__("Glc", float("nan")), "field x.Glc"),
    (lambda d: d["x"].__setitem__("Glc", -1.0), "field x.Glc"),
    (lambda d: d["x"].pop("Glc"), "field x"),
    (lambda d: d.__setitem__("t_min", 16.0), "field t_min"),
    (lambda d: d.__setitem__("sample", -1), "field sample"),
    (lambda d: d.__setitem__("u_applied", 1.5), "field u_applied"),
    (lambda d: d.__setitem__("p_g0", float("inf")), "field p_g0"),
    (lambda d: d.__setitem__("scales", [[2, 1.0], [1, 0.7]]), "field scales[1]"),
    (lambda d: d.__setitem__("input_source", "guess"), "field input_source"),
])
def test_a_bad_resume_point_is_refused_naming_file_and_field(tmp_path, edit, field):
    path = tmp_path / "p.json"
    d = _point().to_dict()
    edit(d)
    path.write_text(json.dumps(d))
    with pytest.raises(ResumePointError) as err:
        read_resume_point(path)
    assert str(path) in str(err.value) and field in str(err.value), str(err.value)


def _killed_run(tmp_path, theta=None):
    """A run folder as a SIGKILL of the supervisor leaves it: run.json, the adaptor's state, no
    summary.json (no bag: nothing recorded yet)."""
    run = tmp_path / "run"
    run.mkdir()
    command = {k: None for k in RESUMED_ARGS} | {"config": [], "total_samples": 80}
    run_resume.write_run_file(run, command, adaptor=True)
    state = run / run_resume.STATE_FILE
    a = Adaptor(AdaptorConfig(), state)
    a.tell(0.5, a.theta_request, sample=1)
    if theta is not None:
        payload = json.loads(state.read_text())
        payload["state"]["request"][0] = theta
        state.write_text(json.dumps(payload))
    return run


def test_a_killed_run_without_any_record_of_its_plant_is_not_resumed(tmp_path):
    run = _killed_run(tmp_path)
    with pytest.raises(run_resume.ResumeError, match="no summary.json and no bag"):
        run_resume.plan(argparse.Namespace(resume=str(run)), RESUMED_ARGS, "/perfusion")


def test_a_nan_theta_is_refused_before_anything_and_nothing_changes(tmp_path):
    run = _killed_run(tmp_path, theta=float("nan"))
    before = {p: p.read_bytes() for p in run.iterdir()}
    with pytest.raises(run_resume.ResumeError) as err:
        run_resume.plan(argparse.Namespace(resume=str(run)), RESUMED_ARGS, "/perfusion")
    assert str(run / "margin_adaptor_state.json") in str(err.value)
    assert "state.request[0] = nan" in str(err.value)
    assert {p: p.read_bytes() for p in run.iterdir()} == before


@pytest.mark.parametrize("text, match", [
    (None, "no summary.json and no run.json"),
    ("{", "cannot be read as JSON"),
    (json.dumps({"format": "other"}), "not a glyco_guard.run file"),
    (json.dumps({"format": "glyco_guard.run", "command": {"scenario": "smoke"}}), "field command.config"),
    (json.dumps({"format": "glyco_guard.run", "command": {k: None for k in RESUMED_ARGS}
                 | {"config": [], "total_samples": 0}}), "field command.total_samples"),
])
def test_the_command_file_is_checked(tmp_path, text, match):
    run = tmp_path / "run"
    run.mkdir()
    if text is not None:
        (run / "run.json").write_text(text)
    with pytest.raises(run_resume.ResumeError, match=match):
        run_resume.plan(argparse.Namespace(resume=str(run)), RESUMED_ARGS, "/perfusion")


def test_the_plants_chain_ends_at_a_far_ahead_foreign_index():
    assert run_resume.last_chain_sample({0: [], 1: [], 3: [], 10**9: []}) == 3
    assert run_resume.last_chain_sample({}) is None


@pytest.mark.ros
def test_a_node_handed_a_nan_state_file_exits_78_once_naming_file_and_field(tmp_path):
    """Not the crash-respawn loop of before (loaded silently, crashed at its next write, respawned
    3x from the same file): the adaptor refuses to start with EXIT_REFUSED, which glyco-guard run
    does not respawn."""
    from glyco_ros.exit_codes import EXIT_REFUSED
    from ros_fixtures import domain, start
    run = _killed_run(tmp_path, theta=float("nan"))
    state = run / run_resume.STATE_FILE
    before = state.read_bytes()
    with domain() as did:
        node = start(["-m", "margin_adaptor_node.node", "--ros-args", "-p", f"state_path:={state}"],
                     did, tmp_path, "adaptor")
        code = node.wait(60)
    log = (tmp_path / "adaptor.log").read_text()
    assert code == EXIT_REFUSED, log[-2000:]
    assert f"FATAL: margin_adaptor: margin adaptor state file {state}" in log and \
        "state.request[0] = nan" in log, log[-2000:]
    assert state.read_bytes() == before


@pytest.mark.ros
def test_a_restarted_adaptor_that_refuses_its_state_fails_the_run_at_once(tmp_path):
    """The issue's loop: θ = NaN in the state file, the adaptor killed mid-run: its restart refuses
    the file (exit 78) and the run fails at once naming the field — not three respawns from the same
    file and a failure samples later."""
    import os
    import signal

    from glyco_guard.testkit.fault_matrix import FAULT_AT, Fault, run_fault
    out = tmp_path / "line"
    run = out / "run"

    def corrupt_and_kill():
        state = run / run_resume.STATE_FILE
        payload = json.loads(state.read_text())
        payload["state"]["request"][0] = float("nan")
        state.write_text(json.dumps(payload))
        os.kill(json.loads((run / "pids.json").read_text())["margin_adaptor"], signal.SIGKILL)
    r = run_fault(Fault("nan_then_restart", expect_status=("failed",)), out, samples=60,
                  at_fault=corrupt_and_kill)
    s = json.loads((run / "summary.json").read_text())
    assert r["status"] == "failed" and r["exit_code"] == 2, r     # EXIT_FAILED: did not complete
    first = s["errors"][0]["reason"]
    assert "margin_adaptor refused to start (exit code 78)" in first and "state.request[0] = nan" in first, \
        s["errors"]
    assert s.get("restarts", {}).get("margin_adaptor", 0) <= 1, s["restarts"]
    # at once: within the respawn and the refusing node's start (~1-2 s); without the adaptor the
    # lockstep ticks on its tick timeout, a few samples at today's loop rate (47 seen for a kill at 40)
    assert s["errors"][0]["sample"] <= FAULT_AT + 10 and r["uncertified_applied"] == 0, (s["errors"], r)
