"""The virtual DCS (`glyco-guard plant-server`) and `glyco-guard opcua cert`: the supervisory-control
core and the settings in-process, then a real server in a subprocess (free port) against a real
asyncua client: address space and sample order, shedding and return, refused writes, security."""
from __future__ import annotations

import asyncio
import math
import os
import stat
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "helpers"))
from dcs_lab import DcsProcess, Pki, connect, nodes, write_setpoint  # noqa: E402

from glyco_guard.params.config import ConfigFileError  # noqa: E402
from glyco_guard.plant_server.dcs_config import load_dcs_config  # noqa: E402
from glyco_guard.plant_server.supervisory import LOCAL, REMOTE, Supervisory  # noqa: E402
from glyco_ros.measurement_msg import NAMES  # noqa: E402
from plant_gateway import certs  # noqa: E402


# ---------------------------------------------------------------------------- certificates
def test_cert_files_uri_and_key_mode(tmp_path):
    from asyncua.crypto import uacrypto
    from cryptography import x509
    old = os.umask(0o000)                       # a permissive umask must not leak into the key
    try:
        paths = certs.write_certificate(tmp_path, "gw", "urn:site:gw", days=30)
    finally:
        os.umask(old)
    assert stat.S_IMODE(paths.key.stat().st_mode) == 0o600
    cert = x509.load_der_x509_certificate(paths.cert.read_bytes())
    assert certs.certificate_uri(paths.cert) == "urn:site:gw"
    assert cert.extensions.get_extension_for_class(x509.BasicConstraints).value.ca is False
    assert b"PRIVATE KEY" in paths.key.read_bytes()
    # asyncua reads both (the format it is given by the gateway and the server)
    asyncio.run(uacrypto.load_certificate(str(paths.cert)))
    asyncio.run(uacrypto.load_private_key(str(paths.key)))
    with pytest.raises(certs.CertError, match="exists"):
        certs.write_certificate(tmp_path, "gw", "urn:site:gw")


@pytest.mark.parametrize("name, uri, days, field", [("a b", "urn:x", 10, "--name"),
                                                    ("ok", "no-colon", 10, "--uri"),
                                                    ("ok", "urn:x", 0, "--days")])
def test_cert_refuses_bad_arguments(tmp_path, name, uri, days, field):
    with pytest.raises(certs.CertError, match=field):
        certs.write_certificate(tmp_path, name, uri, days)
    assert not list(tmp_path.iterdir())


def test_cert_command(tmp_path, capsys):
    from glyco_guard.cli import main
    assert main(["opcua", "cert", "--out", str(tmp_path), "--name", "dcs", "--uri", "urn:a:dcs"]) == 0
    out = capsys.readouterr().out
    assert "urn:a:dcs" in out and "BEGIN" not in out          # no key material printed
    assert main(["opcua", "cert", "--out", str(tmp_path), "--name", "dcs"]) == 2
    assert "exists" in capsys.readouterr().err


# ---------------------------------------------------------------------------- the contract core
def _sup(**kw):
    args = dict(heartbeat_timeout_s=1.0, remote_after_good_writes=3, local_law="safe",
                local_safe_input=1.0, u_initial=0.8, now=0.0)
    args.update(kw)
    return Supervisory(**args)


def test_sheds_after_heartbeat_timeout_and_returns_after_n_good_writes():
    s = _sup()
    s.on_heartbeat(1, 0.5)
    assert s.check(1.4) is None and s.mode == REMOTE          # 0.9 s quiet < 1 s
    assert "heartbeat unchanged" in s.check(1.6) and s.mode == LOCAL
    d = s.decide(30.0)
    assert (d.u, d.source) == (1.0, "local") and s.local_samples == 1
    for i, hb in enumerate((2, 3)):
        s.on_heartbeat(hb, 2.0 + i)
        assert s.on_setpoint(0.7, 5 + i, 2.0 + i) == ("ok", None)
    s.on_heartbeat(4, 3.5)
    assert s.on_setpoint(0.4, 8, 3.6, hi=0.3)[0] == "out_of_range"   # a refusal restarts the count
    for i, hb in enumerate((5, 6)):
        s.on_heartbeat(hb, 4.0 + i * 0.5)
        assert s.on_setpoint(0.7, 9 + i, 4.0 + i * 0.5)[1] is None
    s.on_heartbeat(7, 5.0)
    verdict, change = s.on_setpoint(0.65, 11, 5.0)
    assert verdict == "ok" and "3 good setpoint writes" in change and s.mode == REMOTE
    d = s.decide(30.0)
    assert (d.u, d.source, d.setpoint_sample) == (0.65, "remote", 11)
    assert s.counts["sheds"] == 1 and s.counts["returns"] == 1 and s.counts["out_of_range"] == 1


def test_writes_without_a_live_heartbeat_do_not_bring_remote_back():
    s = _sup(remote_after_good_writes=1)
    s.check(2.0)
    assert s.mode == LOCAL
    assert s.on_setpoint(0.7, 1, 2.5) == ("ok", None)          # heartbeat still quiet
    s.on_heartbeat(9, 3.0)
    assert s.on_setpoint(0.7, 2, 3.0)[1] is not None and s.mode == REMOTE


@pytest.mark.parametrize("u", [math.nan, math.inf, -0.01, 1.01, True, "0.5"])
def test_bad_setpoints_never_stored(u):
    s = _sup()
    verdict, _ = s.on_setpoint(u, 3, 0.1)
    assert verdict in ("non_finite", "out_of_range") and s.setpoint == 0.8


def test_local_p_law_is_the_controllers_without_exploration():
    from controller_node.p_controller import PController, PControllerConfig
    cfg = PControllerConfig(u0=0.857, p_g0_opt=35.0, gain_per_point=0.08, exploration=0.05)
    s = _sup(local_law="p", controller=cfg)
    s.check(5.0)
    expected = PController(PControllerConfig(u0=0.857, p_g0_opt=35.0, gain_per_point=0.08,
                                              exploration=0.0)).compute(36.0)
    assert s.decide(36.0).u == expected == pytest.approx(0.857 - 0.08)


# ---------------------------------------------------------------------------- settings
def test_default_settings_load():
    cfg = load_dcs_config()
    assert cfg.heartbeat_timeout_s > 0 and cfg.remote_after_good_writes >= 1 and cfg.faults == ()


@pytest.mark.parametrize("text, field", [
    ("plant_server: {ros__parameters: {heartbeat_timout_s: 1}}", "heartbeat_timout_s"),
    ("plant_server: {ros__parameters: {remote_after_good_writes: 0}}", "remote_after_good_writes"),
    ("plant_server: {ros__parameters: {local_law: pid}}", "local_law"),
    ("plant_server: {ros__parameters: {setpoint_max: .nan}}", "setpoint_max"),
    ("plant_server: {ros__parameters: {faults: [{kind: flood, at_sample: 1}]}}", r"faults\[0\].kind"),
    ("plant_server: {ros__parameters: {faults: [{kind: status, at_sample: 1, code: Good}]}}",
     r"faults\[0\].code"),
    ("plant_server: {ros__parameters: {faults: [{kind: status, at_sample: 1, age_s: 3}]}}", "age_s"),
    ("dcs: {ros__parameters: {}}", "plant_server"),
])
def test_bad_settings_name_file_and_field(tmp_path, text, field):
    path = tmp_path / "dcs.yaml"
    path.write_text(text)
    with pytest.raises(ConfigFileError, match=field) as err:
        load_dcs_config(path)
    assert str(path) in str(err.value)


# ---------------------------------------------------------------------------- a real server
@pytest.fixture(scope="module")
def pki(tmp_path_factory):
    return Pki(tmp_path_factory.mktemp("pki"))


@pytest.fixture(scope="module")
def dcs(tmp_path_factory, pki):
    d = DcsProcess(tmp_path_factory.mktemp("dcs"), pki, {"heartbeat_timeout_s": 30.0})
    try:
        d.wait_listening()
        yield d
    finally:
        d.stop()


def _run(coro):
    return asyncio.run(asyncio.wait_for(coro, 120))


@pytest.mark.timeout(240)
def test_address_space_sample_last_and_setpoints_logged(dcs, pki):
    from asyncua import ua

    async def body():
        client = await connect(dcs.endpoint, pki.client)
        try:
            idx, n = await nodes(client)
            obj = client.get_node(ua.NodeId("Bioreactor", idx))
            children = {(await c.read_browse_name()).Name: c for c in await obj.get_children()}
            assert set(children) == set(NAMES) | {"mode", "mode_reason", "local_setpoint_samples",
                                                  "u_setpoint", "setpoint_sample", "heartbeat"}
            types = {name: (await children[name].read_data_value()).Value.VariantType
                     for name in ("sample", "q_glc", "x.Glc", "u_setpoint", "setpoint_sample",
                                  "heartbeat", "mode", "local_setpoint_samples")}
            assert types == {"sample": ua.VariantType.UInt64, "q_glc": ua.VariantType.Double,
                             "x.Glc": ua.VariantType.Double, "u_setpoint": ua.VariantType.Double,
                             "setpoint_sample": ua.VariantType.UInt64, "heartbeat": ua.VariantType.UInt32,
                             "mode": ua.VariantType.String, "local_setpoint_samples": ua.VariantType.UInt64}
            assert "pmol/(cell day)" in (await children["q_glc"].read_description()).Text
            assert "mM" in (await children["x.Glc"].read_description()).Text
            measured = [children[name] for name in NAMES]
            written, hb, seen = {}, 0, set()
            while len(written) < 6:
                dvs = await client.read_attributes(measured)
                k, k_stamp = dvs[0].Value.Value, dvs[0].SourceTimestamp
                # every value of sample k is written before `sample` says k
                assert all(dv.SourceTimestamp >= k_stamp for dv in dvs[1:]), k
                seen.add(k)
                if k not in written:
                    hb += 1
                    u = 0.80 + 0.01 * (k % 5)
                    codes = await write_setpoint(client, n, u, k, hb)
                    assert all(c.is_good() for c in codes), codes
                    written[k] = u
                await asyncio.sleep(0.05)
            await _next_sample(n, max(written))        # the step that applies the last one
            return written
        finally:
            await client.disconnect()

    written = _run(body())
    samples = {e["k"]: e for e in dcs.events("sample")}
    setpoints = {e["setpoint_sample"]: e for e in dcs.events("setpoint")}
    for k, u in written.items():
        assert setpoints[k]["value"] == u and setpoints[k]["sample"] == k
        assert samples[k + 1]["u_applied"] == u and samples[k + 1]["setpoint_sample"] == k
        assert samples[k + 1]["source"] == "certified"


@pytest.mark.timeout(240)
def test_bad_setpoints_refused_and_read_only_nodes(dcs, pki):
    from asyncua import ua

    async def body():
        client = await connect(dcs.endpoint, pki.client)
        try:
            _, n = await nodes(client)
            before = await n["u_setpoint"].read_value()
            codes = {}
            for u in (1.5, -0.2, math.nan, math.inf):
                codes[repr(u)] = (await write_setpoint(client, n, u, 7, 100))[1].name
            float_write = await client.uaclient.write(ua.WriteParameters(NodesToWrite=[ua.WriteValue(
                NodeId=n["u_setpoint"].nodeid, AttributeId=ua.AttributeIds.Value,
                Value=ua.DataValue(ua.Variant(0.5, ua.VariantType.Float)))]))
            mode_write = await client.uaclient.write(ua.WriteParameters(NodesToWrite=[ua.WriteValue(
                NodeId=n["mode"].nodeid, AttributeId=ua.AttributeIds.Value,
                Value=ua.DataValue(ua.Variant("REMOTE", ua.VariantType.String)))]))
            return before, await n["u_setpoint"].read_value(), codes, float_write[0], mode_write[0]
        finally:
            await client.disconnect()

    before, after, codes, float_code, mode_code = _run(body())
    assert set(codes.values()) == {"BadOutOfRange"}, codes
    assert after == before
    assert float_code.name == "BadTypeMismatch"
    assert mode_code.name in ("BadUserAccessDenied", "BadNotWritable")
    rejected = [e for e in dcs.events("rejected") if e["node"] == "u_setpoint"]
    assert {e["status"] for e in rejected} >= {"BadOutOfRange", "BadTypeMismatch"}
    assert len([e for e in rejected if e["status"] == "BadOutOfRange"]) >= 4


@pytest.mark.timeout(240)
def test_untrusted_client_and_security_none_refused(dcs, pki):
    from asyncua.ua.uaerrors import BadCertificateUntrusted

    async def stranger():
        client = await connect(dcs.endpoint, pki.stranger, uri="urn:glyco_guard:test:stranger")
        await client.disconnect()

    with pytest.raises(BadCertificateUntrusted):
        _run(stranger())
    with pytest.raises(Exception, match="No matching endpoints"):
        _run(connect(dcs.endpoint, None))


@pytest.mark.timeout(300)
def test_sheds_to_local_and_returns_after_good_writes(tmp_path, pki):
    d = DcsProcess(tmp_path, pki, {"heartbeat_timeout_s": 1.5, "remote_after_good_writes": 3,
                                   "local_law": "p"})

    async def body():
        client = await connect(d.endpoint, pki.client)
        try:
            _, n = await nodes(client)
            hb, k = 0, -1
            for _ in range(3):                     # remote, one write per sample
                k = await _next_sample(n, k)
                hb += 1
                await write_setpoint(client, n, 0.8, k, hb)
            while await n["mode"].read_value() != "LOCAL":      # the supervisory layer goes quiet
                await asyncio.sleep(0.1)
            reason = await n["mode_reason"].read_value()
            k = await _next_sample(n, await n["sample"].read_value())
            local = await n["local_setpoint_samples"].read_value()
            modes = []
            for _ in range(3):
                k = await _next_sample(n, k)
                hb += 1
                await write_setpoint(client, n, 0.8, k, hb)
                await asyncio.sleep(0.05)
                modes.append(await n["mode"].read_value())
            return reason, local, modes
        finally:
            await client.disconnect()

    try:
        d.wait_listening()
        reason, local, modes = _run(body())
    finally:
        d.stop()
    assert "heartbeat unchanged" in reason and local >= 1
    assert modes == ["LOCAL", "LOCAL", "REMOTE"]
    changes = d.events("mode")
    assert [e["mode"] for e in changes] == ["LOCAL", "REMOTE"]
    local_samples = [e for e in d.events("sample") if e["source"] == "safe"]
    assert local_samples and all(e["mode"] == "LOCAL" for e in local_samples)


async def _next_sample(n, after: int) -> int:
    while (k := await n["sample"].read_value()) <= after:
        await asyncio.sleep(0.05)
    return k


@pytest.mark.timeout(240)
def test_allow_insecure_offers_none_loudly(tmp_path, pki):
    d = DcsProcess(tmp_path, pki, {}, extra=["--allow-insecure"])

    async def body():
        client = await connect(d.endpoint, None)
        try:
            _, n = await nodes(client)
            return await n["mode"].read_value()
        finally:
            await client.disconnect()

    try:
        d.wait_listening()
        assert _run(body()) == "REMOTE"
    finally:
        d.stop()
    assert "INSECURE" in d.text()
    assert d.events("start")[0]["security"]["allow_insecure"] is True


def test_fault_line_certified_rule():
    """The fault lines' ground truth: a setpoint counts as certified for sample j only as the
    filter's answer to j, an element of an earlier answer's plan, or the safe input."""
    from glyco_guard.plant_server.link_lab import _certified
    answers = {4: {"u_applied": 0.8, "plan": [0.81, 0.82]}, 5: {"u_applied": 0.9, "plan": []}}
    assert _certified(0.8, 4, answers) and _certified(0.9, 5, answers)
    assert _certified(0.81, 5, answers) and _certified(0.82, 6, answers)   # plan elements 1, 2 of 4
    assert _certified(1.0, 9, answers)                                    # the safe input
    assert not _certified(0.5, 4, answers)                                # e.g. a value clipped to a range
    assert not _certified(0.8, 5, answers) and not _certified(0.82, 7, answers)
