"""The virtual DCS: an asyncua server stepping the perfusion simulator in real time.

Address space (docs/deployment.md "On a real plant"; the default tag map targets it): namespace
`urn:glyco_guard:virtual_dcs`, object `Bioreactor` with one Double per measurement entry
(`Bioreactor.<entry>`, unit in the description), `Bioreactor.sample` (UInt64, written last for each
sample, so a client triggers on it), the writable `u_setpoint` (Double), `setpoint_sample` (UInt64),
`heartbeat` (UInt32), and the read-only `mode`, `mode_reason` (String) and
`local_setpoint_samples` (UInt64). Writes to the writable three are judged here, before the address
space takes them: a setpoint outside the accepted range or non-finite is refused with BadOutOfRange,
in a `deny_writes` window with BadUserAccessDenied; each verdict is logged.
"""
from __future__ import annotations

import asyncio
import datetime
import logging
import math
import time

from asyncua import Server, ua

from glyco_guard.plant_server.dcs_log import DcsLog
from glyco_guard.plant_server.supervisory import OK, OUT_OF_RANGE, Supervisory
from glyco_ros.measurement_msg import INPUT_SOURCES, NAMES
from perfusion_model.reactor import STATE_NAMES
from perfusion_sim.simulator import SAMPLE_MINUTES

NAMESPACE_URI = "urn:glyco_guard:virtual_dcs"
UNITS = {"sample": "step index k", "t_min": "min since start", "q_glc": "pmol/(cell day)",
         "p_g0": "%", "q_glc_nominal": "pmol/(cell day)", "p_g0_true": "%", "mu": "1/day",
         "u_applied": "fraction of low-glucose medium (0..1)", "delay_min": "min",
         "disturbance_scale": "1", "input_source": "index into " + ",".join(INPUT_SOURCES)}
UNITS.update({f"x.{s}": "mM" for s in STATE_NAMES})
STATUS_NODES = {"mode": ua.VariantType.String, "mode_reason": ua.VariantType.String,
                "local_setpoint_samples": ua.VariantType.UInt64}
WRITABLE = {"u_setpoint": ua.VariantType.Double, "setpoint_sample": ua.VariantType.UInt64,
            "heartbeat": ua.VariantType.UInt32}
STATUS_TEXT = {OUT_OF_RANGE: ua.StatusCodes.BadOutOfRange, "non_finite": ua.StatusCodes.BadOutOfRange,
               "access_denied": ua.StatusCodes.BadUserAccessDenied}
_log = logging.getLogger("glyco_guard.plant_server")


def measurement_values(m, disturbance_scale: float, input_source: str | None) -> dict:
    """{entry: value} of one sample, in glyco_ros.measurement_msg.NAMES order (sample excluded)."""
    values = {"t_min": m.t_min, "q_glc": m.q_glc, "p_g0": m.p_g0, "q_glc_nominal": m.q_glc_nominal,
              "p_g0_true": m.p_g0_true, "mu": m.mu, "u_applied": m.u_applied, "delay_min": m.delay_min,
              "disturbance_scale": disturbance_scale,
              "input_source": float(-1 if input_source is None else INPUT_SOURCES.index(input_source))}
    values.update({f"x.{s}": float(v) for s, v in zip(STATE_NAMES, m.x)})
    return {n: float(values[n]) for n in NAMES if n != "sample"}


class VirtualDcs:
    """The server, the plant and the supervisory contract on one asyncio loop (no threads: a write
    and a step never interleave)."""

    def __init__(self, sim, cfg, *, endpoint: str, time_scale: float, samples: int, log: DcsLog,
                 security, events=(), controller=None):
        self.sim, self.cfg, self.endpoint, self.log = sim, cfg, endpoint, log
        self.period = SAMPLE_MINUTES * 60.0 * time_scale
        self.samples, self.security, self.events = samples, security, list(events)
        self.sup = Supervisory(heartbeat_timeout_s=cfg.heartbeat_timeout_s,
                               remote_after_good_writes=cfg.remote_after_good_writes,
                               local_law=cfg.local_law, local_safe_input=cfg.local_safe_input,
                               u_initial=sim.u_prev, now=time.monotonic(), controller=controller)
        self.server = Server()
        self.nodes: dict[str, ua.NodeId] = {}
        self.first_write = asyncio.Event()
        self.last = None                 # the last Measurement
        self.done = asyncio.Event()
        self.link_up = True
        self.stepping = False

    # ------------------------------------------------------------------ setup
    async def setup(self) -> None:
        s = self.server
        await s.init()
        s.set_endpoint(self.endpoint)
        s.set_server_name("glyco_guard virtual DCS")
        await self.security.apply(s)
        idx = await s.register_namespace(NAMESPACE_URI)
        obj = await s.nodes.objects.add_object(ua.NodeId("Bioreactor", idx), ua.QualifiedName("Bioreactor", idx))
        m = self.sim.measure()
        first = measurement_values(m, self.sim.disturbance_scale, None)
        for name in NAMES:
            value = (ua.Variant(0, ua.VariantType.UInt64) if name == "sample"
                     else ua.Variant(first[name], ua.VariantType.Double))
            await self._add(obj, idx, name, value, f"{name} [{UNITS[name]}]")
        for name, vt in STATUS_NODES.items():
            await self._add(obj, idx, name, ua.Variant(self._status_value(name), vt), name)
        for name, vt in WRITABLE.items():
            init = self.sup.setpoint if name == "u_setpoint" else 0
            node = await self._add(obj, idx, name, ua.Variant(init, vt), name)
            await node.set_writable()
        self._hook_writes()

    async def _add(self, obj, idx: int, name: str, value: ua.Variant, description: str):
        nid = ua.NodeId(f"Bioreactor.{name}", idx)
        node = await obj.add_variable(nid, ua.QualifiedName(name, idx), value, datatype=None)
        await node.write_attribute(ua.AttributeIds.Description,
                                   ua.DataValue(ua.Variant(ua.LocalizedText(description))))
        self.nodes[name] = nid
        return node

    def _status_value(self, name: str):
        return {"mode": self.sup.mode, "mode_reason": self.sup.reason,
                "local_setpoint_samples": self.sup.local_samples}[name]

    # ------------------------------------------------------------------ writes
    def _hook_writes(self) -> None:
        """Judge writes to our writable nodes before the address space takes them: asyncua's value
        setter cannot refuse a write, so the session's write service is wrapped (this instance only)."""
        service = self.server.iserver.attribute_service
        original = service.write
        ours = {self.nodes[n]: n for n in WRITABLE}

        async def write(params: ua.WriteParameters, user=None):
            k = self.sim.k
            items = list(params.NodesToWrite)
            names = [ours.get(wv.NodeId) if wv.AttributeId == ua.AttributeIds.Value else None
                     for wv in items]
            verdicts = self._judge(items, names, k)
            passed = [wv for wv, v in zip(items, verdicts) if v is None]
            kwargs = {} if user is None else {"user": user}
            results = iter(await original(ua.WriteParameters(NodesToWrite=passed), **kwargs) if passed else [])
            out = [ua.StatusCode(v) if v is not None else next(results) for v in verdicts]
            self._after_writes(items, names, out, verdicts, k)
            return out

        service.write = write

    def _judge(self, items, names, k: int) -> list:
        """A status code per item that is refused here, None for those the address space may take."""
        verdicts: list = [None] * len(items)
        answers = next((wv.Value.Value.Value for wv, n in zip(items, names)
                        if n == "setpoint_sample" and wv.Value is not None and wv.Value.Value is not None),
                       None)
        for i, (wv, name) in enumerate(zip(items, names)):
            if name != "u_setpoint":
                continue
            variant = wv.Value.Value if wv.Value is not None else None
            if variant is None or variant.VariantType != ua.VariantType.Double:
                continue                          # the address space answers BadTypeMismatch
            lo, hi = self.cfg.setpoint_min, self.cfg.setpoint_max
            narrowed = self.cfg.fault("setpoint_range", k)
            if narrowed:
                lo, hi = max(lo, narrowed.options["min"]), min(hi, narrowed.options["max"])
            value = variant.Value
            verdict = Supervisory.judge(value, lo, hi, denied=self.cfg.fault("deny_writes", k) is not None)
            if verdict != OK:
                verdicts[i] = STATUS_TEXT[verdict]
                self.sup.refused(verdict)
                self.log.write("rejected", node="u_setpoint", value=_jsonable(value),
                               status=ua.StatusCode(verdicts[i]).name, reason=verdict, sample=k,
                               setpoint_sample=answers, range=[lo, hi])
        return verdicts

    def _after_writes(self, items, names, results, verdicts, k: int) -> None:
        now = time.monotonic()
        got = {n: wv.Value.Value.Value for wv, n, r in zip(items, names, results) if n and r.is_good()}
        for wv, n, r, v in zip(items, names, results, verdicts):
            if n and v is None and not r.is_good():       # refused by the address space (type)
                self.log.write("rejected", node=n, value=_jsonable(wv.Value.Value.Value),
                               status=r.name, reason="type", sample=k)
                if n == "u_setpoint":
                    self.sup.refused("type")
        if "heartbeat" in got:
            self.sup.on_heartbeat(got["heartbeat"], now)
        if "u_setpoint" not in got:
            return
        setpoint_sample = got.get("setpoint_sample")
        if setpoint_sample is None:           # written earlier: the node's value
            dv = self.server.iserver.aspace.read_attribute_value(self.nodes["setpoint_sample"],
                                                                 ua.AttributeIds.Value)
            setpoint_sample = dv.Value.Value if dv.Value is not None else None
        _, change = self.sup.on_setpoint(got["u_setpoint"], setpoint_sample, now)
        self.log.write("setpoint", value=got["u_setpoint"], setpoint_sample=setpoint_sample,
                       sample=k, mode=self.sup.mode, heartbeat=self.sup.heartbeat)
        self.first_write.set()
        if change:
            asyncio.get_running_loop().create_task(self._mode_changed(change))

    async def _mode_changed(self, reason: str) -> None:
        self.log.write("mode", mode=self.sup.mode, reason=reason, sample=self.sim.k)
        (_log.warning if self.sup.mode == "LOCAL" else _log.info)("DCS %s", reason)
        await self._write_status()

    async def _write_status(self) -> None:
        for name, vt in STATUS_NODES.items():
            await self.server.write_attribute_value(
                self.nodes[name], ua.DataValue(ua.Variant(self._status_value(name), vt)))

    # ------------------------------------------------------------------ samples
    async def publish(self, m, source: str | None, decision=None) -> None:
        """Write sample k: every value with its SourceTimestamp = the DCS's time of the sample,
        `sample` last. A fault window may mark values Bad/Uncertain or stamp them stale."""
        now = datetime.datetime.now(datetime.timezone.utc)
        values = measurement_values(m, self.sim.disturbance_scale, source)
        status = self.cfg.fault("status", m.k)
        stale = self.cfg.fault("stale_timestamp", m.k)
        for name, value in values.items():
            code, stamp = ua.StatusCodes.Good, now
            if status and status.options["node"] in ("*", name):
                code = getattr(ua.StatusCodes, status.options["code"])
            if stale and stale.options["node"] in ("*", name):
                stamp = now - datetime.timedelta(seconds=stale.options["age_s"])
            await self.server.write_attribute_value(self.nodes[name], ua.DataValue(
                ua.Variant(value, ua.VariantType.Double), StatusCode=ua.StatusCode(code),
                SourceTimestamp=stamp, ServerTimestamp=now))
        await self._write_status()
        await self.server.write_attribute_value(self.nodes["sample"], ua.DataValue(
            ua.Variant(m.k, ua.VariantType.UInt64), SourceTimestamp=now, ServerTimestamp=now))
        self.last = m
        fault = [f.kind for f in (status, stale) if f]
        self.log.write("sample", k=m.k, t_min=m.t_min, u_applied=m.u_applied, q_glc=m.q_glc,
                       p_g0=m.p_g0, source=source, mode=self.sup.mode,
                       disturbance_scale=self.sim.disturbance_scale,
                       setpoint_sample=decision.setpoint_sample if decision else None,
                       source_timestamp=now.isoformat(), **({"faults": fault} if fault else {}))

    async def step_once(self) -> None:
        k = self.sim.k
        for ev in [e for e in self.events if e.fired_at is None and e.at_sample is not None
                   and k >= e.at_sample]:
            ev.fired_at = k
            self.sim.set_disturbance_scale(ev.value)
            self.log.write("event", parameter=ev.parameter, value=ev.value, sample=k)
        change = self.sup.check(time.monotonic())
        if change:
            await self._mode_changed(change)
        d = self.sup.decide(self.last.p_g0 if self.last is not None else math.nan)
        m = self.sim.step(d.u)
        source = "safe" if d.source == "local" else ("certified" if d.setpoint_sample == k else "hold")
        await self.publish(m, source, d)

    async def run_steps(self) -> None:
        """Sample 0 now; the step clock starts with the first good setpoint write (or
        start_timeout_s after sample 0), the first step a full period after it."""
        await self.publish(self.sim.measure(), None)
        try:
            await asyncio.wait_for(self.first_write.wait(), self.cfg.start_timeout_s)
        except asyncio.TimeoutError:
            self.log.write("clock", reason=f"no setpoint write within {self.cfg.start_timeout_s:g} s")
        t0 = time.monotonic()
        self.sup.start(t0)            # the heartbeat watchdog arms with the step clock
        self.stepping = True
        while self.samples == 0 or self.sim.k < self.samples:
            k = self.sim.k
            await asyncio.sleep(max(0.0, t0 + (k + 1) * self.period - time.monotonic()))
            await self.step_once()
            restart = self.cfg.fault("server_restart", self.sim.k)
            if restart and restart.at_sample == self.sim.k:
                asyncio.get_running_loop().create_task(self.restart_endpoint(restart.options["down_s"]))
        self.log.write("done", samples=self.sim.k, counts=self.sup.counts,
                       local_setpoint_samples=self.sup.local_samples)
        self.done.set()

    async def watch_heartbeat(self) -> None:
        while True:
            await asyncio.sleep(self.cfg.poll_s)
            if not self.stepping or self.done.is_set():
                continue
            change = self.sup.check(time.monotonic())
            if change:
                await self._mode_changed(change)

    async def restart_endpoint(self, down_s: float) -> None:
        """The OPC UA endpoint goes away (every session with it) and comes back after `down_s`,
        as a DCS's OPC UA server restarting while its controllers run on."""
        bserver = self.server.bserver
        self.log.write("endpoint_down", sample=self.sim.k, down_s=down_s)
        _log.warning("OPC UA endpoint down for %.1f s (fault server_restart)", down_s)
        self.link_up = False
        await bserver.stop()
        await asyncio.sleep(down_s)
        await bserver.start()
        self.link_up = True
        self.log.write("endpoint_up", sample=self.sim.k)


def _jsonable(v):
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)
    return v if isinstance(v, (int, float, str, type(None))) else repr(v)
