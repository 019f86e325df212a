"""The fault matrix: one `glyco-guard run` per fault, with the fault injected over real DDS.

Each line runs the smoke scenario through the whole graph (every node its own process) with short
watchdogs (`fault_params`), our P law as a replaceable controller (`glyco_guard.testkit.faults controller`),
and one fault: a late or silent controller, a second process publishing on a safety-critical topic
(also under the plant's own node name, or under the filter's and up before the run, without the
run's key: `squatter_before_start`), a SIGKILL of one node mid-run, SIGTERM to the run itself,
a SIGKILL of the run itself followed by `--resume` (also with a NaN θ put into the adaptor's state).
This module is the table of lines (`Fault`, `FAULTS`); glyco_guard/testkit/fault_run.py runs a line
(`run_fault`) and measures it (`measure`), re-exported here so a caller imports one module.
"""
from __future__ import annotations

from dataclasses import dataclass, field

from glyco_guard.testkit.fault_run import (
    BOUND, FAULT_AT, FLOOD_SAMPLES, FLOOD_U, MAX_RSS_MB, STALE_S, STEP_S, bag_check, fault_params,
    loop_rate, measure, run_fault,
)

# the runner's names re-exported: a caller of the matrix imports this one module
__all__ = ["BOUND", "FAULT_AT", "FAULTS", "FLOOD_SAMPLES", "FLOOD_U", "MAX_RSS_MB", "STALE_S", "STEP_S",
           "Fault", "bag_check", "fault_params", "loop_rate", "measure", "run_fault"]


@dataclass(frozen=True)
class Fault:
    name: str
    controller: dict = field(default_factory=dict)     # FaultyController parameters
    controller_type: str = ""                          # --controller-type (its msg_type's)
    intruder: dict | None = None                       # Intruder parameters (+ 'node' to spoof)
    intruder_first: bool = False                       # the intruder is up (and sending) before the run
    kill: str | None = None                            # node to SIGKILL at FAULT_AT
    sigterm_run: bool = False
    record: bool = False                               # with the audit recorder
    disk_full: bool = False                            # --out on a small tmpfs, filled at FAULT_AT
    extra_samples: int = 0                             # a restart needs time: run this much longer
    kill_supervisor: bool = False                      # SIGKILL `glyco-guard run` at FAULT_AT, then --resume
    nan_state: bool = False                            # ... with θ = NaN put into the adaptor's state file
    repeatable: bool = False                           # the filter's wall-clock deadline lifted (a run
    #                                                    compared with another: test/helpers/repeatable.yaml)
    expect_status: tuple = ("ok", "degraded")
    intruder_first: bool = False                       # the intruder is up before the run starts
    run_args: tuple = ()                               # extra `glyco-guard run` arguments
    # the fault acts when DDS has delivered it, not when it was sent: a ~20 MB message to ~10
    # readers takes seconds (tens of samples) on a loaded 2-core machine; its end is then the
    # first sample its arrival disturbed (+1), and recovery is counted from there
    ends_on_arrival: bool = False


FAULTS = {f.name: f for f in [
    Fault("baseline"),
    Fault("controller_late", controller={"late_samples": [FAULT_AT], "late_s": 2 * STALE_S}),
    Fault("controller_silent", controller={"silent_from": FAULT_AT, "silent_to": FAULT_AT + 5}),
    Fault("foreign_u_applied", intruder={"kind": "u_applied", "value": 0.0}, record=True),
    Fault("spoofed_u_applied", intruder={"kind": "u_applied", "value": 0.0, "node": "safety_filter"}),
    Fault("foreign_u_desired", intruder={"kind": "u_desired", "value": 0.0}),
    Fault("malformed_measurement", intruder={"kind": "measurement_malformed", "node": "perfusion_sim"}),
    Fault("measurement_far_ahead", intruder={"kind": "measurement_ahead", "node": "perfusion_sim"}),
    Fault("foreign_tick", intruder={"kind": "tick"}),
    Fault("foreign_theta", intruder={"kind": "theta", "value": 0.15}),
    Fault("kill_controller", kill="controller", extra_samples=40),
    # issue #25: trust on first use, the controller SIGKILLed and respawned: re-pinned at once
    Fault("kill_controller_tofu", kill="controller", run_args=("--controller-node", ""), extra_samples=40),
    Fault("kill_safety_filter", kill="safety_filter", extra_samples=40),
    Fault("kill_margin_adaptor", kill="margin_adaptor", extra_samples=40),
    Fault("kill_audit_recorder", kill="audit_recorder", extra_samples=40, record=True),
    Fault("kill_perfusion_sim", kill="perfusion_sim", expect_status=("failed",)),
    Fault("sigterm_run", sigterm_run=True, extra_samples=400, expect_status=("failed",)),
    Fault("disk_full", disk_full=True, record=True, expect_status=("degraded", "failed")),
    # issue #24: a node under the filter's name, up first, answering every sample without the key
    Fault("squatter_before_start", intruder={"kind": "squatter", "value": 0.0, "node": "safety_filter"},
          intruder_first=True, record=True, expect_status=("degraded",)),
    # issue #24 item 5: resume after any stop
    Fault("kill_supervisor_then_resume", kill_supervisor=True, record=True, extra_samples=40,
          repeatable=True),
    Fault("nan_in_state_file", kill_supervisor=True, nan_state=True, record=True,
          expect_status=("refused",)),
    # issue #24: an old/stray node publishing u_applied as std_msgs/Float64 from before the start
    Fault("foreign_type_u_applied", intruder={"kind": "u_applied_float64", "value": 0.0,
                                              "from_start": True, "duration_s": 1e9, "rate_hz": 20.0},
          intruder_first=True, record=True),
    # a misconfigured node: measurement copies and u_desired at 1 kHz from FAULT_AT to the end
    Fault("flood_1khz", intruder={"kind": "flood", "rate_hz": 1000.0, "duration_s": 3600.0,
                                  "value": FLOOD_U},
          record=True, extra_samples=FLOOD_SAMPLES),
    # issue #25: a controller that turns periodic (its latest answer every 5 ms, unstamped): the
    # samples decided on an answer sent before their measurement are counted and said (degraded;
    # at 20 ms about 1 sample in 20 is seen so, too few for a 20-sample line)
    Fault("periodic_unstamped_controller", controller={"periodic_from": FAULT_AT, "period_s": 0.005},
          expect_status=("degraded",)),
    # ... a stamped one late once: its answer comes after the sample fell back, dropped as stale
    Fault("stamped_answer_late", controller={"msg_type": "stamped", "late_samples": [FAULT_AT],
                                             "late_s": 2 * STALE_S},
          controller_type="JointState", expect_status=("degraded",)),
    # ... a Float64MultiArray controller sending an empty array once: rejected, counted, fallback
    Fault("malformed_u_desired", controller={"msg_type": "multi", "malformed_samples": [FAULT_AT]},
          controller_type="Float64MultiArray", expect_status=("degraded",)),
    # one ~20 MB JointState on measurement and one ~20 MB filter status (built before, sent at
    # FAULT_AT); the run goes on long enough for DDS to deliver them mid-run
    Fault("oversized_messages", intruder={"kind": "oversized"}, record=True, extra_samples=200,
          ends_on_arrival=True),
]}
