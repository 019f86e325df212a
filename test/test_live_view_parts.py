"""The live view's plain-Python parts, in the fast set (`pytest -m "not ros"`): the CPU pacer, the
`--live-*` options, the hand-written CDR reader of status records and their strict-JSON form.

These modules import no rclpy (the import-linter contract; test_pure_parts_import_no_rclpy); rclpy
is used here only as the reference serialiser the nodes publish with.
"""
import json
import math
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[1]


def test_pure_parts_import_no_rclpy():
    """status JSON, CDR reader, pacer and the options face load without ROS (so they run here)."""
    code = ("import sys; import glyco_guard.live.status_json, glyco_guard.live.cdr, glyco_guard.live.pacer, "
            "glyco_guard.live.view; print(sorted(m for m in ('rclpy', 'foxglove') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=REPO, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]", out.stdout


def _paced(budget_pct: float, poll_cpu_ms: float, polls: int) -> dict:
    """A PollPacer on a fake clock whose every poll costs `poll_cpu_ms` of CPU and of time."""
    from glyco_guard.live.pacer import PollPacer
    now = {"t": 0.0, "cpu": 0.0}
    pacer = PollPacer(10.0, budget_pct, clock=lambda: now["t"], cpu=lambda: now["cpu"])
    for _ in range(polls):
        now["t"] += pacer.wait_s()
        began = now["t"]
        now["cpu"] += poll_cpu_ms / 1e3
        now["t"] += poll_cpu_ms / 1e3
        pacer.polled(began)
    return pacer.stats()


@pytest.mark.parametrize("poll_cpu_ms, hz, over", [(0.05, 10.0, 0), (3.0, 10 / 3, 0),
                                                   (25.0, 1.0, 1)])
def test_poll_pacer_keeps_the_view_within_its_cpu_budget(poll_cpu_ms, hz, over):
    """The sampled view's polls: at the rate while they are cheap (a real-time plant), spaced to
    the CPU budget when each costs more (a fast lockstep loop: 3 ms a poll at 1 % of a core = a
    poll every 0.3 s), and never below 1 Hz, which is then counted as over budget."""
    stats = _paced(1.0, poll_cpu_ms, 200)
    assert stats["mean_poll_hz"] == pytest.approx(hz, rel=0.02), stats
    assert (stats["over_budget_polls"] > 0) == bool(over), stats
    if not over:
        assert stats["cpu_pct"] <= 1.01, stats     # 1 %: the budget (+ the last, unfinished gap)
    # no budget: the rate alone, whatever a poll costs (each is shorter than the period)
    assert _paced(0, poll_cpu_ms, 50)["mean_poll_hz"] == pytest.approx(10.0, rel=0.05)


def test_live_rate_must_not_be_negative():
    import argparse

    import pytest

    from glyco_guard.live import view as live_view
    parser = argparse.ArgumentParser()
    live_view.add_arguments(parser)
    assert parser.parse_args(["--live"]).live_rate == live_view.DEFAULT_RATE_HZ == 10.0
    assert parser.parse_args(["--live-rate", "0"]).live_rate == 0.0
    with pytest.raises(SystemExit):
        parser.parse_args(["--live-rate", "-1"])
    assert parser.parse_args(["--live"]).live_cpu_budget == live_view.DEFAULT_CPU_BUDGET_PCT == 1.0
    assert parser.parse_args(["--live-cpu-budget", "0"]).live_cpu_budget == 0.0
    for bad in ("-1", "101", "nan"):
        with pytest.raises(SystemExit):
            parser.parse_args(["--live-cpu-budget", bad])


def test_status_parser_reads_what_rclpy_serialises():
    """The view reads status records from CDR by hand (cheaper than rclpy): same result, any text."""
    from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
    from rclpy.serialization import serialize_message

    from glyco_guard.live.cdr import status_from_cdr
    from glyco_guard.live.status_json import _number
    for n in (0, 1, 3, 4, 5, 31):
        m = DiagnosticStatus(level=DiagnosticStatus.WARN, name="n" * n, message="θ ünï" * n,
                             hardware_id="/perfusion/" + "x" * n,
                             values=[KeyValue(key=f"k{i}", value="v" * i) for i in range(n)])
        assert status_from_cdr(serialize_message(m)) == (m.message, [(v.key, v.value)
                                                                    for v in m.values])
    assert [_number(v) for v in ("0.25", "True", "None", "[1, 2]", "sqp", "-1e-3", ".5", "+3",
                                 "-inf", "Infinity")] == \
        [0.25, True, None, [1, 2], "sqp", -1e-3, 0.5, 3.0, -float("inf"), float("inf")]
    assert _number("nan") != _number("nan") and _number("fallback") == "fallback"


@settings(max_examples=300, deadline=None)
@given(st.one_of(st.text(), st.floats().map(repr), st.from_regex(r"[+-]?(nan|inf|infinity|\d+)",
                                                                 fullmatch=True)))
def test_status_value_is_a_number_exactly_when_float_reads_it(v):
    """The fast path (float() only on what can start a number) agrees with plain float()."""
    from glyco_guard.live.status_json import _number
    try:
        expect = float(v)
    except ValueError:
        expect = None
    got = _number(v)
    if expect is not None:
        assert isinstance(got, float) and (got == expect or (got != got and expect != expect))
    else:
        assert not isinstance(got, float)


def _strict(text):
    def no_constant(name):
        raise ValueError(name)
    return json.loads(text, parse_constant=no_constant)


_TEXT = st.text(st.characters(blacklist_categories=("Cs",)), max_size=12)  # UTF-8, as CDR holds
_VALUE = st.one_of(_TEXT, st.floats().map(repr), st.integers().map(str),
                   st.sampled_from(["True", "False", "None", "nan", "-inf", ".5", "+3", "1e999",
                                    "[1, 2]", '{"a": [0.5]}', "[NaN]", "[1,", "{}", "[]"]),
                   st.lists(st.floats(allow_nan=False, allow_infinity=False), max_size=3).map(
                       json.dumps))


@settings(max_examples=300, deadline=None)
@given(_TEXT, st.lists(st.tuples(_TEXT, _VALUE), max_size=8))
def test_status_json_is_strict_json_that_keeps_each_value(message, pairs):
    """The JSON channels must parse in a browser (no NaN/Infinity tokens, which json.dumps of
    the parsed values used to let through) and keep what each value says: a finite number as
    that number, Python's words as JSON's, a JSON list or map as itself, anything else (a
    non-finite number included) as its text; "message" last, a repeated key's last value wins."""
    from glyco_guard.live.status_json import status_json
    got = _strict(status_json(message, pairs))
    last = dict(pairs)
    last.pop("message", None)
    assert list(got) == [k for k in dict(pairs) if k != "message"] + ["message"]
    assert got.pop("message") == message
    for k, v in last.items():
        out = got[k]
        if isinstance(out, bool) or out is None:
            assert v == {True: "True", False: "False", None: "None"}[out]
        elif isinstance(out, (int, float)):
            assert math.isfinite(float(v)) and float(out) == float(v)
        elif isinstance(out, (list, dict)):
            assert out == _strict(v)
        else:
            assert out == v
            try:
                assert not math.isfinite(float(v))   # a number kept as text only if not finite
            except ValueError:
                pass
