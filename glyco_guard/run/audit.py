"""A run's audit trail read back: the chain's final head for summary.json, and `glyco-guard bag
check-summary` (summary.json and trajectory.csv recomputed from the bag, per sample).

The wait until the recorder holds every per-sample message is the supervisor's (counter_node.py).
"""
from __future__ import annotations

import json
import shutil
import sys
import tempfile
from pathlib import Path


def chain_summary(bag_dir: Path) -> dict:
    """summary.json keys of the finished bag's chain: the head `bag verify --expect-head` needs."""
    from audit_recorder.hashchain import final_head
    try:
        head, records = final_head(bag_dir)
    except (OSError, ValueError, KeyError) as exc:
        return {"audit_chain_head": None, "audit_chain_records": None,
                "audit_chain_error": f"cannot read the chain of {bag_dir}: {exc}"}
    return {"audit_chain_head": head, "audit_chain_records": records}


# ------------------------------------------------------------------ summary.json against the bag
def _bag_records(bags, namespace: str) -> dict:
    """The per-sample records of `bags` read back by rosbags (not by the supervisor's rclpy path):
    the plant's measurements, the filter's statuses and the samples its u_applied answered."""
    from rosbags.highlevel import AnyReader
    from rosbags.typesys import Stores, get_typestore

    from glyco_ros import input_msg
    from glyco_ros.measurement_msg import MeasurementError, from_joint_state
    from glyco_ros.status_msg import FilterStatus, StatusError

    ns = namespace.rstrip("/")
    want = {f"{ns}/measurement": "m", f"{ns}/safety_filter/status": "f", f"{ns}/u_applied": "u"}
    out = {"measurement": {}, "answers": {}, "u_applied": set(), "ambiguous": set()}
    with tempfile.TemporaryDirectory() as tmp, \
            AnyReader(_readable(bags, Path(tmp)), default_typestore=get_typestore(Stores.ROS2_JAZZY)) as rd:
        conns = [c for c in rd.connections if c.topic in want]
        for conn, _, raw in rd.messages(connections=conns):
            msg = rd.deserialize(raw, conn.msgtype)
            kind = want[conn.topic]
            try:
                if kind == "m":
                    m = from_joint_state(msg)
                    old = out["measurement"].setdefault(m["sample"], m)
                    if old is not m and (list(old["x"]) != list(m["x"]) or any(
                            old[key] != m[key] for key in ("u_applied", "input_source", "q_glc"))):
                        out["ambiguous"].add(m["sample"])   # two different plant records for k
                elif kind == "f":
                    st = FilterStatus.from_msg(msg)
                    seen = out["answers"].setdefault(st.sample, [])
                    if all(s.values != st.values for s in seen):
                        seen.append(st)
                elif conn.msgtype == "sensor_msgs/msg/JointState":
                    out["u_applied"].add(input_msg.from_joint_state(msg)[0])
            except (MeasurementError, StatusError, input_msg.InputMessageError):
                continue                    # unusable messages are the nodes' to reject, not ours
    return out


def _readable(bags, tmp: Path) -> list[Path]:
    """The bags as rosbags can read them: one a killed recorder left unfinalised is recovered in a
    copy under `tmp` (the run's own files stay as they are, evidence)."""
    from audit_recorder.recover import recover
    from audit_recorder.segments import is_finalised, segment_paths
    out = []
    for i, bag in enumerate(Path(b) for b in bags):
        if (bag / "metadata.yaml").exists() and all(is_finalised(p) for p in segment_paths(bag)):
            out.append(bag)
            continue
        copy = tmp / f"{i}" / bag.name
        shutil.copytree(bag, copy)
        recover(copy)
        out.append(copy)
    return out


def check_summary_against_bag(run_dir: Path, namespace: str = "/perfusion") -> dict:
    """Is summary.json true? Recompute its per-sample figures from the bag (rosbags, the
    independent reader) with the same per-sample check the run used (record_check), and compare:
    samples, plant_inputs, uncertified_applied, fallbacks, the failed samples, and per sample of
    trajectory.csv the plant's input source, q_glc and the filter's input. Also: every stepped
    sample's measurement, and every answer the summary knows of, is in the bag.
    Returns {"ok": every figure the bag can check agrees, "complete": nothing missing from the
    bag, "disagreements": [lines], "figures": {name: [summary, bag]}, "missing_in_bag": {topic:
    samples}, "missing_lines"}; the totals are compared only when the bag is complete (a recorder
    that died leaves a hole: then only the samples present are checked, and the hole is named).
    A bag left unfinalised is recovered in a copy. Usable on any recorded run (fault lines, tests)."""
    import csv

    from glyco_guard.run.record_check import check_inputs, safe_input_of

    run_dir = Path(run_dir)
    summary = json.loads((run_dir / "summary.json").read_text())
    with (run_dir / "trajectory.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    params = {"file": {"/**/perfusion_sim": {"ros__parameters":
                                             _plant_params(run_dir / "params.yaml")}}}
    # the run folder's own bags (summary.json holds the paths at run time: a folder since moved or
    # copied, or a run on another disk, still checks against the bags beside its summary)
    bags = [run_dir / Path(b).name if (run_dir / Path(b).name).exists() else Path(b)
            for b in summary.get("bags") or [run_dir / "bag"]]
    try:
        rec = _bag_records(bags, namespace)
    except Exception as exc:  # noqa: BLE001 - an unreadable bag is the finding, named
        return {"ok": False, "complete": False, "figures": {}, "missing_in_bag": {},
                "disagreements": [f"cannot read the bag(s) {bags}: {exc}"], "missing_lines": []}
    chk = check_inputs(rec["measurement"], rec["answers"], safe_input_of(params))
    answered = {k for k in chk.samples if k in rec["answers"]}
    bag_fig = {"samples": len(chk.samples), "plant_inputs": chk.plant_inputs,
               "uncertified_applied": chk.uncertified_applied, "fallbacks": chk.fallbacks,
               "filter_fallbacks": sum(1 for k in answered
                                       if rec["answers"][k][-1].fallback not in ("none", "")),
               "mismatched_samples": sorted(chk.mismatches)[:100]}
    sum_fig = {key: summary.get(key) for key in bag_fig if key != "mismatched_samples"}
    sum_fig["mismatched_samples"] = (summary.get("input_check") or {}).get("mismatched_samples")
    figures = {key: [sum_fig[key], bag_fig[key]] for key in bag_fig}
    traj = {int(r["k"]) for r in rows}
    answered_here = {int(r["k"]) for r in rows if r["fallback"] != "no answer"}   # by the summary
    missing = {"measurement": [k for k in sorted(traj) if k + 1 not in rec["measurement"]],
               "safety_filter/status": sorted(k for k in answered_here if k not in rec["answers"]),
               "u_applied": sorted(answered - rec["u_applied"])}
    complete = not any(missing.values())
    # the run's totals can be recomputed only from a complete bag; per sample, every row can be
    bad = [f"{key}: summary.json {a!r}, the bag {b!r}" for key, (a, b) in figures.items()
           if a != b] if complete else []
    if rec["ambiguous"]:
        bad.append(f"the bag holds two different plant records for sample(s) "
                   f"{sorted(rec['ambiguous'])[:20]}")
    per_sample = []
    for r in rows:
        k = int(r["k"])
        after = rec["measurement"].get(k + 1)
        if after is None:
            continue                         # named in missing_in_bag
        source = chk.source_of.get(k)
        answers = rec["answers"].get(k, [])
        u_filter = float(answers[-1].u_applied) if answers else float("nan")
        same_u = (r["fallback"] == "no answer" and not answers) or \
            (answers and float(r["u_applied"]) == u_filter) or \
            (answers and r["u_applied"] == "nan" and u_filter != u_filter)
        if (source is not None and r["input_source"] != source) or \
                float(r["q_glc"]) != float(after["q_glc"]) or not same_u:
            per_sample.append(k)
    if per_sample:
        bad.append(f"trajectory.csv disagrees with the bag at sample(s) {per_sample[:20]}")
    return {"ok": not bad, "complete": complete, "disagreements": bad, "figures": figures,
            "missing_in_bag": {topic: ks[:100] for topic, ks in missing.items()},
            "missing_lines": [f"{topic} of {len(ks)} sample(s) not in the bag: {ks[:20]}"
                              f"{' ...' if len(ks) > 20 else ''}" for topic, ks in missing.items() if ks]}


def _plant_params(path: Path) -> dict:
    """The plant's ros__parameters from a run's params.yaml ({} if unreadable)."""
    import yaml
    try:
        return yaml.safe_load(path.read_text())["/**/perfusion_sim"]["ros__parameters"]
    except (OSError, KeyError, TypeError, yaml.YAMLError):
        return {}


# ------------------------------------------------------------------ `glyco-guard bag check-summary`
def add_arguments(parser, name: str) -> None:  # noqa: ARG001 - the bag-command signature
    parser.add_argument("run_dir", help="a recorded run's folder (summary.json, trajectory.csv, bag/)")
    parser.add_argument("--json", action="store_true", help="print the whole result as JSON")


def run(args, name: str) -> int:  # noqa: ARG001 - the bag-command signature
    """0: summary.json agrees with the bag and the bag is complete; 1: it does not (named); 2: no run."""
    if not (Path(args.run_dir) / "summary.json").exists():
        print(f"glyco-guard bag check-summary: {args.run_dir}: no summary.json", file=sys.stderr)
        return 2
    result = check_summary_against_bag(Path(args.run_dir))
    if args.json:
        print(json.dumps(result, indent=2))
    else:
        print(("OK" if result["ok"] else "FAIL") + ": summary.json against the bag: " +
              ("; ".join(result["disagreements"]) or "every figure the bag can check agrees"))
        for line in result["missing_lines"]:
            print(f"INCOMPLETE: {line}")
    return 0 if result["ok"] and result["complete"] else 1
