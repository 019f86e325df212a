"""What a `glyco-guard run` writes at its end: summary.json's figures, trajectory.csv, sample
times, the case-study analysis and the in-process comparison, all from the run's `RunRecord`."""
from __future__ import annotations

import csv
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from glyco_guard.run import audit as run_audit, multihost, record_check
from glyco_guard.proc.graph_names import NODES, SUPERVISOR
from glyco_guard.run.record import RunRecord, error

CASE_STUDIES = ("paper", "paper-literal", "paper-robust")


def warnings(summary: dict) -> list[str]:
    """What an operator must hear about although the run completed: the graph was not all well."""
    out = []
    pi = summary.get("plant_inputs", {})
    if summary.get("missed_steps"):
        out.append(f"perfusion_sim: {summary['missed_steps']} sample(s) stepped without the filter's "
                   f"answer (certified plan {pi.get('plan', 0)}, hold {pi.get('hold', 0)}, "
                   f"safe input {pi.get('safe', 0)})")
    if summary.get("measurements_from_bag"):
        out.append(f"glyco_guard: the supervisor missed the measurement(s) of sample(s) "
                   f"{summary['measurements_from_bag'][:20]}; checked from the audit bag")
    if summary.get("samples_unobserved"):
        out.append(f"glyco_guard: {summary['samples_unobserved']} sample(s) the plant stepped are "
                   "not in trajectory.csv (their measurement did not reach the supervisor)")
    link = summary.get("plant_link") or {}
    if link.get("outage_count"):
        out.append(f"perfusion_sim: plant link outage: the DCS stepped {link['outage_count']} "
                   f"sample(s) ({link['outage_ranges']}) without the graph, not under supervision "
                   "(named by the OPC UA gateway; the DCS's own log holds what it applied; its "
                   f"input source on return: {link.get('dcs_input_source_on_return')})")
    if summary.get("plant_inputs_unreported"):
        out.append(f"perfusion_sim: the DCS's report of the input applied at sample(s) "
                   f"{summary['plant_inputs_unreported'][:20]} was unusable (marked invalid, named by "
                   "the OPC UA gateway): not checked; the DCS's own log holds what it applied")
    out += controller_warnings(summary.get("controller") or {})
    if summary.get("filter_fallbacks"):
        out.append(f"safety_filter: {summary['filter_fallbacks']} sample(s) answered with its fallback")
    for conflict in summary.get("type_conflicts", []):
        out.append(f"type conflict: {conflict}")
    if summary.get("rejected_inputs"):
        out.append(f"{summary['rejected_inputs']} message(s) rejected by the nodes (see diagnostics)")
    for node, who in summary.get("foreign_publishers", {}).items():
        out.append(f"foreign publisher(s) seen by {node}: {who}")
    for node, who in summary.get("theta_foreign_setters", {}).items():
        out.append(f"theta set refused by {node}: {who}")
    for node, n in summary.get("restarts", {}).items():
        out.append(f"{node} restarted {n} time(s)")
    lost = summary.get("recorder_lost_before_recording") or {}
    if lost.get("total"):
        out.append(f"audit_recorder: {lost['total']} message(s) lost before recording, by publisher: "
                   f"{lost.get('by_publisher')}")
    if lost.get("refused_oversized", "-") != "-":
        out.append(f"audit_recorder: oversized message(s) recorded as a note, not in full: "
                   f"{lost['refused_oversized']}")
    if lost.get("foreign_not_recorded_rate_budget", "-") != "-":
        out.append(f"audit_recorder: foreign, not recorded (rate budget): "
                   f"{lost['foreign_not_recorded_rate_budget']}")
    out += multihost.outage_warnings(summary)
    if str(summary.get("message_auth", "")).startswith("OFF"):
        out.append(f"message authentication was off: {summary['message_auth']}")
    return out


def controller_block(record, gen: dict, tr: dict | None = None) -> dict:
    """What the filter saw of the controller's answers (its last diagnostics): who it trusted, the
    type, how many answers per sample, and how many samples were decided on a stale one. Unstamped:
    counted from the per-sample record over the samples the plant stepped (`tr`), so a stale answer
    to the last measurement, which no step applies, is not counted; stamped: the filter's count of
    answers dropped as too late."""
    from glyco_guard.proc.graph_names import NAMESPACE
    from glyco_ros.graph_topics import u_desired_type_of
    sf = gen.get("file", {}).get("/**/safety_filter", {}).get("ros__parameters", {})
    name = sf.get("controller_node", "controller")
    values = next((v for k, v in record.diagnostics.items() if k.startswith("safety_filter:")), {})

    def num(key, cast=int):
        try:
            return cast(float(values[key]))
        except (KeyError, TypeError, ValueError):
            return None
    u_type = u_desired_type_of(sf.get("u_desired_type"))
    stale = num("stale_answers")
    if tr is not None and not u_type.endswith("/JointState"):
        stale = int(np.sum(tr["answer_before_measurement"]))
    return {"node": (name if name.startswith("/") else f"{NAMESPACE}/{name}") if name
            else "(trust on first use: the first sole publisher of u_desired)",
            "type": u_type,
            "answer_settle_s": float(sf.get("answer_settle_s", 0.0)),
            "answers": num("answers"), "answers_per_sample": num("answers_per_sample", float),
            "stale_answers": stale,
            "samples_without_answer": num("samples_without_answer")}


REPEATS_PER_SAMPLE = 1.1   # more unstamped answers per sample than this: a controller on a timer


def controller_warnings(c: dict) -> list[str]:
    """A stale input is never silent: what the filter could observe of the controller's answers,
    and what the controller's author can do about it."""
    out = []
    remedy = ("stamp your answers (--controller-type JointState) or answer each measurement once "
              "(a controller on a timer: --answer-settle S, at least 2 of its periods)")
    stamped = c.get("type", "").endswith("/JointState")
    if c.get("stale_answers") and stamped:
        out.append(f"controller {c['node']}: {c['stale_answers']} stamped answer(s) came after the "
                   "filter had decided their sample (dropped, the sample fell back): answer each "
                   "measurement within the filter's stale_timeout_s")
    elif c.get("stale_answers"):
        out.append(f"controller {c['node']}: {c['stale_answers']} sample(s) decided on an answer "
                   "sent before the measurement it was used for (maybe its answer to the sample "
                   f"before): {remedy}")
    aps = c.get("answers_per_sample")
    if not stamped and not c.get("answer_settle_s") and aps is not None and aps > REPEATS_PER_SAMPLE:
        out.append(f"controller {c['node']}: {aps} unstamped answers per sample (a controller on a "
                   "timer?): the filter cannot tell which one answers the measurement, the first "
                   f"after it was used; {remedy}")
    return out


def finish_summary(summary, record, cfg, gen, args, out, wall_s, exit_code, failed):
    if "audit_recorder" in summary["nodes"]:   # the final head, not the last 1 Hz snapshot
        summary.update(run_audit.chain_summary(out / "bag"))
        for values in summary["recorder"].values():
            values["chain head"] = summary["audit_chain_head"]
        summary["recorder_lost_before_recording"] = lost = _recorder_losses(out / "bag")
        if lost["total"]:
            print(f"glyco-guard run: WARNING: the audit trail has holes: {lost['total']} message(s) "
                  f"lost before recording ({lost['by_publisher']})", file=sys.stderr)
        if lost.get("refused_oversized", "-") != "-":
            print(f"glyco-guard run: WARNING: oversized message(s) recorded as a note only: "
                  f"{lost['refused_oversized']}", file=sys.stderr)
        if lost.get("foreign_not_recorded_rate_budget", "-") != "-":
            print(f"glyco-guard run: WARNING: foreign, not recorded (rate budget): "
                  f"{lost['foreign_not_recorded_rate_budget']}", file=sys.stderr)
    if args.compare_inprocess and exit_code == 0:
        summary.update(compare_inprocess(cfg, gen, record, summary["samples"]))
    if exit_code == 0 and failed is None and args.scenario in CASE_STUDIES and summary["samples"] \
            and (out / "margin_adaptor_state.json").exists():     # not if the adaptor ran elsewhere
        # the case study's keys (theta_star, cost_reduction_pct, ...) at the top of summary.json
        summary.update({k: v for k, v in _case_study_report(out, cfg, gen, record, wall_s).items()
                        if k not in summary})
    write_trajectory(out / "trajectory.csv", record)
    walls = record.read_samples().filter_walls.tolist()
    (out / "sample_times.json").write_text(json.dumps(
        {"note": "steady-clock arrival (s) of each sample's filter status at the supervisor",
         "t": walls}) + "\n")
    for name, values in record.diagnostics.items():
        if values.get("level") != "ERROR":
            continue
        node = name.split(":")[0]
        if node == "audit_recorder":
            record.errors.append(error(node, None, f"reported ERROR: {values.get('message')} "
                                           f"(last error: {values.get('last error')}); the bag is "
                                           "incomplete"))
        else:
            record.errors.append(error(node, values.get("sample"), f"reported ERROR at the end: "
                                           f"{values.get('message')} ({values.get('last_event')})"))


def _case_study_report(out: Path, cfg: dict, gen: dict, record: RunRecord, wall_s: float) -> dict:
    """Figures, report.md and the case-study keys of summary.json from what the graph did."""
    from glyco_guard.experiments.paper import analyse
    state = json.loads((out / "margin_adaptor_state.json").read_text())
    return analyse(out, cfg, gen["seed"], trajectory_arrays(record), state["state"]["history"],
                   wall_s, source="ROS 2 lockstep (separate processes)", jobs=2)


def json_default(v):
    if isinstance(v, (np.floating, np.integer)):
        return v.item()
    return str(v)


def _diag_value(record, prefix, key, default=0):
    for name, values in record.diagnostics.items():
        if name.startswith(prefix) and key in values:
            try:
                return int(float(values[key]))
            except ValueError:
                return default
    return default


def trajectory_arrays(record) -> dict:
    """Per sample k the plant stepped: the filter's record (NaN where the filter did not answer k),
    q_glc measured after k, and where the plant's input for k came from (input_source); from the
    run's streamed per-sample record (sample_log.py)."""
    from glyco_ros.measurement_msg import INPUT_SOURCES
    s = record.read_samples()
    ks = s.trajectory_ks()
    after = ks + 1
    src = s.m["input_source"][after]
    return {"k": np.array(ks, dtype=int),
            "u_applied": s.f["u_applied"][ks],
            "u_plant": s.m["u_applied"][after],
            "u_desired": s.f["u_d"][ks],
            "theta": s.f["theta"][ks],
            "q_glc": s.m["q_glc"][after],
            "p_g0": s.m["p_g0"][after],
            "modified": s.f["modified"][ks],
            # the filter's own word per sample: the comparison with what the plant applied
            "certified": s.f["certified"][ks],
            "fallback": s.f["fallback"][ks].tolist(),
            "answer_before_measurement": s.f["early"][ks],
            "input_source": [INPUT_SOURCES[int(v)] if 0 <= v < len(INPUT_SOURCES) else "?"
                             for v in src.tolist()],
            "phase": np.array(s.a["phase"][ks].tolist()),
            "disturbance_scale": s.m["disturbance_scale"][after]}


def input_check_error(summary: dict) -> dict | None:
    """The error that fails a run whose plant record disagrees with the filter's (None if none)."""
    chk = summary.get("input_check") or {}
    if chk.get("ok", True):
        return None
    bad = chk["mismatched_samples"] or chk["missing_plant_record"]
    return error("perfusion_sim", bad[0] if bad else None,
                 "the plant's record of its inputs disagrees with the filter's answers at sample(s) "
                 f"{bad[:20]}: " + "; ".join(chk["errors"][:3]))


def fill_missed_measurements(record, bags) -> list[int]:
    """Stepped samples whose measurement the supervisor did not hear (seen once as a 20 MB intruder's
    message reached its reader), taken from the run's audit bag where the bag holds exactly one plant
    measurement of that sample: the record then checks what the plant did, not what the supervisor
    happened to hear. Returns the samples filled (summary.json `measurements_from_bag`)."""
    from glyco_guard.proc.graph_names import NAMESPACE
    from glyco_guard.run.resume import plant_samples
    from glyco_guard.run.sample_log import MEASUREMENT_KEYS
    if record.samples is None:
        return []
    measured = record.read_samples().measured
    missing = [k for k in range(len(measured) - 1) if not measured[k]]
    bags = [Path(b) for b in bags if Path(b).is_dir()]
    if not missing or not bags:
        return []
    try:
        found = plant_samples(bags, f"{NAMESPACE}/measurement")
    except Exception as exc:  # noqa: BLE001 - an unreadable bag leaves the gap named, not filled
        print(f"glyco-guard run: the bag could not fill the missed measurements: {exc}", file=sys.stderr)
        return []
    filled = [k for k in missing if len(found.get(k, ())) == 1]
    for k in filled:
        record.samples.write("measurement", k, {key: found[k][0][key] for key in MEASUREMENT_KEYS})
    if filled:
        record._read = None                 # read the streamed record again, with them
    return filled


def summarise(record, results, gen, args, wall_s, events) -> dict:
    tr = trajectory_arrays(record)
    samples = record.read_samples()
    plant_diag = next((v for k, v in record.diagnostics.items() if k.startswith("perfusion_sim:")), {})
    outage = record_check.outage_samples(plant_diag.get("outage_ranges", ""))
    unreported = record_check.outage_samples(plant_diag.get("input_unreported", ""))
    check = record_check.check_inputs(*record.input_record(), record_check.safe_input_of(gen),
                                      outage=set(outage), unreported=set(unreported))
    per_node = {n: {"exit_code": r.returncode, "stopped_by": r.signal,
                    "peak_rss_mb": None if r.peak_rss_kib is None else round(r.peak_rss_kib / 1024, 1),
                    "rss_at_stop_mb": None if getattr(r, "rss_kib", None) is None
                    else round(r.rss_kib / 1024, 1),
                    "cpu_s": r.cpu_s}
                for n, r in results.items()}
    rejected = sum(_diag_value(record, f"{n}:", "rejected_inputs") for n in NODES if n != "audit_recorder")
    recorder = {k: v for k, v in record.diagnostics.items() if k.startswith("audit_recorder")}
    return {"scenario": args.scenario, "mode": args.mode, "seed": gen["seed"],
            "samples": int(len(tr["k"])),
            # checked, not believed (record_check): the plant's per-sample account of what it
            # applied against the filter's answers; a sample that fails is in input_check (and an
            # error that fails the run: input_check_error)
            "missed_steps": check.fallbacks,
            "plant_reported_missed_steps": _diag_value(record, "perfusion_sim:", "missed_steps", None),
            "fallbacks": check.fallbacks,          # samples the plant stepped without the filter's answer
            "filter_fallbacks": int(sum(1 for fb in tr["fallback"] if fb not in ("none", "no answer"))),
            # what the plant applied: the filter's answer, or its own fallback (plan | hold | safe),
            # each verified; `unverified`: the plant's claim failed the check
            "plant_inputs": check.plant_inputs,
            "uncertified_applied": check.uncertified_applied,
            "input_check": check.as_summary(),
            # samples the plant's stand-in (the OPC UA gateway) names as stepped by the DCS while
            # the link was down: not under supervision (a named warning, not a silent ok)
            **({"plant_link": _plant_link(outage, plant_diag, check)} if outage else {}),
            **({"plant_inputs_unreported": check.unreported} if check.unreported else {}),
            "type_conflicts": _type_conflicts(record),
            "samples_unobserved": max(0, _diag_value(record, "perfusion_sim:", "samples")
                                      - int(len(tr["k"]))),
            "restarts": dict(record.restarts),
            "ticks_without_adaptor": record.ticks_without_adaptor,
            "foreign_publishers": dict(record.foreign, **{
                name.split(":")[0]: values["foreign_publishers"]
                for name, values in record.diagnostics.items()
                if values.get("foreign_publishers")}),
            "theta_foreign_setters": {name.split(":")[0]: values["theta_foreign_setters"]
                                      for name, values in record.diagnostics.items()
                                      if values.get("theta_foreign_setters")},
            "supervisor_rejected": record.rejected[:20],
            "bags": record.bags,
            "live_view": record.live_view,
            "rejected_inputs": rejected,
            # messages under a trusted node's name that failed message authentication, per receiver
            "rejected_unauthenticated": {n: c for n, c in [
                (n, _diag_value(record, f"{n}:", "rejected_unauthenticated"))
                for n in ("perfusion_sim", "safety_filter", "margin_adaptor")] +
                [(SUPERVISOR, record.unauthenticated)] if c},
            "theta_rejections": _diag_value(record, "safety_filter:", "theta_rejections"),
            "controller": controller_block(record, gen, tr),
            "modified_fraction": float(np.mean(tr["modified"])) if len(tr["k"]) else None,
            "bound_violations": int(np.sum((tr["u_plant"] < 0) | (tr["u_plant"] > 1) |
                                           ~np.isfinite(tr["u_plant"]))),
            "wall_s": round(wall_s, 2),
            "samples_per_s": round(len(tr["k"]) / wall_s, 2) if wall_s > 0 else None,
            "events": [{"parameter": e.parameter, "value": e.value, "fired_at_sample": e.fired_at}
                       for e in events],
            "ticks_published": record.ticks,
            "measurements_received": samples.measurement_count,
            "filter_statuses_received": len(samples.filter_ks),
            "filter_statuses_missing": (int(samples.filter_ks[-1]) + 1 if len(samples.filter_ks) else 0)
            - len(samples.filter_ks),
            "adaptor_statuses_received": samples.adaptor_count,
            "nodes": per_node, "recorder": recorder,
            "peak_rss_mb": {n: v["peak_rss_mb"] for n, v in per_node.items()},
            "max_rss_mb": max_rss_mb(per_node, record.live_view),
            # where a lockstep run's CPU goes: each node's, and this supervisor's (start-up included)
            "cpu_ms_per_sample": _cpu_ms_per_sample(per_node, len(tr["k"]))}


def _plant_link(outage: list[int], plant_diag: dict, check) -> dict:
    """The outage(s) the gateway named, and how the DCS said it ran the last unseen sample (its
    report on the first measurement back: `safe` = its local law or the safe input)."""
    ends = [k for k in outage if k + 1 not in outage]
    return {"outage_samples": outage, "outage_count": len(outage),
            "outage_ranges": plant_diag.get("outage_ranges"),
            "dcs_input_source_on_return": {k: check.source_of.get(k, "?") for k in ends},
            "inputs_not_recorded": check.unsupervised}


def _type_conflicts(record) -> list[str]:
    """Foreign-typed endpoints on the graph's topics: the supervisor's own look (TypeConflictWatch)
    and what the recorder named in its diagnostics."""
    out = list(record.type_conflicts)
    for name, values in record.diagnostics.items():
        if name.startswith("audit_recorder"):
            out += [x for x in values.get("foreign-typed publishers", "-").split("; ")
                    if x not in ("-", "") and x not in out]
    return out


def max_rss_mb(per_node: dict, live: dict | None = None) -> dict:
    """Peak resident set (MB) per process of the run: each node's (VmHWM, sampled while it ran;
    a restarted node's earlier processes as name#n) and this supervisor's own (ru_maxrss, read
    now: its peak includes reading the per-sample record back at the end)."""
    import resource
    out = {n: v["peak_rss_mb"] for n, v in per_node.items()}
    if live and live.get("peak_rss_mb") is not None:
        out["live_view"] = live["peak_rss_mb"]
    out["supervisor"] = round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)
    return out


def _cpu_ms_per_sample(per_node: dict, samples: int) -> dict:
    cpu = {n: v["cpu_s"] for n, v in per_node.items()}
    cpu["supervisor"] = time.process_time()
    return {n: round(c * 1e3 / samples, 2) for n, c in cpu.items() if c is not None and samples}


def _recorder_losses(bag: Path) -> dict:
    """What the recorder counted as lost before recording (metadata.yaml; None if it has none)."""
    from audit_recorder.bag_writer import read_metadata
    from audit_recorder.completeness import (BUDGET_KEY, LOST_BY_PUBLISHER_KEY, LOST_BY_TOPIC_KEY,
                                             LOST_TOTAL_KEY, REFUSED_KEY)
    try:
        custom = read_metadata(bag)["custom_data"]
        # by publisher too: a foreign flood on a topic must not hide the real publisher's losses
        return {"total": int(custom[LOST_TOTAL_KEY]), "by_topic": custom[LOST_BY_TOPIC_KEY],
                "by_publisher": custom.get(LOST_BY_PUBLISHER_KEY, "-"),
                "refused_oversized": custom.get(REFUSED_KEY, "-"),
                # a foreign writer past the recorder's rate budget: counted and named, not recorded
                "foreign_not_recorded_rate_budget": custom.get(BUDGET_KEY, "-")}
    except (OSError, KeyError, TypeError, ValueError):
        return {"total": None, "by_topic": "no finalised metadata.yaml"}


def write_trajectory(path: Path, record) -> None:
    tr = trajectory_arrays(record)
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        cols = ["k", "u_desired", "u_applied", "theta", "q_glc", "p_g0", "modified", "fallback",
                "input_source", "phase", "answer_before_measurement"]
        w.writerow(cols)
        for i in range(len(tr["k"])):
            w.writerow([tr[c][i] for c in cols])


def compare_inprocess(cfg: dict, gen: dict, record: RunRecord, samples: int) -> dict:
    """Run the in-process loop with the same configuration and seed; max |difference| per signal."""
    from glyco_guard.experiments.scenario_loop import build_loop
    loop = build_loop(cfg, gen["seed"])
    tr = loop.run(samples).arrays()
    ros = trajectory_arrays(record)
    n = min(len(ros["k"]), len(tr["u_applied"]))
    diffs = {key: float(np.max(np.abs(ros[key][:n] - tr[key][:n]))) if n else math.inf
             for key in ("u_applied", "q_glc", "theta")}
    return {"equivalence_samples": n, "equivalence_max_abs_diff": max(diffs.values()),
            "equivalence_by_signal": diffs,
            # a deadline overrun (wall clock) in either run makes the two legitimately differ
            "equivalence_fallbacks": {"ros": int(sum(fb != "none" for fb in ros["fallback"][:n])),
                                      "inprocess": int(sum(fb not in ("none", "")
                                                           for fb in tr["fallback"][:n]))}}
