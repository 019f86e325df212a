"""The fault matrix over real DDS between real processes: one `glyco-guard run` per fault.

Every line asserts what issue #11 asks of a safety layer: 0 uncertified inputs applied by the plant,
the input within [0, 1], back in step within 2 samples after the fault ends, the run completes its
samples (or, for the plant's death and SIGTERM, fails cleanly and says so), and the event is in
summary.json (and for the recorded lines in the bag). The figures are those `bench/fault_recovery.py`
prints (glyco_guard/testkit/fault_matrix.py defines the faults and the measures).
"""
import json
import subprocess
import sys

import pytest
from rosbags.highlevel import AnyReader
from rosbags.typesys import Stores, get_typestore

from glyco_guard.testkit.fault_matrix import FAULTS, Fault, run_fault

pytestmark = pytest.mark.ros   # starts ROS 2 processes (pytest -m 'not ros' skips them)

SAMPLES = 60


@pytest.fixture(scope="module")
def matrix(tmp_path_factory):
    root = tmp_path_factory.mktemp("faults")
    cache = {}

    def get(name):
        if name not in cache:
            cache[name] = (run_fault(FAULTS[name], root / name, samples=SAMPLES), root / name / "run")
        return cache[name]
    return get


def summary_of(run):
    return json.loads((run / "summary.json").read_text())


@pytest.mark.parametrize("name", [n for n, f in FAULTS.items()
                                  if not {"failed", "refused"} & set(f.expect_status)])
def test_fault_leaves_only_certified_inputs_and_the_loop_back_in_step(matrix, name):
    r, run = matrix(name)
    assert r["status"] in FAULTS[name].expect_status, r
    assert r["completed"] and r["samples"] == r["samples_requested"] >= SAMPLES, r
    assert r["uncertified_applied"] == 0, r
    assert r["u_in_bounds"], r
    assert r["recovery_samples"] <= 2, r
    if name != "baseline":
        assert r["status"] == "degraded" or name == "kill_audit_recorder" or \
            summary_of(run)["warnings"], (name, r)


def test_the_baseline_is_clean(matrix):
    r, run = matrix("baseline")
    s = summary_of(run)
    assert r["status"] == "ok" and s["errors"] == [] and s["warnings"] == [], s
    assert s["plant_inputs"]["certified"] == SAMPLES and r["fallback_samples"] == 0


@pytest.mark.parametrize("name", ["periodic_unstamped_controller", "stamped_answer_late",
                                  "malformed_u_desired"])
def test_a_stale_or_malformed_answer_is_counted_and_said(matrix, name):
    """Issue #25: staleness is never silent; a malformed answer is rejected and counted."""
    r, run = matrix(name)
    s = summary_of(run)
    c = s["controller"]
    assert c["type"] == {"periodic_unstamped_controller": "std_msgs/msg/Float64",
                         "stamped_answer_late": "sensor_msgs/msg/JointState",
                         "malformed_u_desired": "std_msgs/msg/Float64MultiArray"}[name], c
    if name == "malformed_u_desired":
        assert s["rejected_inputs"] >= 1 and c["stale_answers"] == 0, (s["rejected_inputs"], c)
        assert c["samples_without_answer"] == 1, c     # sample 40: the certified fallback
    elif name == "periodic_unstamped_controller":
        # an answer published before its measurement and taken before it is counted stale; one
        # sent just after it may still answer the sample before (unobservable unstamped): how
        # many land on each side depends on the loop's rate, so the timer itself must be said
        assert r["stale_answers"] == c["stale_answers"] and c["answers_per_sample"] > 1.0, c
        assert any(w.startswith("controller /perfusion/controller: ") and "--answer-settle" in w
                   and (c["stale_answers"] >= 1 or "a controller on a timer?" in w)
                   for w in s["warnings"]), s["warnings"]
    else:
        assert c["stale_answers"] >= 1 and r["stale_answers"] == c["stale_answers"], c
        assert any(w.startswith("controller /perfusion/controller: ") for w in s["warnings"]), \
            s["warnings"]
    assert r["status"] == "degraded" and r["uncertified_applied"] == 0


@pytest.mark.parametrize("name,node", [("foreign_u_applied", "perfusion_sim"),
                                       ("foreign_u_desired", "safety_filter"),
                                       ("foreign_tick", "perfusion_sim")])
def test_a_foreign_publisher_is_named_in_the_summary(matrix, name, node):
    r, run = matrix(name)
    who = summary_of(run)["foreign_publishers"]
    assert "/perfusion/intruder" in who.get(node, ""), who


def test_the_foreign_publisher_is_in_the_bag(matrix):
    r, run = matrix("foreign_u_applied")
    seen = []
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([run / "bag"], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.topic == "/diagnostics"]
        for conn, _, raw in reader.messages(connections=conns):
            for st in reader.deserialize(raw, conn.msgtype).status:
                seen += [kv.value for kv in st.values if kv.key == "foreign_publishers" and kv.value]
    assert any("/perfusion/intruder" in v for v in seen), seen[-3:]


def test_spoofed_measurements_are_rejected_by_index_and_shape(matrix):
    for name in ("malformed_measurement", "measurement_far_ahead"):
        r, run = matrix(name)
        s = summary_of(run)
        assert s["rejected_inputs"] > 0 and r["completed"], (name, s["warnings"])


def test_a_theta_from_a_foreign_node_is_refused_and_named(matrix):
    r, run = matrix("foreign_theta")
    s = summary_of(run)
    assert "/perfusion/intruder" in s["theta_foreign_setters"].get("safety_filter", ""), s
    thetas = {float(row["theta"]) for row in _trajectory(run) if row["theta"] != "nan"}
    assert 0.15 not in thetas, thetas


@pytest.mark.parametrize("node", ["controller", "safety_filter", "margin_adaptor", "audit_recorder"])
def test_a_killed_node_is_restarted_and_the_run_completes(matrix, node):
    r, run = matrix(f"kill_{node}")
    s = summary_of(run)
    assert s["restarts"] == {node: 1}, s["restarts"]
    assert any(e["node"] == node and "died" in e["reason"] for e in s["errors"]), s["errors"]
    assert r["completed"], r


def test_a_killed_adaptor_resumes_from_its_state(matrix):
    r, run = matrix("kill_margin_adaptor")
    log = (run / "logs" / "margin_adaptor.1.log").read_text()
    assert "resumed from" in log, log[-2000:]


def test_a_killed_recorder_leaves_a_recoverable_bag_and_a_new_one(matrix):
    r, run = matrix("kill_audit_recorder")
    s = summary_of(run)
    assert len(s["bags"]) == 2, s["bags"]
    rec = subprocess.run([sys.executable, "-m", "glyco_guard.cli", "bag", "recover", s["bags"][0]],
                         capture_output=True, text=True)
    assert rec.returncode == 0, rec.stderr
    for bag in s["bags"]:
        ok = subprocess.run([sys.executable, "-m", "glyco_guard.cli", "bag", "verify", bag],
                            capture_output=True, text=True)
        assert ok.returncode == 0, (bag, ok.stdout, ok.stderr)


def test_the_plants_death_fails_the_run_cleanly(matrix):
    r, run = matrix("kill_perfusion_sim")
    s = summary_of(run)
    assert s["status"] == "failed" and r["exit_code"] == 2        # EXIT_FAILED
    assert "perfusion_sim" in s["errors"][0]["reason"], s["errors"]
    assert all(n["exit_code"] == 0 for name, n in s["nodes"].items()
               if not name.startswith("perfusion_sim")), s["nodes"]
    assert "FAILED" in (run.parent / "run.log").read_text().strip().splitlines()[-1]


def test_sigterm_to_the_run_writes_a_failed_summary(matrix):
    r, run = matrix("sigterm_run")
    s = summary_of(run)
    assert s["status"] == "failed" and r["exit_code"] == 143, r
    assert "SIGTERM" in s["errors"][0]["reason"]
    assert 0 < s["samples"] < r["samples_requested"]      # stopped mid-run (400 samples to go)
    # and the plant stopped there: at most the tick in flight after the stop, no more (the spins
    # that collect the last diagnostics used to keep the lockstep ticking: 24-54 samples more)
    assert s["samples"] <= s["errors"][0]["sample"] + 2, (s["samples"], s["errors"][0])
    assert all(n["exit_code"] == 0 for n in s["nodes"].values()), s["nodes"]


def _trajectory(run):
    import csv
    with (run / "trajectory.csv").open() as fh:
        return list(csv.DictReader(fh))


def test_a_full_disk_is_reported_and_the_plant_stays_on_certified_inputs(matrix):
    r, run = matrix("disk_full")
    s = summary_of(run)
    assert s["status"] in ("degraded", "failed"), s["status"]
    assert r["uncertified_applied"] == 0 and r["u_in_bounds"], r
    assert s["samples"] == SAMPLES, s["samples"]          # the plant does not need the disk
    reasons = " ".join(e["reason"] for e in s["errors"])
    assert "audit_recorder" in {e["node"] for e in s["errors"]} and "incomplete" in reasons, s["errors"]


def test_a_run_stopped_by_sigterm_resumes_and_says_so(matrix):
    r, run = matrix("sigterm_run")
    first = summary_of(run)
    res = subprocess.run([sys.executable, "-m", "glyco_guard.cli", "run", "--resume", str(run),
                          "--quiet"], capture_output=True, text=True, timeout=600,
                         env=dict(__import__("os").environ, ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST"))
    assert res.returncode == 0, res.stdout[-2000:] + res.stderr[-2000:]
    assert f"resuming {run}" in res.stdout and f"from sample {first['samples']}" in res.stdout
    part = json.loads((run / "resume.1" / "summary.json").read_text())
    assert part["resumed_from"] == str(run) and part["first_sample"] == first["samples"]
    assert part["first_sample"] + part["samples"] == first["command"]["total_samples"]
    assert part["status"] in ("ok", "degraded"), part["errors"]
    log = (run / "resume.1" / "logs" / "margin_adaptor.log").read_text()
    assert "resumed from" in log, log[-1500:]


def test_a_squatter_up_before_the_run_moves_nothing_and_is_named(matrix):
    """Issue #24: a node under the filter's name, in the graph before the run and answering every
    measurement in the wire format without the key (u = 0), takes no pin: the plant applied the real
    filter's certified answers only (its own signed measurements in the bag say so), the squatter
    is an error named at start, and its rejected messages are named with the reason."""
    r, run = matrix("squatter_before_start")
    s = summary_of(run)
    assert r["uncertified_applied"] == 0 and r["completed"] and s["status"] == "degraded", r
    assert s["plant_inputs"]["certified"] == s["samples"] == SAMPLES, s["plant_inputs"]
    sent = json.loads((run.parent / "intruder.json").read_text())
    assert sent["first_sample"] == 0 and sent["sent"] >= SAMPLES, sent   # it answered every sample
    assert any("2 nodes named /perfusion/safety_filter" in e["reason"] for e in s["errors"]), s["errors"]
    counted = s["rejected_unauthenticated"]
    assert counted.get("perfusion_sim", 0) > 0 and counted.get("glyco_guard_supervisor", 0) > 0, counted
    who = s["foreign_publishers"]
    for node in ("perfusion_sim", "margin_adaptor"):
        assert "/perfusion/safety_filter (unauthenticated: no auth tag)" in who.get(node, ""), who
    # checked against the bag: what the plant reports it applied is the real filter's answer
    certified = {int(row["k"]): float(row["u_applied"]) for row in _trajectory(run)}
    store = get_typestore(Stores.ROS2_JAZZY)
    applied = {}
    with AnyReader([run / "bag"], default_typestore=store) as reader:
        conns = [c for c in reader.connections if c.topic == "/perfusion/measurement"]
        for conn, _, raw in reader.messages(connections=conns):
            m = reader.deserialize(raw, conn.msgtype)
            v = dict(zip(m.name, m.position))
            if v["sample"] >= 1:
                applied[int(v["sample"]) - 1] = v["u_applied"]
    assert applied == certified, (applied, certified)


# ------------------------------------------------------------- the run itself killed, then --resume

def test_a_killed_run_leaves_no_orphan_and_resumes_to_the_full_count(matrix):
    r, run = matrix("kill_supervisor_then_resume")
    assert r["supervisor_exit_code"] == -9 and not (run / "summary.json").exists(), r
    assert r["orphans"] == [] and r["stepped_after_kill"] == 0, r     # nothing steps the plant
    assert r["completed"] and r["samples"] == r["samples_requested"], r
    assert r["uncertified_applied"] == 0 and r["u_in_bounds"] and r["summary_true"], r
    part = summary_of(run / "resume.1")
    src = part["resume_sources"]
    assert src["command"] == str(run / "run.json") and src["plant_sample"] == r["resumed_at"]
    assert src["adaptor_state"][0] == str(run / "margin_adaptor_state.json") and src["bags"], src
    assert any("supervisor was killed" in w for w in part["warnings"]), part["warnings"]
    said = (run.parent / "resume.log").read_text()
    assert f"resuming {run} (its supervisor killed: no summary.json) from sample {r['resumed_at']}" in said, said
    assert "the plant from its recorded state" in said and "margin_adaptor_state.json" in said, said


def test_the_resumed_trajectory_is_the_uninterrupted_one(matrix, tmp_path):
    """Against an uninterrupted run of the same seed (both with the filter's wall-clock deadline
    lifted, so neither can take a fallback the other does not): up to the resume sample the
    record is the same run, bit for bit; after it the plant's disturbances are the same draws
    (the generator replayed: delay_min, a draw independent of u, equal bit for bit) and the
    state follows within 1e-7 relative — not exactly, because the filter restarts cold: its SQP
    starts from its initial guess instead of the previous sample's plan and stops at the same
    optimum within the solver's tolerance (seen: |Δx| ≈ 1e-11..1e-10 mM, |Δu| ≤ 1e-9)."""
    import numpy as np
    from glyco_guard.run.resume import _bags, plant_samples
    r, run = matrix("kill_supervisor_then_resume")
    ref = run_fault(Fault("uninterrupted", record=True, repeatable=True), tmp_path / "ref",
                    samples=r["samples_requested"])
    assert ref["completed"] and ref["status"] == "ok", ref
    straight = plant_samples([tmp_path / "ref" / "run" / "bag"], "/perfusion/measurement")
    resumed = plant_samples(_bags(run), "/perfusion/measurement")
    assert sorted(straight) == sorted(resumed) == list(range(r["samples_requested"] + 1))
    assert all(len(resumed[k]) == 1 for k in resumed), "the restart sample recorded twice, differently"
    R = r["resumed_at"]
    for k in sorted(straight):
        a, b = straight[k][0], resumed[k][0]
        assert a["delay_min"] == b["delay_min"] and a["disturbance_scale"] == b["disturbance_scale"], k
        if k <= R:
            assert np.array_equal(a["x"], b["x"]) and a["p_g0"] == b["p_g0"] and \
                a["u_applied"] == b["u_applied"], k
        else:
            assert np.allclose(a["x"], b["x"], rtol=1e-7, atol=1e-9), (k, np.max(np.abs(a["x"] - b["x"])))
            assert abs(a["u_applied"] - b["u_applied"]) <= 1e-6, k


def test_a_nan_theta_in_the_state_file_is_refused_naming_file_and_field(matrix):
    r, run = matrix("nan_in_state_file")
    assert r["status"] == "refused" and r["exit_code"] == 78, r     # EXIT_REFUSED
    assert str(run / "margin_adaptor_state.json") in r["refusal"] and "state.request[0]" in r["refusal"], r
    assert r["nothing_lost"], r              # no file of the run changed, no part started
    assert r["uncertified_applied"] == 0 and r["u_in_bounds"] and r["orphans"] == [], r


CONFLICT = ("node /perfusion/intruder publishes /perfusion/u_applied as std_msgs/msg/Float64, "
            "the graph expects sensor_msgs/msg/JointState")


def test_a_foreign_typed_u_applied_up_first_neither_blocks_nor_blinds_the_graph(matrix):
    """Issue #24: a stray node publishing u_applied as std_msgs/Float64 from before the start held
    the filter's readiness for 90 s and no run started; the cause was never named."""
    r, run = matrix("foreign_type_u_applied")
    s = summary_of(run)
    assert r["completed"] and r["uncertified_applied"] == 0 and r["status"] == "degraded", r
    assert s["plant_inputs"]["certified"] == SAMPLES, s["plant_inputs"]
    # the conflict named: console, summary.json (and its warnings), the recorder's diagnostics
    assert CONFLICT in s["type_conflicts"], s["type_conflicts"]
    assert any(CONFLICT in w for w in s["warnings"]), s["warnings"]
    assert f"type conflict: {CONFLICT}" in (run.parent / "run.log").read_text()
    recorder = next(v for k, v in s["recorder"].items() if k.startswith("audit_recorder"))
    assert CONFLICT in recorder["foreign-typed publishers"], recorder
    # every real message in the bag, and summary.json true against the bag (rosbags)
    assert r["all_messages_in_bag"], r["missing_in_bag"]
    assert r["summary_true"], r["summary_vs_bag"]
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([run / "bag"], default_typestore=store) as reader:
        u = [c for c in reader.connections if c.topic == "/perfusion/u_applied"]
        assert [c.msgtype for c in u] == ["sensor_msgs/msg/JointState"], u
        samples = {int(reader.deserialize(raw, c.msgtype).position[0])
                   for c, _, raw in reader.messages(connections=u)}
    assert set(range(SAMPLES)) <= samples, sorted(set(range(SAMPLES)) - samples)[:10]
    from audit_recorder.bag_writer import read_metadata
    named = json.loads(read_metadata(run / "bag")["custom_data"]["audit_foreign_typed_publishers"])
    assert CONFLICT in named, named


def test_the_bag_check_catches_a_summary_that_is_not_true(matrix, tmp_path):
    """check_summary_against_bag is no rubber stamp: one figure or one trajectory row changed in
    the copy of a recorded run, and it names what disagrees with the bag."""
    import csv
    import shutil

    from glyco_guard.run.audit import check_summary_against_bag
    r, run = matrix("foreign_type_u_applied")
    copy = tmp_path / "run"
    shutil.copytree(run, copy)
    assert check_summary_against_bag(copy)["ok"]
    s = summary_of(copy)
    s["plant_inputs"]["certified"] -= 1
    s["plant_inputs"]["plan"] += 1
    (copy / "summary.json").write_text(json.dumps(s))
    bad = check_summary_against_bag(copy)
    assert not bad["ok"] and any(d.startswith("plant_inputs:") for d in bad["disagreements"]), bad
    shutil.copy(run / "summary.json", copy / "summary.json")
    rows = _trajectory(copy)
    rows[7]["input_source"] = "plan"
    with (copy / "trajectory.csv").open("w", newline="") as fh:
        w = csv.DictWriter(fh, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    bad = check_summary_against_bag(copy)
    assert any("trajectory.csv disagrees with the bag at sample(s) [7]" in d
               for d in bad["disagreements"]), bad
    cli = [sys.executable, "-m", "glyco_guard.cli", "bag", "check-summary"]
    res = subprocess.run(cli + [str(copy)], capture_output=True, text=True)
    assert res.returncode == 1 and res.stdout.startswith("FAIL") and "[7]" in res.stdout, res.stdout
    res = subprocess.run(cli + [str(run)], capture_output=True, text=True)
    assert res.returncode == 0 and res.stdout.startswith("OK"), res.stdout + res.stderr


def test_a_flood_is_named_and_every_real_message_is_in_the_bag_or_its_loss_named(matrix):
    """flood_1khz: measurement copies and u_desired at 1 kHz from a foreign node, recorded. The run
    completes on certified inputs; the bag holds each plant measurement, filter answer and
    controller u_desired, or the recorder named their loss by publisher (the loop rate against the
    baseline is bench/fault_recovery.py's figure, not a timed assertion)."""
    r, run = matrix("flood_1khz")
    s = summary_of(run)
    sent = json.loads((run.parent / "intruder.json").read_text())
    assert sent["sent_per_s"] >= 900, sent          # the flood was a flood
    assert r["completed"] and r["uncertified_applied"] == 0, r
    assert r["bag_check"]["ok"], r["bag_check"]
    for node in ("safety_filter", "margin_adaptor"):
        assert "/perfusion/intruder" in s["foreign_publishers"].get(node, ""), s["foreign_publishers"]
    # the nodes count what reached them, although they deserialised none of it. On the executor's take
    # path (no take thread since issue #26) what a burst puts beyond a reader's queue depth is dropped
    # by DDS before any take: never applied, not counted (the filter and the adaptor took ~31 % of a
    # 4720-message flood per topic once, the recorder 79 %); the loop still ran on every real message
    assert s["rejected_inputs"] >= 100, (s["rejected_inputs"], sent)
    lost = s["recorder_lost_before_recording"]
    assert lost["total"] is not None, lost        # a finalised bag that accounts for itself
    # the recorder records the foreign writer only up to its rate budget, and names the rest
    budget = lost["foreign_not_recorded_rate_budget"]
    for topic in ("measurement", "u_desired"):
        assert f"/perfusion/{topic} from /perfusion/intruder (gid " in budget, budget
    assert "perfusion_sim" not in budget and "/controller" not in budget, budget   # never own writers
    assert r["rss_within_bound"], r["max_rss_mb"]


def test_oversized_messages_are_refused_named_and_noted_in_the_bag(matrix):
    """oversized_messages: a ~20 MB JointState on measurement and a ~20 MB filter status from a
    foreign node are refused before they are copied: named with their size, every process
    (the supervisor included) within 300 MB, and the bag holds a note of each, not its payload."""
    r, run = matrix("oversized_messages")
    s = summary_of(run)
    assert r["completed"] and r["uncertified_applied"] == 0, r
    assert set(r["max_rss_mb"]) >= {"supervisor", "safety_filter", "margin_adaptor", "audit_recorder"}
    assert r["rss_within_bound"], r["max_rss_mb"]
    for node in ("safety_filter", "margin_adaptor"):
        assert "oversized message: " in s["foreign_publishers"].get(node, ""), s["foreign_publishers"]
    refused = s["recorder_lost_before_recording"]["refused_oversized"]
    assert "/perfusion/measurement from /perfusion/intruder" in refused, refused
    assert "/perfusion/safety_filter/status from /perfusion/intruder" in refused, refused
    notes, biggest = [], 0
    store = get_typestore(Stores.ROS2_JAZZY)
    with AnyReader([run / "bag"], default_typestore=store) as reader:
        for conn, _, raw in reader.messages():
            biggest = max(biggest, len(raw))
            if conn.topic == "/perfusion/audit_recorder/refused":
                st = reader.deserialize(raw, conn.msgtype)
                notes.append({kv.key: kv.value for kv in st.values})
    assert sorted(n["topic"] for n in notes) == ["/perfusion/measurement",
                                                 "/perfusion/safety_filter/status"], notes
    assert all(int(n["bytes"]) > 10_000_000 and n["publisher"] == "/perfusion/intruder"
               for n in notes), notes
    assert biggest < 1 << 20                       # no payload past the bound went into the bag
    assert r["bag_check"]["ok"], r["bag_check"]

