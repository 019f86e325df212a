"""The live view's face for `glyco-guard run` and `serve`: its options, and its start for a run.

An operator opens Foxglove, "Open connection" → Foxglove WebSocket → ws://HOST:PORT, and imports
config/foxglove_layout.json (layout.py). The rest of glyco_guard/live/: server.py (the Foxglove
server: channels, demand, JSON channels), source.py with bag_source.py and dds_source.py (where it
reads), pacer.py (sampled mode's CPU budget), status_json.py and cdr.py (the status channels),
process.py (the view's own process).
"""
from __future__ import annotations

from glyco_guard.live.pacer import DEFAULT_CPU_BUDGET_PCT, MIN_RATE_HZ
from glyco_guard.live.process import LiveView
from glyco_guard.live.server import DEFAULT_PORT, DEFAULT_RATE_HZ



def limits_from_config(cfg: dict) -> dict:
    """The operator's reference lines: every filter constraint's bound, and the P_G0 target."""
    out = {}
    sf = cfg.get("safety_filter", {})
    for name in sf.get("constraints", []) or []:
        c = sf.get(name, {})
        if "bound" in c:
            out[f"{c.get('signal', name)}_{'max' if c.get('sense', 'upper') == 'upper' else 'min'}"] = \
                float(c["bound"])
    p = cfg.get("controller", {}).get("p_g0_opt", cfg.get("margin_adaptor", {}).get("cost", {})
                                      .get("p_g0_opt"))
    if p is not None:
        out["p_g0_target"] = float(p)
    return out


def add_arguments(parser) -> None:
    """`--live [PORT]`, `--live-host`, `--live-rate`, `--live-source` for `run` and `serve`."""
    parser.add_argument("--live", type=int, nargs="?", const=DEFAULT_PORT, default=None,
                        metavar="PORT", help=f"serve a Foxglove live view on ws://HOST:PORT "
                                             f"(default port {DEFAULT_PORT}; 0 = any free port)")
    parser.add_argument("--live-host", default="127.0.0.1", metavar="HOST",
                        help="interface the live view binds (default loopback; 0.0.0.0 = all, "
                             "see docs/deployment.md)")
    parser.add_argument("--live-rate", type=_rate, default=DEFAULT_RATE_HZ, metavar="HZ",
                        help=f"live view: forward the newest message of each topic HZ times a "
                             f"second (default {DEFAULT_RATE_HZ:g}); 0 = every message (costs the "
                             f"loop CPU per message; the audit bag has every message either way)")
    parser.add_argument("--live-cpu-budget", type=_budget, default=DEFAULT_CPU_BUDGET_PCT,
                        metavar="PCT", help=f"live view, sampled: the view process's CPU, %% of "
                        f"one core (default {DEFAULT_CPU_BUDGET_PCT:g}): polls are spaced to fit "
                        f"it, never below {MIN_RATE_HZ:g} Hz; 0 = no budget")
    parser.add_argument("--live-source", choices=("auto", "bag", "dds"), default="auto",
                        help="live view, sampled: read what the audit recorder on this host "
                             "writes (bag: no DDS reader, costs the loop nothing) or subscribe "
                             "over DDS (dds); auto = bag when this host records, else dds")


def _rate(text: str) -> float:
    value = float(text)
    if not value >= 0:
        import argparse
        raise argparse.ArgumentTypeError(f"{text}: must be >= 0 (0 = every message)")
    return value


def _budget(text: str) -> float:
    value = float(text)
    if not 0 <= value <= 100:
        import argparse
        raise argparse.ArgumentTypeError(f"{text}: a share of one core in %, 0..100 (0 = no budget)")
    return value


def source_for(args, records_here: bool) -> str:
    """'bag' or 'dds' from `--live-source` (auto: the bag when this host records and the view is
    sampled); a choice that cannot work is an error naming why."""
    source = getattr(args, "live_source", "auto")
    if source == "auto":
        return "bag" if records_here and args.live_rate else "dds"
    if source == "bag" and not records_here:
        raise SystemExit("--live-source bag: the audit recorder does not run on this host "
                         "(drop --no-record, add audit_recorder to --nodes, or use dds)")
    if source == "bag" and not args.live_rate:
        raise SystemExit("--live-source bag: --live-rate 0 (every message) reads over DDS")
    return source


def start_for_run(args, domain: int, namespace: str, cfg: dict, out, env: dict | None = None,
                  records_here: bool = False, prog: str = "glyco-guard run"):
    """Start the view if `--live` was given; print where to connect. A view that cannot start
    (port taken) stops the run before any node starts: the operator asked for it."""
    if getattr(args, "live", None) is None:
        return None
    from pathlib import Path
    source = source_for(args, records_here)
    try:
        view = LiveView(domain, namespace, port=args.live, host=args.live_host,
                        limits=limits_from_config(cfg), rate_hz=args.live_rate, env=env,
                        log_path=Path(out) / "logs" / "live_view.log",
                        bag_root=Path(out) if source == "bag" else None,
                        cpu_budget_pct=getattr(args, "live_cpu_budget", DEFAULT_CPU_BUDGET_PCT),
                        u_desired_type=getattr(args, "controller_type", None)
                        or cfg.get("safety_filter", {}).get("u_desired_type"))
    except RuntimeError as exc:
        raise SystemExit(f"{prog}: --live: {exc}") from exc
    view.report, view.prog = True, prog
    budget = getattr(args, "live_cpu_budget", DEFAULT_CPU_BUDGET_PCT)
    rate = (f"newest message per topic at <= {args.live_rate:g} Hz"
            + (f" within {budget:g} % of a core" if budget else "")) if args.live_rate else \
        "every message"
    what = "read from the audit bag" if source == "bag" else "over DDS"
    print(f"{prog}: live view on {view.url}, {rate}, {what} (Foxglove: Open connection -> "
          f"Foxglove WebSocket; layout config/foxglove_layout.json)", flush=True)
    return view
