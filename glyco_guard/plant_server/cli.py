"""`glyco-guard plant-server`: the virtual DCS (an OPC UA server stepping the perfusion simulator).

The plant is built exactly as `glyco-guard run` builds it (same scenario files, seed and
`perfusion_sim` block, perfusion_sim.params.build_plant), so a run against this server and a run
with the simulator node see the same plant; `at_sample` scenario events are applied here (the
supervisor cannot reach a DCS's parameters). Runs until SIGINT/SIGTERM (after the last sample it
keeps serving, so the gateway reads it), then exits 0.
"""
from __future__ import annotations

import argparse
import asyncio
import logging
import signal
import sys
from pathlib import Path

from glyco_guard.params.config import ConfigFileError

DEFAULT_ENDPOINT = "opc.tcp://127.0.0.1:4840/glyco_guard/"


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--endpoint", default=DEFAULT_ENDPOINT,
                        help=f"listen here (default {DEFAULT_ENDPOINT}; 4840/tcp is OPC UA's port)")
    parser.add_argument("--scenario", default="smoke", help="scenario file config/<name>.yaml (as run)")
    parser.add_argument("--config", action="append", default=[], help="extra parameter file(s) (as run)")
    parser.add_argument("--server-config", action="append", default=[], type=Path, metavar="FILE",
                        help="DCS settings over config/plant_server.yaml (plant_server: ros__parameters:)")
    parser.add_argument("--seed", type=int, default=None, help="override the seed (as run)")
    parser.add_argument("--samples", type=int, default=None,
                        help="stop stepping after this many samples (default: the scenario's)")
    parser.add_argument("--time-scale", type=float, default=1.0,
                        help="wall seconds per plant second, as `run --mode realtime --time-scale`")
    parser.add_argument("--cert", type=Path, help="the server's certificate (DER), `glyco-guard opcua cert`")
    parser.add_argument("--key", type=Path, help="the server's private key (PEM)")
    parser.add_argument("--trust-dir", type=Path, help="folder of trusted client certificates")
    parser.add_argument("--allow-insecure", action="store_true",
                        help="also offer SecurityPolicy None (logged loudly; never on a plant network)")
    parser.add_argument("--log", type=Path, help="JSON-lines log of samples, setpoints, modes, rejections")
    parser.add_argument("--no-compile", action="store_true", help="keep the plant's step on the CasADi VM")


def build(args):
    """The VirtualDcs of these arguments (the plant, its settings, security, log)."""
    from controller_node.p_controller import PControllerConfig
    from glyco_guard.params.config import load_config, scenario_file
    from glyco_guard.plant_server.dcs_config import load_dcs_config
    from glyco_guard.plant_server.dcs_log import DcsLog
    from glyco_guard.plant_server.security import ServerSecurity
    from glyco_guard.plant_server.server import VirtualDcs
    from glyco_guard.params.scenario_events import Event
    from perfusion_sim.params import COMPILE_STEP, build_plant

    if not args.time_scale > 0:
        raise ConfigFileError(f"--time-scale: must be > 0, got {args.time_scale}")
    security = ServerSecurity(args.cert, args.key, args.trust_dir, args.allow_insecure)
    security.check()                  # before the plant is built: a missing file fails at once
    cfg = load_config(scenario_file(args.scenario), *args.config)
    sc = cfg["scenario"]
    seed = args.seed if args.seed is not None else int(cfg.get("**", {}).get("seed", sc.get("seed", 0)))
    samples = args.samples if args.samples is not None else int(sc.get("samples", 300))
    events = [Event.from_dict(e, f"scenario.events[{i}]") for i, e in enumerate(sc.get("events", []) or [])]
    for ev in events:
        if ev.after_windows is not None:
            logging.getLogger("glyco_guard.plant_server").warning(
                "scenario event %s=%s after %d windows: not applied (a DCS sees no adaptor windows)",
                ev.parameter, ev.value, ev.after_windows)
    dcs_cfg = load_dcs_config(*args.server_config)
    sim = build_plant(cfg["perfusion_sim"], seed=seed)
    if COMPILE_STEP and not args.no_compile:
        sim.compile_step()
    ctl = {k: v for k, v in cfg["controller"].items() if k in ("u0", "p_g0_opt", "gain_per_point")}
    log = DcsLog(args.log)
    log.write("start", endpoint=args.endpoint, scenario=args.scenario, seed=seed, samples=samples,
              time_scale=args.time_scale, security=security.describe,
              heartbeat_timeout_s=dcs_cfg.heartbeat_timeout_s,
              remote_after_good_writes=dcs_cfg.remote_after_good_writes, local_law=dcs_cfg.local_law,
              faults=[{"kind": f.kind, "at_sample": f.at_sample, "samples": f.samples, **f.options}
                      for f in dcs_cfg.faults])
    return VirtualDcs(sim, dcs_cfg, endpoint=args.endpoint, time_scale=args.time_scale, samples=samples,
                      log=log, security=security, events=[e for e in events if e.at_sample is not None],
                      controller=PControllerConfig.from_dict(ctl))


async def serve(dcs, stop: asyncio.Event) -> None:
    await dcs.setup()
    async with dcs.server:
        print(f"plant-server: listening on {dcs.endpoint} ({', '.join(dcs.security.describe['policies'])})",
              flush=True)
        tasks = [asyncio.create_task(dcs.run_steps()), asyncio.create_task(dcs.watch_heartbeat())]
        await stop.wait()
        for t in tasks:
            t.cancel()
        await asyncio.gather(*tasks, return_exceptions=True)
    dcs.log.write("stop", sample=dcs.sim.k, counts=dcs.sup.counts,
                  local_setpoint_samples=dcs.sup.local_samples)
    dcs.log.close()


def run(args) -> int:
    logging.basicConfig(level=logging.WARNING, format="plant-server: %(levelname)s %(name)s: %(message)s")
    from glyco_guard.plant_server.security import SecurityError
    try:
        dcs = build(args)
    except (SecurityError, ValueError) as exc:
        if isinstance(exc, ConfigFileError):
            raise
        print(f"glyco-guard plant-server: {exc}", file=sys.stderr)
        return 2

    async def main() -> None:
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, stop.set)
        await serve(dcs, stop)

    try:
        asyncio.run(main())
    except OSError as exc:            # the port is taken, the address is not ours
        print(f"glyco-guard plant-server: cannot listen on {args.endpoint}: {exc}", file=sys.stderr)
        return 2
    return 0
