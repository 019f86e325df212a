"""The plant's inputs checked against the filter's answers, per sample (glyco_guard/run/record_check.py).

The plant's side is produced by its real input gate (glyco_ros/input_gate.py) from the filter's
answers, so a record that passes is one the real plant writes; then single entries are falsified."""
import json
import math

from glyco_guard.run import summary as run_summary
from glyco_guard.run.record_check import check_inputs, sent_plan
from glyco_ros.measurement_msg import INPUT_SOURCES
from glyco_ros.status_msg import FilterStatus
from glyco_ros.input_gate import FallbackPolicy, PlantInputGate


def answer(k, u, planned=(), step=0, fallback="none"):
    """The filter's status for sample k as its node writes it: the plan in force and the index."""
    values = {"sample": str(k), "u_applied": repr(u), "planned": json.dumps(list(planned)),
              "fallback_step": str(step), "fallback": fallback}
    return FilterStatus(sample=k, u_d=0.5, u_applied=u, theta=0.1, modified=False, certified=True,
                        fallback=fallback, values=values)


def plant_run(answers, n=12, policy="plan", u0=0.3):
    """What the plant's measurements say after n samples, the gate offered each answer the filter
    sent (with the plan its node sends: planned[fallback_step + 1:])."""
    gate = PlantInputGate(FallbackPolicy(policy, hold_max_samples=2, safe_input=1.0), u_initial=u0)
    meas = {0: {"sample": 0, "u_applied": u0, "input_source": -1.0}}
    for k in range(n):
        gate.open(k)
        if k in answers:
            gate.offer(k, answers[k].u_applied, sent_plan(answers[k]))
        a = gate.decide()
        meas[k + 1] = {"sample": k + 1, "u_applied": a.u,
                       "input_source": float(INPUT_SOURCES.index(a.source))}
    return meas


def answers_with_gaps():
    # certified at 0..3, the answers to 4..6 lost (the plant takes the plan of 3), back at 7..
    out = {k: answer(k, 0.40 + k / 100, planned=[0.40 + k / 100, 0.61, 0.62, 0.63, 0.64])
           for k in range(12) if k not in (4, 5, 6)}
    return out


def test_a_record_the_real_gate_writes_passes_and_is_counted():
    ans = answers_with_gaps()
    chk = check_inputs(plant_run(ans), ans, safe_input=1.0)
    assert chk.ok, chk.errors()
    assert chk.plant_inputs == {"certified": 9, "plan": 3, "hold": 0, "safe": 0, "unverified": 0}
    assert chk.fallbacks == 3 and chk.uncertified_applied == 0


def test_a_value_the_filter_never_certified_fails_naming_the_sample():
    ans = answers_with_gaps()
    meas = plant_run(ans)
    meas[9]["u_applied"] = 0.0                       # the plant says "certified" for sample 8
    chk = check_inputs(meas, ans)
    assert not chk.ok and list(chk.mismatches) == [8], chk.errors()
    assert "sample 8" in chk.errors()[0] and "0.48" in chk.errors()[0], chk.errors()
    assert chk.plant_inputs["certified"] == 8 and chk.plant_inputs["unverified"] == 1
    assert chk.uncertified_applied == 1


def test_certified_without_any_answer_for_the_sample_fails():
    ans = answers_with_gaps()
    meas = plant_run(ans)
    meas[6]["input_source"] = 0.0                    # sample 5: no answer, yet "certified"
    chk = check_inputs(meas, ans)
    assert "no answer" in chk.mismatches[5], chk.errors()
    # and the plant's next plan element, which it says comes from that answer's plan, with it
    assert list(chk.mismatches) == [5, 6] and "plan of sample 5" in chk.mismatches[6]


def test_a_plan_element_is_checked_against_the_plan_the_filter_sent():
    ans = answers_with_gaps()
    meas = plant_run(ans)
    assert [meas[k + 1]["u_applied"] for k in (4, 5, 6)] == [0.61, 0.62, 0.63]
    meas[6]["u_applied"] = 0.7                       # sample 5 is element 2 of sample 3's plan
    chk = check_inputs(meas, ans)
    assert list(chk.mismatches) == [5] and "element 2" in chk.mismatches[5], chk.errors()
    assert "sample 3" in chk.mismatches[5] and "0.62" in chk.mismatches[5]


def test_a_plan_past_its_end_or_before_any_answer_fails():
    ans = {k: answer(k, 0.5, planned=[0.5, 0.6]) for k in (0,)}
    meas = plant_run(ans, n=4, policy="plan")        # 1: plan element 1, then safe
    assert [meas[k]["input_source"] for k in (1, 2, 3)] == [0.0, 1.0, 3.0]
    assert check_inputs(meas, ans, safe_input=1.0).ok
    meas[3]["input_source"] = 1.0                    # "plan" where the plan had no element 2
    assert list(check_inputs(meas, ans).mismatches) == [2]
    meas = plant_run({}, n=2)
    meas[1]["input_source"] = 1.0                    # a plan although nothing was accepted
    assert 0 in check_inputs(meas, {}).mismatches


def test_hold_and_safe_are_checked_and_hold_counts_as_uncertified():
    ans = {0: answer(0, 0.45)}
    meas = plant_run(ans, n=5, policy="hold")        # 1, 2: hold (max 2), then safe
    chk = check_inputs(meas, ans, safe_input=1.0)
    assert chk.ok, chk.errors()
    assert chk.plant_inputs["hold"] == 2 and chk.plant_inputs["safe"] == 2
    assert chk.uncertified_applied == 2 and chk.fallbacks == 4
    meas[4]["u_applied"] = 0.9                       # sample 3 "safe", but not the safe input
    assert list(check_inputs(meas, ans, safe_input=1.0).mismatches) == [3]


def test_a_restarted_filter_answering_twice_is_either_answer():
    ans = answers_with_gaps()
    meas = plant_run(ans)
    twice = {**ans, 8: [answer(8, 0.99), ans[8]]}
    assert check_inputs(meas, twice).ok
    assert not check_inputs(meas, {**ans, 8: answer(8, 0.99)}).ok


def test_a_hole_in_the_plant_record_and_an_unknown_source_are_named():
    ans = answers_with_gaps()
    meas = plant_run(ans)
    del meas[5]
    meas[8]["input_source"] = 7.0
    chk = check_inputs(meas, ans)
    assert chk.missing == [4] and 7 in chk.mismatches, chk.errors()
    assert any("no plant record" in e and "[4]" in e for e in chk.errors()), chk.errors()
    meas[8]["input_source"] = math.nan
    assert 7 in check_inputs(meas, ans).mismatches


def test_the_summary_error_fails_the_run_and_names_the_samples():
    ans = answers_with_gaps()
    meas = plant_run(ans)
    meas[3]["u_applied"] = 0.0
    meas[11]["u_applied"] = 0.0
    summary = {"input_check": check_inputs(meas, ans).as_summary()}
    err = run_summary.input_check_error(summary)
    assert err["node"] == "perfusion_sim" and err["sample"] == 2
    assert "[2, 10]" in err["reason"] and "sample 2:" in err["reason"], err
    assert run_summary.input_check_error({"input_check": check_inputs(plant_run(ans), ans)
                                          .as_summary()}) is None


def test_summary_fallbacks_are_the_plants_samples_without_the_answer_not_the_filters_count(tmp_path):
    """At a 10 kHz flood summary.json said 0 fallbacks for 7 fallback samples: the filter answered
    every sample (its own count 0), the plant stepped 7 of them on the plan (answers lost or late).
    Now `fallbacks` is the plant's per-sample record; the filter's count is `filter_fallbacks`."""
    from types import SimpleNamespace

    from glyco_guard.run.record import RunRecord
    from glyco_guard.run.sample_log import MEASUREMENT_KEYS, SampleLog
    ans = {k: answer(k, 0.40 + k / 100, planned=[0.40 + k / 100] + [0.5] * 9) for k in range(20)}
    delivered = {k: a for k, a in ans.items() if k not in range(5, 12)}   # what reached the plant
    meas = plant_run(delivered, n=20)
    rec = RunRecord(samples=SampleLog(tmp_path / "samples.jsonl"))   # streamed, as a run writes it
    for k, m in sorted(meas.items()):
        rec.add_measurement(dict({key: 1.0 for key in MEASUREMENT_KEYS}, **m, q_glc=1.0, p_g0=30.0))
    for st in ans.values():
        rec.add_filter(st, wall=0.0)
    args = SimpleNamespace(scenario="smoke", mode="lockstep")
    s = run_summary.summarise(rec, {}, {"seed": 0, "file": {}}, args, 1.0, [])
    assert s["samples"] == 20 and s["fallbacks"] == 7 and s["missed_steps"] == 7
    assert s["filter_fallbacks"] == 0
    assert s["plant_inputs"] == {"certified": 13, "plan": 7, "hold": 0, "safe": 0, "unverified": 0}
    assert s["uncertified_applied"] == 0 and s["input_check"]["ok"]
    assert any("7 sample(s) stepped without the filter's answer" in w for w in run_summary.warnings(s))


def test_a_link_outage_the_gateway_names_is_a_warning_but_the_samples_it_holds_are_still_checked():
    from glyco_guard.run.record_check import outage_samples
    ans = answers_with_gaps()
    meas = plant_run(ans)
    for k in (5, 6, 7):                         # the DCS stepped 5..7 while the graph heard nothing
        del meas[k]
    assert check_inputs(meas, ans).missing == [4, 5, 6]          # unnamed (the simulator): fails
    named = set(outage_samples("5-7"))
    chk = check_inputs(meas, ans, outage=named)
    assert chk.ok and chk.missing == [] and chk.unsupervised == [4, 5, 6], chk.errors()
    assert chk.as_summary()["outage_unrecorded"] == [4, 5, 6]
    assert run_summary.input_check_error({"input_check": chk.as_summary()}) is None
    meas[9]["u_applied"] = 0.0                  # a value no one certified, after the outage
    assert list(check_inputs(meas, ans, outage=named).mismatches) == [8]
    del meas[10]                                # a hole the gateway did not name still fails
    assert check_inputs(meas, ans, outage=named).missing == [9]
    assert outage_samples("") == [] and outage_samples("11-12,40-40") == [11, 12, 40]
    warned = run_summary.warnings({"plant_link": {"outage_count": 3, "outage_ranges": "5-7"}})
    assert any("plant link outage" in w and "5-7" in w for w in warned), warned


def test_an_input_report_the_gateway_names_unusable_is_named_not_checked_and_a_claim_still_is():
    ans = answers_with_gaps()
    meas = plant_run(ans)
    meas[10].update(u_applied=math.nan, input_source=-1.0)     # the DCS's report of sample 9 stale
    assert 9 in check_inputs(meas, ans).mismatches                # unnamed: fails
    chk = check_inputs(meas, ans, unreported={10})
    assert chk.ok and chk.unreported == [9] and 9 not in chk.samples, chk.errors()
    meas[10].update(u_applied=0.0, input_source=0.0)             # named, but a claim: checked
    assert 9 in check_inputs(meas, ans, unreported={10}).mismatches
    assert run_summary.warnings({"plant_inputs_unreported": [9]})
