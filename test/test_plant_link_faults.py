"""Faults on the plant link over real sockets: the whole graph (`glyco-guard run --plant opcua`, real
DDS) against a virtual DCS process (real asyncua server, SignAndEncrypt) with one fault scheduled;
what the DCS received and applied (its log) is the ground truth (glyco_guard/plant_server/link_lab.py).
The cut link runs the DCS and the graph in two network namespaces (glyco_guard/testkit/netlab.py, root)."""
from __future__ import annotations

import os

import pytest

from ros_fixtures import domain

from glyco_guard.plant_server import link_lab

pytestmark = pytest.mark.ros

FAULTS = {f.name: f for f in link_lab.FAULTS}


@pytest.fixture
def ros_domain():
    with domain() as did:
        yield did


def _run(name, tmp_path, domain_id, **kw):
    line = link_lab.run_fault(FAULTS[name], tmp_path / name, domain_id, **kw)
    assert line["completed"], line
    assert line["uncertified_applied"] == 0, line
    assert line["retried_after_refusal"] == 0, line
    return line


@pytest.mark.timeout(400)
def test_server_restart_reconnects_and_the_dcs_sheds_meanwhile(tmp_path, ros_domain):
    line = _run("server_restart", tmp_path, ros_domain)
    assert line["gateway_named"]["connects"] >= 2, line            # reconnected with backoff
    assert line["gateway_named"]["link_lost"] >= 1, line
    assert line["outage_samples"] >= 1 and line["dcs_local_samples"] >= 1, line
    assert [m for m, _ in line["dcs_modes"]][:2] == ["LOCAL", "REMOTE"], line
    assert line["recovery_samples"] is not None, line
    _outage_named(line)


def _outage_named(line):
    """The run's own verdict on an outage: completed, degraded, the DCS's unseen samples named."""
    assert line["run_status"] == "degraded", line
    link = line["run_plant_link"] or {}
    assert link.get("outage_count", 0) >= 1 and link["outage_samples"], line
    # the DCS's samples the graph never saw, from the fault on (the reconnect's backoff may last longer)
    assert min(link["outage_samples"]) >= line["fault_window"][0], line
    assert link["outage_count"] <= line["graph_missing_measurements"], line
    assert set(link["dcs_input_source_on_return"].values()) == {"safe"}, line     # the DCS's local law


@pytest.mark.timeout(500)
def test_link_down_30s_dcs_local_then_remote(tmp_path, ros_domain):
    from glyco_guard.testkit import netlab
    if os.geteuid() != 0:
        pytest.fail("the two-namespace lab needs root (ip netns, veth); run as root as CI does",
                    pytrace=False)
    with netlab.veth_pair() as lab:
        line = _run("link_down_30s", tmp_path, ros_domain, lab=lab)
    # 30 s at 0.6 s a sample, the first 2 s still remote (the heartbeat timeout)
    assert line["dcs_local_samples"] >= 35, line
    assert [m for m, _ in line["dcs_modes"]][:2] == ["LOCAL", "REMOTE"], line
    assert line["recovery_samples"] is not None, line
    _outage_named(line)


@pytest.mark.timeout(400)
@pytest.mark.parametrize("name", ["bad_status", "uncertain_status", "stale_timestamp"])
def test_unusable_values_are_not_published(tmp_path, ros_domain, name):
    line = _run(name, tmp_path, ros_domain)
    w0, w1 = line["fault_window"]
    assert line["graph_missing_measurements"] >= w1 - w0, line    # those samples invalid, not passed on
    assert line["gateway_named"]["invalid_samples"] >= w1 - w0, line
    assert line["dcs_local_samples"] == 0, line                     # the fallback is still written
    assert line["recovery_samples"] is not None and line["recovery_samples"] <= 2, line
    assert line["run_status"] == "degraded" and not line["run_plant_link"], line   # fallbacks, named


@pytest.mark.timeout(400)
@pytest.mark.parametrize("name, status", [("write_access_denied", "BadUserAccessDenied"),
                                          ("write_out_of_range", "BadOutOfRange")])
def test_refused_setpoints_are_named_counted_not_retried(tmp_path, ros_domain, name, status):
    line = _run(name, tmp_path, ros_domain)
    w0, w1 = line["fault_window"]
    assert line["dcs_rejected"].get(status, 0) >= w1 - w0, line
    assert line["gateway_named"]["write_refused"] == line["dcs_rejected"][status], line
    assert line["dcs_hold_samples"] >= w1 - w0, line                # the DCS kept its last good setpoint
    assert line["recovery_samples"] is not None, line
    assert line["run_status"] == "degraded", line
