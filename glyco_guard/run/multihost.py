"""The graph over more than one host: `--nodes`, `--discovery`, `--wait-remote`, outages, link delays.

Why a module of its own: `glyco-guard run` and `glyco-guard serve` share it, and the run (run/plan.py, supervise.py, finish.py) only
calls it at a few places (arguments, environment, the remote wait, the summary).

- `--nodes`: the nodes this host starts (default: all, i.e. one host as before). The supervisor's
  readiness check counts subscribers and publishers over the whole DDS graph, so nodes on another
  host count as soon as discovery has matched them; `wait_for_remote` first waits for the remote
  nodes by name so that a missing host is reported as such (`--wait-remote S`).
- `--discovery`: `localhost` (nothing leaves loopback), `subnet` (SPDP multicast on every interface,
  ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET), `peers:HOST[,HOST...]` (unicast to the named hosts,
  ROS_STATIC_PEERS, and `config/fastdds_unicast.xml`, which turns multicast off, for networks
  without it). Both ends of a link must use the same mode and ROS_DOMAIN_ID.
- `outages(record)`: spans of samples the plant stepped without the filter's answer, or the filter's
  statuses never reached the supervisor, with the wall seconds between the last answered sample
  before and the first after (summary.json `outages`).
- `link_delays(bag)`: per topic, the recorder's receive time minus the sender's source timestamp
  (DDS, the sender's wall clock): one-way latency plus the clock offset between the two hosts
  (summary.json `link_delay_ms`); on one host, latency only.
"""
from __future__ import annotations

import argparse
import ipaddress
import socket
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from glyco_guard.params.config import CONFIG_DIR
from glyco_guard.proc.graph_names import NODES
from glyco_guard.proc.supervision import raise_if_one_exited

ALL_NODES = NODES
UNICAST_PROFILE = CONFIG_DIR / "fastdds_unicast.xml"      # shipped next to the scenario files


class MultiHostError(ValueError):
    """A --nodes/--discovery value that cannot work; the message is one line."""


@dataclass(frozen=True)
class Discovery:
    mode: str                       # localhost | subnet | peers
    peers: tuple[str, ...] = ()

    def __str__(self) -> str:
        return self.mode if self.mode != "peers" else "peers:" + ",".join(self.peers)


def parse_discovery(value: str) -> Discovery:
    v = value.strip()
    if v in ("localhost", "subnet"):
        return Discovery(v)
    if v.startswith("peers:"):
        peers = tuple(p.strip() for p in v[len("peers:"):].split(",") if p.strip())
        if not peers:
            raise MultiHostError("--discovery peers: needs at least one host, e.g. peers:10.0.0.2")
        for p in peers:
            try:
                ipaddress.ip_address(p)
            except ValueError:
                try:
                    socket.getaddrinfo(p, None, socket.AF_INET)
                except OSError:
                    raise MultiHostError(f"--discovery peers: cannot resolve host {p!r}") from None
        return Discovery("peers", peers)
    raise MultiHostError(f"--discovery {value!r}: use localhost, subnet or peers:HOST[,HOST...]")


def parse_nodes(value: str | None, allowed=ALL_NODES) -> tuple[str, ...]:
    if value is None:
        return tuple(allowed)
    names = tuple(n.strip() for n in value.split(",") if n.strip())
    elsewhere = [n for n in names if n in ALL_NODES and n not in allowed]
    if elsewhere:
        raise MultiHostError(f"--nodes: {', '.join(elsewhere)} cannot be served; it runs with the "
                             f"supervisor (glyco-guard run --nodes ...); choose from {','.join(allowed)}")
    unknown = [n for n in names if n not in allowed]
    if unknown or not names:
        raise MultiHostError(f"--nodes {value!r}: unknown node(s) {', '.join(unknown) or '(none)'}; "
                             f"choose from {','.join(allowed)}")
    return tuple(n for n in allowed if n in names)


def add_arguments(parser: argparse.ArgumentParser, *, serve: bool = False) -> None:
    parser.add_argument("--nodes", default=None, metavar="N[,N...]",
                        help="nodes to start on this host (default: all); the others are expected "
                             "over the network" if not serve else "nodes to start on this host")
    parser.add_argument("--discovery", default="localhost", metavar="MODE",
                        help="localhost (default) | subnet (multicast discovery on the LAN) | "
                             "peers:HOST[,HOST...] (unicast only, no multicast needed)")
    parser.add_argument("--key-file", default=None, metavar="PATH",
                        help="the message-authentication key shared with the other hosts (mode 0600; "
                             "`glyco-guard key new PATH`; default $GLYCO_GUARD_KEY_FILE); needed by "
                             "serve and by a run with nodes elsewhere, a one-host run makes its own")
    if not serve:
        parser.add_argument("--wait-remote", type=float, default=90.0, metavar="S",
                            help="seconds to wait for the nodes of other hosts (default 90)")


def discovery_env(env: dict, disc: Discovery) -> dict:
    """The ROS/Fast DDS environment for `disc` (on top of proc/supervision.ros_env's). A Fast DDS
    profile the user set (FASTRTPS_/FASTDDS_DEFAULT_PROFILES_FILE, e.g. for security) is kept; in
    peers mode ours is used only if there is none (then the user's must turn multicast off)."""
    env = dict(env)
    env.pop("ROS_STATIC_PEERS", None)          # only the peers named by --discovery
    if disc.mode == "localhost":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    elif disc.mode == "subnet":
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
    else:
        # SUBNET (measured: LOCALHOST works too with peers); the profile turns multicast off, and
        # 127.0.0.1 among the peers lets the nodes of this host find each other without it
        env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "SUBNET"
        env["ROS_STATIC_PEERS"] = ";".join(("127.0.0.1",) + disc.peers)
        if not (env.get("FASTRTPS_DEFAULT_PROFILES_FILE") or env.get("FASTDDS_DEFAULT_PROFILES_FILE")):
            env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(UNICAST_PROFILE)
    return env


def apply_to_process(disc: Discovery) -> None:
    """The supervisor's own rclpy context reads the environment at rclpy.init: set it here too."""
    import os
    new = discovery_env(dict(os.environ), disc)
    if "ROS_STATIC_PEERS" not in new:
        os.environ.pop("ROS_STATIC_PEERS", None)
    os.environ.update(new)


def remote_nodes(local: tuple[str, ...], wanted: list[str]) -> list[str]:
    return [n for n in wanted if n not in local]


def wait_for_remote(node, executor, children, remote: list[str], namespace: str, timeout: float,
                    disc: Discovery, domain: int, fqns: dict | None = None) -> None:
    """Block until every node of `remote` is in the graph (by name in `namespace`, or by the fully
    qualified name `fqns` gives it: the configured controller; None there: not waited for by name,
    readiness waits for its writer); else one line naming what is missing and how to start it."""
    if not remote:
        return
    fqns = fqns or {}
    wanted = {n: fqns.get(n, f"{namespace}/{n}") for n in remote}
    wanted = {n: f for n, f in wanted.items() if f is not None}
    deadline = time.monotonic() + timeout
    missing = list(wanted)
    while time.monotonic() < deadline and wanted:
        executor.spin_once(timeout_sec=0.1)
        raise_if_one_exited(children)
        present = {f"{ns.rstrip('/')}/{n}" for n, ns in node.get_node_names_and_namespaces()}
        missing = [n for n, f in wanted.items() if f not in present]
        if not missing:
            return
    if not missing:
        return
    shown = [n if wanted[n] == f"{namespace}/{n}" else wanted[n] for n in missing]
    raise RuntimeError(f"remote node(s) not found after {timeout:g} s: {', '.join(shown)} (on "
                       f"ROS_DOMAIN_ID {domain}, discovery {disc}); "
                       + start_hint(missing, wanted, disc, domain))


def start_hint(missing: list[str], fqns: dict, disc: Discovery, domain: int) -> str:
    """How to bring the missing nodes up: the words differ on one host and across hosts."""
    hints = []
    # `serve` starts our controller as /perfusion/controller: no help for one named otherwise
    served = [n for n in missing if n != "controller" or fqns[n] == "/perfusion/controller"]
    if served:
        where = "on this host" if disc.mode == "localhost" else "on the other host"
        hints.append(f"start {','.join(served)} {where} with `glyco-guard serve --nodes "
                     f"{','.join(served)} --domain {domain} --discovery {disc}`")
    if "controller" in missing:
        ns, _, base = fqns["controller"].rpartition("/")
        hints.append(f"{'or ' if served else ''}start your controller as node {fqns['controller']} "
                     f"(the one --controller-node names: `--ros-args -r __node:={base} -r "
                     f"__ns:={ns or '/'}`, ROS_DOMAIN_ID={domain}), or name yours with --controller-node")
    if disc.mode == "localhost":
        hints.append("--discovery localhost sees only nodes on this host (ROS_AUTOMATIC_DISCOVERY_RANGE"
                     "=LOCALHOST and the same ROS_DOMAIN_ID in their environment)")
    else:
        hints.append(f"check the link and that the firewall lets UDP {7400 + 250 * domain}-"
                     f"{7400 + 250 * domain + 11 + 2 * 20} through")
    return "; ".join(hints)


def outages(record) -> list[dict]:
    """Spans of samples without the remote filter's answer (plant fallback) or without its status
    at the supervisor, merged; seconds from the last answered sample before to the first after."""
    import numpy as np
    s = record.read_samples()
    ks = s.trajectory_ks()
    src = s.m["input_source"]
    # INPUT_SOURCES[0] is "certified": the filter's answer for that sample
    bad = [int(k) for k in ks if src[k + 1] != 0 or not s.answered[k]]
    spans, out = [], []
    for k in bad:
        if spans and k == spans[-1][1] + 1:
            spans[-1][1] = k
        else:
            spans.append([k, k])
    fks, walls = s.filter_ks, s.filter_walls
    for start, end in spans:
        i = int(np.searchsorted(fks, start))               # statuses before: fks[:i]
        j = int(np.searchsorted(fks, end, side="right"))   # statuses after: fks[j:]
        seconds = round(float(walls[j] - walls[i - 1]), 2) if i > 0 and j < len(fks) else None
        span = range(start, end + 1)
        out.append({"start_sample": start, "end_sample": end, "samples": end - start + 1,
                    "filter_statuses_missing": sum(1 for j in span if not s.answered[j]),
                    "plant_fallbacks": sum(1 for j in span if s.measured[j + 1] and int(src[j + 1]) != 0),
                    "seconds": seconds})
    return out


def link_delays(bag: Path, topics=("measurement", "u_applied", "u_desired", "safety_filter/status",
                                   "margin_adaptor/status")) -> dict:
    """Per topic: receive (recorder) − source timestamp (sender), ms: median, p95, max, count."""
    from audit_recorder.hashchain import observe
    by_topic: dict[str, list[float]] = {}
    try:
        for o in observe(bag):
            name = o.topic.rsplit("/perfusion/", 1)[-1]
            if name in topics and o.publish_time:
                by_topic.setdefault(name, []).append((o.log_time - o.publish_time) / 1e6)
    except (OSError, ValueError) as exc:
        return {"error": str(exc)}
    out = {}
    for name, v in sorted(by_topic.items()):
        v.sort()
        out[name] = {"median": round(statistics.median(v), 3), "p95": round(v[int(0.95 * (len(v) - 1))], 3),
                     "max": round(v[-1], 3), "min": round(v[0], 3), "count": len(v)}
    return out


def summary_part(record, names: list[str], remote: list[str], disc: Discovery, out: Path) -> dict:
    """summary.json keys of a (possibly) multi-host run: which nodes ran where, the outages, and
    the recorder's view of each topic's delay (only if the recorder ran on this host)."""
    part = {"hosts": {"local_nodes": [n for n in names if n not in remote], "remote_nodes": list(remote),
                      "discovery": str(disc), "hostname": socket.gethostname()},
            "outages": outages(record)}
    if "audit_recorder" in names and "audit_recorder" not in remote and (out / "bag").is_dir():
        part["link_delay_ms"] = delays = link_delays(out / "bag")
        part["remote_clock_ahead_s"] = remote_clock_ahead(delays, remote)
    return part


PUBLISHER = {"measurement": "perfusion_sim", "u_desired": "controller", "u_applied": "safety_filter",
             "safety_filter/status": "safety_filter", "margin_adaptor/status": "margin_adaptor"}


def remote_clock_ahead(delays: dict, remote) -> float | None:
    """How far the remote host's wall clock is ahead of this one's, in s (± the latency difference,
    ms): the delay of topics published remotely minus that of local ones, negated. None on one host."""
    rem = [d["median"] for t, d in delays.items() if t in PUBLISHER and PUBLISHER[t] in remote]
    loc = [d["median"] for t, d in delays.items() if t in PUBLISHER and PUBLISHER[t] not in remote]
    if not rem or not loc or "error" in delays:
        return None
    return round(-(statistics.median(rem) - statistics.median(loc)) / 1e3, 3) + 0.0   # no -0.0


def outage_warnings(summary: dict) -> list[str]:
    return [f"outage: samples {o['start_sample']}-{o['end_sample']} ({o['samples']} sample(s), "
            f"{o['seconds']} s) without the filter's answer: {o['plant_fallbacks']} plant fallback(s), "
            f"{o['filter_statuses_missing']} filter status(es) missing"
            for o in summary.get("outages", [])]
