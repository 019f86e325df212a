"""A small real OPC UA server (asyncua) with the virtual DCS's address space, for the gateway's tests.

Not the virtual DCS (`glyco-guard plant-server`): it writes one fixed plant measurement per sample
(the simulator's initial state, t_min advancing) and can spoil chosen entries at chosen samples
(`--fault bad_status:q_glc:3`, `stale:p_g0:4`, `future:mu:5`, `wrong_type:x.Glc:6`,
`out_of_range:q_glc:7`), so the gateway's quality checks are tested over a real socket and a real
secure session. Every write a client makes is logged as one JSON line (`--log`): the nodes and
values of the request and the status the server answered. Prints `READY <cert sha256>` once serving.
"""
from __future__ import annotations

import argparse
import asyncio
import datetime
import hashlib
import json
import math
import signal
import sys
from pathlib import Path

from asyncua import Server, ua
from asyncua.common.callback import CallbackType
from asyncua.crypto.truststore import TrustStore
from asyncua.crypto.validator import CertificateValidator, CertificateValidatorOptions

from glyco_ros.measurement_names import NAMES
from perfusion_sim.params import build_plant

NS = "urn:glyco_guard:virtual_dcs"


def _measurement() -> dict:
    m = build_plant({}, seed=0).measure()
    v = dict(t_min=m.t_min, q_glc=m.q_glc, p_g0=m.p_g0, q_glc_nominal=m.q_glc_nominal,
             p_g0_true=m.p_g0_true, mu=m.mu, u_applied=m.u_applied, delay_min=m.delay_min,
             disturbance_scale=1.0, input_source=-1.0)
    v.update({n: float(x) for n, x in zip(NAMES[-len(m.x):], m.x)})
    return v


async def main(a) -> None:
    server = Server()
    await server.init()
    server.set_endpoint(a.endpoint)
    await server.set_application_uri(a.uri)
    policies = [ua.SecurityPolicyType.Basic256Sha256_SignAndEncrypt]
    if a.allow_insecure:
        policies.append(ua.SecurityPolicyType.NoSecurity)
    server.set_security_policy(policies)
    await server.load_certificate(a.cert)
    await server.load_private_key(a.key)
    store = TrustStore([Path(a.trust_dir)], [])
    await store.load()
    server.set_certificate_validator(CertificateValidator(
        CertificateValidatorOptions.TRUSTED_VALIDATION | CertificateValidatorOptions.PEER_CLIENT, store))
    idx = await server.register_namespace(NS)
    obj = await server.nodes.objects.add_object(ua.NodeId("Bioreactor", idx), "Bioreactor")
    nodes = {}
    base = _measurement()
    faults = {}
    for f in a.fault:
        kind, entry, k = f.split(":")
        faults.setdefault(int(k), []).append((kind, entry))
    loose = {e for fs in faults.values() for kind, e in fs if kind == "wrong_type"}
    for n in NAMES:
        kind = ua.VariantType.UInt64 if n == "sample" else ua.VariantType.Double
        nodes[n] = await obj.add_variable(ua.NodeId(f"Bioreactor.{n}", idx), n,
                                          ua.Variant(0 if n == "sample" else base[n], kind))
    for n, kind in (("u_setpoint", ua.VariantType.Double), ("setpoint_sample", ua.VariantType.UInt64),
                    ("heartbeat", ua.VariantType.UInt32)):
        nodes[n] = await obj.add_variable(ua.NodeId(f"Bioreactor.{n}", idx), n, ua.Variant(0, kind))
        await nodes[n].set_writable()
    log = open(a.log, "a", buffering=1) if a.log else None
    names = {nodes[n].nodeid: n for n in ("u_setpoint", "setpoint_sample", "heartbeat")}

    def on_write(event, _dispatcher):
        if log is None or not event.is_external:
            return
        entry = {"nodes": [names.get(w.NodeId, str(w.NodeId)) for w in event.request_params.NodesToWrite],
                 "values": [w.Value.Value.Value for w in event.request_params.NodesToWrite],
                 "status": [r.name for r in event.response_params]}
        log.write(json.dumps(entry) + "\n")
    server.subscribe_server_callback(CallbackType.PostWrite, on_write)
    async with server:
        der = Path(a.cert).read_bytes()
        print(f"READY {hashlib.sha256(der).hexdigest()}", flush=True)
        k = 0
        while a.samples <= 0 or k <= a.samples:
            now = datetime.datetime.now(datetime.timezone.utc)
            await _write_sample(server, nodes, base, k, faults.get(k, []), loose, now)
            await server.write_attribute_value(nodes["sample"].nodeid, ua.DataValue(
                ua.Variant(k, ua.VariantType.UInt64), SourceTimestamp=now, ServerTimestamp=now))
            k += 1
            await asyncio.sleep(a.period)
        await asyncio.sleep(a.linger)
    if log is not None:
        log.close()


async def _write_sample(server, nodes, base: dict, k: int, faults: list, loose: set, now) -> None:
    """Every value of sample k (before `sample` itself), the faults of k spoiling theirs."""
    for n in NAMES[1:]:
        value, kind, status, ts = base[n], ua.VariantType.Double, ua.StatusCode(), now
        if n == "t_min":
            value = 5.0 * k
        for fk, fe in faults:
            if fe != n:
                continue
            if fk == "bad_status":
                status = ua.StatusCode(ua.StatusCodes.BadSensorFailure)
            elif fk == "stale":
                ts = now - datetime.timedelta(hours=1)
            elif fk == "future":
                ts = now + datetime.timedelta(minutes=10)
            elif fk == "wrong_type":
                value, kind = "NaN?", ua.VariantType.String
            elif fk == "out_of_range":
                value = 1e6
            elif fk == "non_finite":
                value = math.nan
        dv = ua.DataValue(ua.Variant(value, kind), StatusCode=status, SourceTimestamp=ts,
                          ServerTimestamp=now)
        if n in loose:       # a server serving a value of another type: no type check
            space = server.iserver.aspace
            space._nodes[nodes[n].nodeid].attributes[ua.AttributeIds.Value].value = dv
        else:
            await server.write_attribute_value(nodes[n].nodeid, dv)


def parse(argv=None):
    p = argparse.ArgumentParser()
    p.add_argument("--endpoint", required=True)
    p.add_argument("--cert", required=True)
    p.add_argument("--key", required=True)
    p.add_argument("--uri", required=True)
    p.add_argument("--trust-dir", required=True)
    p.add_argument("--period", type=float, default=0.5)
    p.add_argument("--samples", type=int, default=0)
    p.add_argument("--linger", type=float, default=2.0)
    p.add_argument("--log", default="")
    p.add_argument("--fault", action="append", default=[])
    p.add_argument("--allow-insecure", action="store_true")
    return p.parse_args(argv)


def _stop(signum, _frame):
    raise KeyboardInterrupt


if __name__ == "__main__":
    # a stop by SIGINT or SIGTERM, also when started from a shell's background job (SIGINT ignored)
    signal.signal(signal.SIGINT, _stop)
    signal.signal(signal.SIGTERM, _stop)
    try:
        asyncio.run(main(parse()))
    except KeyboardInterrupt:
        sys.exit(0)
