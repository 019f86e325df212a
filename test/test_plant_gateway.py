"""The OPC UA plant gateway (plant_gateway/): tag map, value quality, the secure link, and the graph on it.

Fast: the tag map's checks (errors name file and field) and the quality rules (status, SourceTimestamp
age and future, type, range). With processes (`ros`): a real asyncua server in its own process
(test/helpers/opcua_test_server.py) and the gateway's client over a real socket and a real
Basic256Sha256 SignAndEncrypt session; then `glyco-guard run --plant opcua` against the virtual DCS
(`glyco-guard plant-server`) compared with the simulator plant.
"""
from __future__ import annotations

import datetime
import json
import math
import shutil
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest
import yaml

from plant_gateway import tag_map
from plant_gateway.quality import (BAD_STATUS, FUTURE, NO_TIMESTAMP, NON_FINITE, OUT_OF_RANGE, STALE,
                                   WRONG_TYPE, Reading, SampleCheck, judge)

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
from dcs_lab import DcsProcess, Pki  # noqa: E402
from ros_fixtures import run_cli  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DEFAULT_MAP = REPO / "config" / "opcua_tag_map.yaml"
UTC = datetime.timezone.utc


def _doc() -> dict:
    return yaml.safe_load(DEFAULT_MAP.read_text())


def _error(doc, tmp_path) -> str:
    p = tmp_path / "map.yaml"
    p.write_text(yaml.safe_dump(doc))
    with pytest.raises(tag_map.TagMapError) as exc:
        tag_map.load(p)
    assert str(p) in str(exc.value)
    return str(exc.value)


# ---------------------------------------------------------------------------------- tag map
def test_default_tag_map_loads_every_entry_the_filter_needs():
    t = tag_map.load(DEFAULT_MAP)
    assert [g.entry for g in t.tags] == list(tag_map.REQUIRED_ENTRIES) + ["input_source"]
    assert t.security.policy == "Basic256Sha256" and t.security.mode == "SignAndEncrypt"
    assert t.security.trust_dir and not t.security.insecure
    q = t.tag("q_glc")
    assert q.node == "s=Bioreactor.q_glc" and q.low == 0 and q.high == 20 and q.max_age_s == 30


@pytest.mark.parametrize("edit, words", [
    (lambda d: d.pop("endpoint"), "endpoint"),
    (lambda d: d.update(endpoint="http://x"), "endpoint"),
    (lambda d: d["measurement"].pop("q_glc"), "measurement: missing entries ['q_glc']"),
    (lambda d: d["measurement"].update(bogus={"node": "s=a", "unit": "x"}), "unknown entry ['bogus']"),
    (lambda d: d["measurement"]["p_g0"].update(node="Bioreactor p_g0"), "measurement.p_g0.node"),
    (lambda d: d["measurement"]["p_g0"].pop("unit"), "measurement.p_g0.unit: missing"),
    (lambda d: d["measurement"]["mu"].update(range=[5, 1]), "measurement.mu.range"),
    (lambda d: d["measurement"]["mu"].update(scale=0), "measurement.mu.scale"),
    (lambda d: d["measurement"]["mu"].update(max_age_s=float("nan")), "measurement.mu.max_age_s"),
    (lambda d: d["security"].update(policy="Basic128Rsa15"), "security.policy"),
    (lambda d: d["security"].update(mode="None"), "security.mode"),
    (lambda d: d["security"].pop("private_key"), "security.private_key: missing"),
    (lambda d: d["security"].pop("trust_dir"), "server_certificate_sha256 (the pin) or trust_dir"),
    (lambda d: d["security"].update(server_certificate_sha256="abc"), "security.server_certificate_sha256"),
    (lambda d: d.pop("heartbeat"), "heartbeat: missing"),
    (lambda d: d.update(colour="red"), "unknown field(s) ['colour']"),
])
def test_a_bad_tag_map_is_refused_naming_file_and_field(tmp_path, edit, words):
    doc = _doc()
    edit(doc)
    assert words in _error(doc, tmp_path)


def test_policy_none_needs_mode_none_and_no_certificates(tmp_path):
    doc = _doc()
    doc["security"] = {"policy": "None", "mode": "None"}
    p = tmp_path / "m.yaml"
    p.write_text(yaml.safe_dump(doc))
    assert tag_map.load(p).security.insecure


def test_relative_certificate_paths_are_relative_to_the_tag_map(tmp_path):
    doc = _doc()
    doc["security"].update(certificate="c/gw.der", private_key="c/gw.pem")
    (tmp_path / "sub").mkdir()
    p = tmp_path / "sub" / "m.yaml"
    p.write_text(yaml.safe_dump(doc))
    assert tag_map.load(p).security.certificate == str(tmp_path / "sub" / "c" / "gw.der")


# ---------------------------------------------------------------------------------- quality
NOW = datetime.datetime(2026, 12, 18, 12, 0, 0, tzinfo=UTC)
Q = tag_map.Tag("q_glc", "s=q", "pmol/(cell day)", 2.0, 0.5, 0.0, 20.0, 30.0)


def _r(value=1.0, vt="Double", good=True, name="Good", age=1.0):
    return Reading(value, vt, good, name, None if age is None else NOW - datetime.timedelta(seconds=age))


@pytest.mark.parametrize("reading, reason", [
    (_r(good=False, name="BadSensorFailure"), BAD_STATUS),
    (_r(good=False, name="UncertainLastUsableValue"), BAD_STATUS),
    (_r(age=None), NO_TIMESTAMP),
    (_r(age=30.5), STALE),
    (_r(age=-2.5), FUTURE),
    (_r(value="1.0", vt="String"), WRONG_TYPE),
    (_r(value=True, vt="Boolean"), WRONG_TYPE),
    (_r(value=math.inf), NON_FINITE),
    (_r(value=math.nan), NON_FINITE),
    (_r(value=10.0), OUT_OF_RANGE),     # 10 * 2 + 0.5 = 20.5 > 20
    (_r(value=-0.5), OUT_OF_RANGE),
])
def test_a_reading_that_fails_a_rule_is_rejected_with_its_reason(reading, reason):
    v, why = judge(Q, reading, NOW, future_tolerance_s=2.0)
    assert v is None and why.reason == reason and why.entry == "q_glc"


def test_a_good_reading_is_scaled_and_offset():
    assert judge(Q, _r(value=3.0, age=29.0), NOW, 2.0) == (6.5, None)
    assert judge(Q, _r(value=3, vt="Int32", age=-1.5), NOW, 2.0) == (6.5, None)   # within tolerance


def test_one_bad_entry_makes_the_whole_sample_invalid_and_is_counted_by_reason():
    p = tag_map.Tag("p_g0", "s=p", "%", low=0.0, high=100.0)
    check = SampleCheck((Q, p))
    values, rej = check.judge(7, {"q_glc": _r(), "p_g0": _r(good=False, name="BadCommunicationError")}, NOW)
    assert values == {"q_glc": 2.5} and [str(r) for r in rej] == ["p_g0: bad_status (BadCommunicationError)"]
    values, rej = check.judge(8, {"q_glc": _r()}, NOW)                # p_g0 not read at all
    assert rej and check.counts["missing"] == 1
    values, rej = check.judge(9, {"q_glc": _r(), "p_g0": _r(value=40.0)}, NOW)
    assert values == {"q_glc": 2.5, "p_g0": 40.0} and rej == []
    assert check.invalid_samples == 2 and check.counts[BAD_STATUS] == 1
    assert "sample 8 invalid: p_g0: missing" in check.last


# ---------------------------------------------------------------------------------- a real server
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_cert(out: Path, name: str) -> tuple[Path, Path]:
    subprocess.run([sys.executable, "-m", "glyco_guard.cli", "opcua", "cert", "--out", str(out),
                    "--name", name, "--uri", f"urn:glyco_guard:test:{name}"], check=True, cwd=REPO,
                   capture_output=True)
    return out / f"{name}_cert.der", out / f"{name}_key.pem"


@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    """Certificates of a DCS, a trusted gateway and a stranger; the two trust lists."""
    d = tmp_path_factory.mktemp("pki")
    certs = {n: make_cert(d, n) for n in ("dcs", "gateway", "stranger")}
    (d / "dcs_trusts").mkdir()
    (d / "gateway_trusts").mkdir()
    shutil.copy(certs["gateway"][0], d / "dcs_trusts")
    shutil.copy(certs["dcs"][0], d / "gateway_trusts")
    return d, certs


class HelperServer:
    """test/helpers/opcua_test_server.py in its own process, stopped by PID."""

    def __init__(self, pki, tmp: Path, *args: str):
        d, certs = pki
        self.endpoint = f"opc.tcp://127.0.0.1:{free_port()}/glyco_guard/"
        self.log = tmp / "writes.jsonl"
        self.proc = subprocess.Popen(
            [sys.executable, str(REPO / "test" / "helpers" / "opcua_test_server.py"), "--endpoint",
             self.endpoint, "--cert", str(certs["dcs"][0]), "--key", str(certs["dcs"][1]), "--uri",
             "urn:glyco_guard:test:dcs", "--trust-dir", str(d / "dcs_trusts"), "--log", str(self.log),
             *args], cwd=REPO, stdout=subprocess.PIPE, stderr=open(tmp / "server.err", "w"), text=True)
        line = self.proc.stdout.readline()       # the server prints READY once it listens
        assert line.startswith("READY "), (line, (tmp / "server.err").read_text()[-2000:])
        self.fingerprint = line.split()[1]

    def writes(self) -> list[dict]:
        return [json.loads(x) for x in self.log.read_text().splitlines()] if self.log.exists() else []

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(2)
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()


def gateway_map(pki, endpoint: str, cert: str = "gateway", **security) -> tag_map.TagMap:
    d, certs = pki
    doc = _doc()
    doc["endpoint"] = endpoint
    doc["security"].update({"certificate": str(certs[cert][0]), "private_key": str(certs[cert][1]),
                            "trust_dir": str(d / "gateway_trusts"), **security})
    return tag_map.parse(doc, str(d / "map.yaml"))


class Collected:
    def __init__(self, tags):
        self.check, self.samples, self.events = SampleCheck(tags.tags), [], []

    def on_sample(self, k, readings, t0):
        values, rej = self.check.judge(k, readings)
        self.samples.append((k, not rej, [r.reason for r in rej], [r.entry for r in rej]))

    def on_event(self, kind, text):
        self.events.append((kind, text))


def _link(tags, col, **kw):
    from plant_gateway.opcua_link import PlantLink
    return PlantLink(tags, col.on_sample, col.on_event, connect_timeout_s=8.0, **kw)


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_secure_session_quality_over_the_wire_and_one_write_per_setpoint(pki, tmp_path):
    # the faults come late enough for a session opened on a loaded host (0.2 s a sample)
    server = HelperServer(pki, tmp_path, "--period", "0.2", "--fault", "bad_status:q_glc:40",
                          "--fault", "stale:p_g0:41", "--fault", "future:mu:42", "--fault",
                          "wrong_type:x.Glc:43", "--fault", "out_of_range:q_glc:44")
    try:
        tags = gateway_map(pki, server.endpoint)
        col = Collected(tags)
        link = _link(tags, col)
        link.start()
        try:
            assert link.security_mode == "Basic256Sha256 SignAndEncrypt"
            assert link.server_fingerprint == server.fingerprint
            deadline = time.monotonic() + 40
            while time.monotonic() < deadline and not any(k >= 46 for k, *_ in col.samples):
                time.sleep(0.05)
            by_k = {k: (ok, reasons, entries) for k, ok, reasons, entries in col.samples}
            assert by_k[40] == (False, ["bad_status"], ["q_glc"])
            assert by_k[41] == (False, ["stale"], ["p_g0"])
            assert by_k[42] == (False, ["future"], ["mu"])
            assert by_k[43] == (False, ["wrong_type"], ["x.Glc"])
            assert by_k[44] == (False, ["out_of_range"], ["q_glc"])
            assert by_k[45][0] and by_k[46][0]
            link.write(9, 0.375)
            link.write(10, 1.0)
            time.sleep(1.0)
        finally:
            link.stop()
        w = server.writes()
        assert [x["nodes"] for x in w] == [["u_setpoint", "setpoint_sample", "heartbeat"]] * 2
        assert [x["values"][:2] for x in w] == [[0.375, 9], [1.0, 10]]
        assert w[1]["values"][2] == w[0]["values"][2] + 1          # the heartbeat counts on
        assert ("write_ok", "9 0.375") in col.events
    finally:
        server.stop()


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_an_untrusted_client_certificate_is_refused(pki, tmp_path):
    from plant_gateway.opcua_link import PlantLinkRefused
    server = HelperServer(pki, tmp_path)
    try:
        tags = gateway_map(pki, server.endpoint, cert="stranger")
        link = _link(tags, Collected(tags))
        with pytest.raises(PlantLinkRefused, match="refused the session .*BadCertificateUntrusted"):
            link.start()
        link.stop()
        assert server.writes() == []
    finally:
        server.stop()


@pytest.mark.ros
@pytest.mark.timeout(120)
def test_a_server_certificate_not_pinned_or_trusted_fails_the_start(pki, tmp_path):
    from plant_gateway.opcua_link import PlantLinkRefused
    d, _ = pki
    server = HelperServer(pki, tmp_path)
    try:
        wrong = "ab" * 32
        tags = gateway_map(pki, server.endpoint, server_certificate_sha256=wrong)
        link = _link(tags, Collected(tags))
        with pytest.raises(PlantLinkRefused, match=f"SHA-256 {server.fingerprint} is not the pinned {wrong}"):
            link.start()
        link.stop()
        empty = d / "empty_trust"
        empty.mkdir(exist_ok=True)
        tags = gateway_map(pki, server.endpoint, trust_dir=str(empty))
        link = _link(tags, Collected(tags))
        with pytest.raises(PlantLinkRefused, match="is not in the trust list"):
            link.start()
        link.stop()
        pinned = gateway_map(pki, server.endpoint, server_certificate_sha256=server.fingerprint)
        col = Collected(pinned)
        link = _link(pinned, col, read_only=True)
        link.start()               # the right pin: connected
        link.write(3, 0.5)         # read-only: never written
        time.sleep(0.5)
        link.stop()
        assert ("write_skipped", "read-only: sample 3 u=0.5 not written") in col.events
        assert server.writes() == []
    finally:
        server.stop()



# ---------------------------------------------------------------------------------- the graph on the virtual DCS
TIME_SCALE = 0.002      # 0.6 s of wall time a sample
SAMPLES = 30
# Timing tolerance: in real time the filter does not wait for the adaptor's θ (wait_for_adaptor is
# lockstep's), so which θ is in force at the first samples depends on when the adaptor's answer lands
# in each run, and the two closed loops apply slightly different inputs. Their trajectories must
# agree within these bounds at every sample; the plant itself is checked exactly (the DCS's
# measurements replayed through the simulator core with the inputs the DCS applied).
Q_GLC_REL_TOL = 0.03      # |q_glc(gateway) - q_glc(sim)| / q_glc(sim)
P_G0_ABS_TOL = 1.5        # percentage points of P_G0


def _records(out: Path) -> tuple[dict, dict]:
    """(measurement k -> record, filter answer k -> record) from a run's samples.jsonl."""
    meas, answers = {}, {}
    for line in (out / "samples.jsonl").read_text().splitlines():
        r = json.loads(line)
        if "measurement" in r:
            meas[r["measurement"]] = r
        elif "filter" in r:
            answers[r["filter"]] = r
    return meas, answers


def _dcs_run(tmp_path, name: str, client: tuple[Path, Path], dcs_lab_pki, expect_code=None,
             faults=(), samples: int = SAMPLES):
    # the DCS waits for the graph's first write (its start) and does not shed while the graph starts
    dcs = DcsProcess(tmp_path, dcs_lab_pki, {"start_timeout_s": 600.0, "heartbeat_timeout_s": 600.0,
                                             "faults": list(faults)},
                     time_scale=TIME_SCALE, samples=samples)
    try:
        dcs.wait_listening()
        doc = _doc()
        trusted = tmp_path / "trusted_servers"
        trusted.mkdir(exist_ok=True)
        shutil.copy(dcs_lab_pki.dcs[0], trusted)
        doc["endpoint"] = dcs.endpoint
        doc["security"].update(certificate=str(client[0]), private_key=str(client[1]), trust_dir=str(trusted))
        tags = tmp_path / f"{name}_map.yaml"
        tags.write_text(yaml.safe_dump(doc))
        out = tmp_path / name
        summary = run_cli(out, "--plant", "opcua", "--tag-map", str(tags), "--mode", "realtime",
                          "--time-scale", str(TIME_SCALE), "--samples", str(samples),
                          expect_code=expect_code, timeout=400)
    finally:
        dcs.stop()
    return out, summary, dcs


@pytest.mark.ros
@pytest.mark.timeout(900)
def test_the_graph_on_the_virtual_dcs_matches_the_simulator_plant_and_writes_only_certified_inputs(tmp_path):
    pki = Pki(tmp_path / "pki")
    out, summary, dcs = _dcs_run(tmp_path, "gateway", pki.client, pki)
    sim = run_cli(tmp_path / "sim", "--mode", "realtime", "--time-scale", str(TIME_SCALE), "--samples",
                  str(SAMPLES), timeout=400)
    assert summary["status"] == "ok", (summary.get("errors"), summary.get("warnings"))
    # the reference: a real-time run may be degraded by a late controller answer on a loaded host
    assert sim["status"] in ("ok", "degraded"), sim.get("errors")
    g_meas, g_ans = _records(out)
    s_meas, s_ans = _records(tmp_path / "sim")
    assert sorted(g_meas) == sorted(s_meas) == list(range(SAMPLES + 1))

    # the session: Basic256Sha256 SignAndEncrypt, the server's certificate checked
    log = (out / "logs" / "perfusion_sim.log").read_text()
    assert "Basic256Sha256 SignAndEncrypt, server certificate SHA-256" in log
    assert str(pki.client[1]) not in log and "PRIVATE KEY" not in log
    for f in ("summary.json", "params.yaml", "run.json"):
        assert "_key.pem" not in (out / f).read_text()
    bag = b"".join(p.read_bytes() for p in (out / "bag").rglob("*") if p.is_file())
    assert b"Basic256Sha256 SignAndEncrypt" in bag          # the gateway's diagnostics, recorded
    assert b"_key.pem" not in bag and b"PRIVATE KEY" not in bag

    # every setpoint the DCS received is the filter's certified answer for the sample it names
    setpoints = dcs.events("setpoint")
    assert [e["setpoint_sample"] for e in setpoints] == list(range(SAMPLES)), setpoints[:3]
    for e in setpoints:
        a = g_ans[e["setpoint_sample"]]
        assert a["certified"] and e["value"] == a["u_applied"], (e, a)
    assert dcs.events("rejected") == []
    assert all(e["mode"] == "REMOTE" for e in dcs.events("sample"))

    # the trajectory: within the timing tolerance of the simulator plant's at every sample
    assert g_meas[0] == s_meas[0]                   # the same initial state, seed and scenario
    for k in range(SAMPLES + 1):
        g, r = g_meas[k], s_meas[k]
        assert abs(g["q_glc"] - r["q_glc"]) <= Q_GLC_REL_TOL * r["q_glc"], (k, g["q_glc"], r["q_glc"])
        assert abs(g["p_g0"] - r["p_g0"]) <= P_G0_ABS_TOL, (k, g["p_g0"], r["p_g0"])

    # ...and the plant behind the gateway is the simulator exactly: each measurement the graph
    # received is the simulator core's, stepped with the inputs the DCS applied
    from glyco_guard.config import load_config, scenario_file
    from perfusion_sim.params import build_plant
    cfg = load_config(scenario_file("smoke"))
    plant = build_plant(cfg["perfusion_sim"], seed=summary["seed"])
    applied = {e["k"]: e["u_applied"] for e in dcs.events("sample")}
    fields = ("q_glc", "p_g0", "mu", "delay_min", "q_glc_nominal")
    m = plant.measure()                            # sample 0 (a measurement draws its noise)
    for k in range(SAMPLES + 1):
        if k:
            m = plant.step(applied[k])
            assert m.u_applied == g_meas[k]["u_applied"] == g_ans[k - 1]["u_applied"]
        assert m.k == k and [getattr(m, f) for f in fields] == [g_meas[k][f] for f in fields], k


@pytest.mark.ros
@pytest.mark.timeout(600)
def test_a_run_whose_gateway_certificate_the_dcs_does_not_trust_fails_at_the_start(tmp_path):
    pki = Pki(tmp_path / "pki")
    out, summary, dcs = _dcs_run(tmp_path, "stranger", pki.stranger, pki, expect_code=(2, 78))
    assert summary["status"] == "failed"
    reasons = json.dumps(summary["errors"])
    assert "BadCertificateUntrusted" in reasons or "refused the session" in reasons, reasons
    assert dcs.events("setpoint") == []


@pytest.mark.ros
@pytest.mark.timeout(600)
def test_a_bad_or_stale_value_is_marked_invalid_and_the_filters_fallback_is_written(tmp_path):
    pki = Pki(tmp_path / "pki")
    faults = [{"kind": "status", "at_sample": 8, "samples": 1, "code": "BadSensorFailure", "node": "q_glc"},
              {"kind": "stale_timestamp", "at_sample": 12, "samples": 1, "node": "p_g0"}]
    out, summary, dcs = _dcs_run(tmp_path, "faulty", pki.client, pki, faults=faults, samples=16)
    assert summary["status"] in ("ok", "degraded") and summary["errors"] == [], summary["errors"]
    meas, answers = _records(out)
    assert sorted(meas) == list(range(17))
    for k in (8, 12):         # published marked invalid (q_glc, p_g0 non-finite: null in the log)
        assert meas[k]["q_glc"] is None and meas[k]["p_g0"] is None, meas[k]
    assert all(meas[k]["q_glc"] is not None for k in meas if k not in (8, 12))
    log = (out / "logs" / "perfusion_sim.log").read_text()
    assert "sample 8 invalid: q_glc: bad_status (BadSensorFailure)" in log
    assert "sample 12 invalid: p_g0: stale" in log
    # the filter refused each and answered with its fallback, the plan it certified at k-1; the DCS
    # got exactly that, and the run's record check verifies every applied input
    setpoints = {e["setpoint_sample"]: e["value"] for e in dcs.events("setpoint")}
    assert sorted(setpoints) == list(range(16))
    for k in (8, 12):
        a = answers[k]
        assert a["fallback"] == "plan" and not a["certified"], a
        assert setpoints[k] == a["u_applied"] and a["u_applied"] in answers[k - 1]["plan"], (k, a)
    assert summary["input_check"]["ok"] and summary["input_check"]["samples_checked"] == 16
