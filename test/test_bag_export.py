"""`glyco-guard bag export`: the long format (every field of every message) and the wide table (one
row per sample), checked against the bag of a real run read independently with rosbags AnyReader."""
import csv
import math

import pytest
from rosbags.highlevel import AnyReader

from audit_recorder import bag_tools
from audit_recorder.bag_writer import TYPESTORE, BagWriter
from ros_fixtures import run_cli
from test_audit_recorder import cli

NS = "/perfusion"
SAMPLES = 30
SOURCES = ("certified", "plan", "hold", "safe")     # glyco_ros/measurement_msg.py INPUT_SOURCES


def _read_bag(bag):
    """Per sample, straight from the bag: measurement entries (+ its stamp), u_applied entries,
    the filter's and the adaptor's status values (text); and every u_desired value."""
    meas, u_app, filt, adapt, u_desired = {}, {}, {}, {}, []
    with AnyReader([bag], default_typestore=TYPESTORE) as reader:
        for conn, _, raw in reader.messages():
            msg = reader.deserialize(raw, conn.msgtype)
            if conn.topic == f"{NS}/measurement":
                v = dict(zip(msg.name, msg.position))
                v["stamp"] = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
                meas[int(v["sample"])] = v
            elif conn.topic == f"{NS}/u_applied":
                v = dict(zip(msg.name, msg.position))
                u_app[int(v["sample"])] = v
            elif conn.topic in (f"{NS}/safety_filter/status", f"{NS}/margin_adaptor/status"):
                v = {kv.key: kv.value for kv in msg.values}
                (filt if "safety_filter" in conn.topic else adapt)[int(v["sample"])] = v
            elif conn.topic == f"{NS}/u_desired":
                u_desired.append(msg.data)
    return meas, u_app, filt, adapt, u_desired


def _num(cell: str) -> float:
    assert cell != "", "a number expected"
    return float(cell)


@pytest.mark.ros
def test_wide_export_of_a_real_run_is_the_bag_sample_by_sample(tmp_path):
    out = tmp_path / "run"
    s = run_cli(out, "--scenario", "smoke", "--samples", str(SAMPLES))
    assert s["samples"] == SAMPLES, s
    bag = out / "bag"

    helped = cli("export", "--help")
    assert helped.returncode == 0 and "--format {long,wide}" in helped.stdout
    for word in ("plant_time_s", "u_desired", "input_source", "theta", "empty = not in the bag"):
        assert word in helped.stdout, word
    done = cli("export", str(bag), "--csv", str(tmp_path / "wide.csv"), "--format", "wide")
    assert done.returncode == 0, done.stderr
    with open(tmp_path / "wide.csv", newline="") as f:
        reader = csv.DictReader(f)
        columns, rows = reader.fieldnames, list(reader)
    assert f"exported {len(rows)} samples" in done.stdout
    assert columns[:len(bag_tools.WIDE_LEAD)] == list(bag_tools.WIDE_LEAD)
    assert len(columns) == len(set(columns)), "a column twice"

    meas, u_app, filt, adapt, u_desired = _read_bag(bag)
    samples = sorted(set(meas) | set(u_app) | set(filt) | set(adapt))
    assert [int(r["sample"]) for r in rows] == samples == list(range(len(samples)))
    assert len(samples) >= SAMPLES + 1
    for r in rows:
        k = int(r["sample"])
        assert not {c for c, v in r.items() if v in ("None", "True", "False")}, (k, r)
        m = meas[k]
        assert _num(r["plant_time_s"]) == m["stamp"] and _num(r["t_min"]) == m["t_min"], k
        assert _num(r["q_glc"]) == m["q_glc"] and _num(r["p_g0"]) == m["p_g0"], k
        assert _num(r["measurement.mu"]) == m["mu"] and _num(r["measurement.x.Glc"]) == m["x.Glc"]
        f = filt.get(k)
        if f is None:                     # the last measurement may be unanswered at the stop
            assert k == samples[-1] and r["u_desired"] == r["theta"] == r["u_applied"] == "", r
            assert r["plant_input"] == r["input_source"] == "", r
            continue
        assert _num(r["u_desired"]) == float(f["u_d"]) and _num(r["theta"]) == float(f["theta"])
        assert _num(r["u_desired"]) in u_desired, k       # one of the controller's answers
        ua = u_app.get(k)
        if ua is None:                    # stopped between the filter's record and its answer
            assert k == samples[-1] and r["u_applied"] == r["plan.1"] == "", r
        else:
            assert _num(r["u_applied"]) == ua["u_applied"] == float(f["u_applied"]), k
            assert [_num(r[f"plan.{i}"]) for i in (1, 2)] == [ua["plan.1"], ua["plan.2"]], k
        assert r["certified"] == {"True": "true", "False": "false"}[f["certified"]], k
        assert r["modified"] == {"True": "true", "False": "false"}[f["modified"]], k
        assert r["fallback"] == f["fallback"] and r["solver_status"] == f["solver_status"], k
        assert r["failure"] == f["failure"] and r["input_flags"] == f["input_flags"], k
        assert int(r["fallback_step"]) == int(f["fallback_step"]), k
        for key in ("delta_u", "max_slack", "solve_ms", "total_ms"):
            assert _num(r[key]) == float(f[key]), (k, key)
        assert r["filter.predicted"] == f["predicted"], k           # a JSON map, as recorded
        a = adapt.get(k)
        if a is None:                     # the adaptor stopped before its record of the last
            assert k == samples[-1] and r["adaptor_theta"] == r["adaptor_phase"] == "", r
        else:
            assert _num(r["adaptor_theta"]) == float(a["theta"]), k
            assert r["adaptor_phase"] == a["phase"], k
            assert int(r["adaptor.windows"]) == int(a["windows"]), k
            assert r["adaptor.J_star"] == ("" if a["J_star"] == "None" else
                                           repr(float(a["J_star"])))
        nxt = meas.get(k + 1)             # what the plant applied for k: measurement k+1 says
        if nxt is None:
            assert r["plant_input"] == r["input_source"] == "", r
        else:
            assert _num(r["plant_input"]) == nxt["u_applied"], k
            assert r["input_source"] == SOURCES[int(nxt["input_source"])], k
    assert {r["input_source"] for r in rows[:-1]} <= set(SOURCES)

    # the long format stays the default and unchanged: one row per leaf field
    long_run = cli("export", str(bag), "--csv", str(tmp_path / "long.csv"))
    assert long_run.returncode == 0, long_run.stderr
    with open(tmp_path / "long.csv", newline="") as f:
        long_rows = list(csv.DictReader(f))
    assert list(long_rows[0]) == ["index", "topic", "type", "log_time_ns", "publish_time_ns",
                                  "log_time_iso", "field", "value"]
    assert not [r for r in long_rows if "__msgtype__" in r["field"]]   # rosbags' own, not data
    q = [float(r["value"]) for r in long_rows if r["topic"] == f"{NS}/q_glc"]
    assert q == [meas[k]["q_glc"] for k in sorted(meas)]


def test_status_values_are_typed_and_cells_say_nothing_for_missing():
    typed, cell = bag_tools.typed, bag_tools._cell
    assert [typed(v) for v in ("5", "-3", "0.25", "1e-3", "True", "False", "None", "",
                               "none", "[1, 2]")] == \
        [5, -3, 0.25, 1e-3, True, False, None, None, "none", "[1, 2]"]
    assert isinstance(typed("5"), int) and math.isnan(typed("nan")) and typed("-inf") == -math.inf
    assert [cell(v) for v in (None, True, False, 0.1, float("nan"), math.inf, -math.inf, 7, "x")] \
        == ["", "true", "false", "0.1", "nan", "inf", "-inf", "7", "x"]


def test_wide_export_of_a_bag_without_the_loop_says_what_is_missing(tmp_path):
    f64 = "std_msgs/msg/Float64"
    w = BagWriter(tmp_path / "bag", fsync=False)
    w.add_topic("/x/q_glc", f64)
    w.write("/x/q_glc", bytes(TYPESTORE.serialize_cdr(TYPESTORE.types[f64](data=1.0), f64)), 1, 1)
    w.close()
    done = cli("export", str(tmp_path / "bag"), "--csv", str(tmp_path / "w.csv"), "--format", "wide")
    assert done.returncode == 1
    assert "a wide export needs the bag of one loop: measurement topics []" in done.stderr, done.stderr
    missing = cli("export", str(tmp_path / "nothing"), "--csv", str(tmp_path / "w.csv"),
                  "--format", "wide")
    assert missing.returncode == 1 and "no bag segments" in missing.stderr, missing.stderr
