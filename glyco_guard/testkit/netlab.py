"""Two "hosts" on one machine: two network namespaces joined by a veth pair (test and bench only).

Why: a multi-host run must be tested with real DDS over a real link that can be cut, and CI has one
machine. Each namespace has its own interfaces, routes and UDP ports, so Fast DDS in one cannot reach
the other except over the veth (10.x addresses, private to the pair). Shared memory is the catch:
/dev/shm is shared between network namespaces, and Fast DDS would carry data over it between
participants it believes are on one host, bypassing the link. `host_argv()` therefore gives every
"host" its own mount namespace with a private /dev/shm (`unshare -m` + tmpfs), as on two machines.

    with veth_pair("gg123") as lab:
        Child(lab.a.argv([...]), ...)          # runs inside namespace a, own /dev/shm
        lab.link_down(); lab.link_up()

Root only (`ip netns`); `require_root()` says so in one line. Everything created is deleted in a
`finally`, also when the body raises; names carry the creator's pid so concurrent users never clash.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterator, Sequence

from glyco_ros.message_auth import write_key_file
from glyco_guard.proc.supervision import Child

REPO = Path(__file__).resolve().parents[2]

MULTICAST = "224.0.0.0/4"


class NetlabError(RuntimeError):
    """The namespaces cannot be set up (not root, no `ip`, a name taken)."""


def require_root() -> None:
    if os.geteuid() != 0:
        raise NetlabError("multi-host lab needs root (ip netns, veth): run as root, e.g. in CI")


def ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    """`ip ARGS` (argv, no shell); raises NetlabError with ip's own message."""
    r = subprocess.run(["ip", *args], capture_output=True, text=True)
    if check and r.returncode != 0:
        raise NetlabError(f"ip {' '.join(args)}: {r.stderr.strip()}")
    return r


@dataclass(frozen=True)
class Host:
    netns: str
    dev: str
    addr: str          # this end's address (no prefix)
    multicast: bool    # False: the network between the hosts drops multicast

    def argv(self, argv: Sequence[str]) -> list[str]:
        """Run `argv` in this namespace with a private /dev/shm (the pid is the final program's:
        `ip netns exec` and `unshare` exec, and the shell execs)."""
        inner = "mount -t tmpfs -o size=256m gg_shm /dev/shm && exec \"$@\""
        return ["ip", "netns", "exec", self.netns, "unshare", "--mount", "--propagation", "private",
                "sh", "-c", inner, "sh", *argv]

    def routes(self) -> None:
        """The multicast route (the namespace has no default route)."""
        ip("-n", self.netns, "route", "replace", MULTICAST, "dev", self.dev)

@dataclass(frozen=True)
class Lab:
    a: Host
    b: Host

    def link_down(self) -> None:
        """Cut the link (carrier down on both ends, as a pulled cable)."""
        ip("-n", self.a.netns, "link", "set", self.a.dev, "down")

    def link_up(self) -> None:
        """Restore the link; the kernel dropped the routes through it on `down`, so re-add them."""
        ip("-n", self.a.netns, "link", "set", self.a.dev, "up")
        self.a.routes()
        self.b.routes()


def _subnet(tag: int) -> str:
    return f"10.{200 + (tag >> 16) % 50}.{(tag >> 8) & 255}.{tag & 252}"


@contextmanager
def veth_pair(prefix: str | None = None, multicast: bool = True) -> Iterator[Lab]:
    """Namespaces `<prefix>a`/`<prefix>b` with `<prefix>va`/`<prefix>vb` and a /30 of 10.x: a veth
    pair, or with `multicast=False` each end's peer in a switch namespace `<prefix>s` whose bridge
    forwards no multicast (`mcast_flood off` on its ports, snooping off; ARP and unicast pass):
    a network that does not carry multicast. (A missing multicast route or the interface's
    MULTICAST flag off do not stop Fast DDS's SPDP multicast, measured; tc/iptables modules are
    not on every CI kernel.)"""
    require_root()
    tag = os.getpid()
    prefix = prefix or f"gg{tag}"
    if len(prefix) > 12:
        raise NetlabError(f"prefix {prefix!r}: at most 12 characters (interface names)")
    base = _subnet(tag).rsplit(".", 1)
    last = int(base[1])
    a = Host(prefix + "a", prefix + "va", f"{base[0]}.{last + 1}", multicast)
    b = Host(prefix + "b", prefix + "vb", f"{base[0]}.{last + 2}", multicast)
    switch = prefix + "s"
    created = []
    try:
        for ns in (a.netns, b.netns) + (() if multicast else (switch,)):
            ip("netns", "add", ns)
            created.append(ns)
        if multicast:
            ip("link", "add", a.dev, "type", "veth", "peer", "name", b.dev)
        else:
            br = prefix + "br"
            ip("-n", switch, "link", "add", br, "type", "bridge", "mcast_snooping", "0")
            for h, port in ((a, prefix + "pa"), (b, prefix + "pb")):
                ip("link", "add", h.dev, "type", "veth", "peer", "name", port)
                ip("link", "set", port, "netns", switch)
                ip("-n", switch, "link", "set", port, "master", br)
                ip("-n", switch, "link", "set", port, "type", "bridge_slave", "mcast_flood", "off")
                ip("-n", switch, "link", "set", port, "up")
            ip("-n", switch, "link", "set", br, "up")
        for h in (a, b):
            ip("link", "set", h.dev, "netns", h.netns)
            ip("-n", h.netns, "addr", "add", f"{h.addr}/30", "dev", h.dev)
            ip("-n", h.netns, "link", "set", "lo", "up")
            ip("-n", h.netns, "link", "set", h.dev, "up")
            h.routes()
        yield Lab(a, b)
    finally:
        for ns in created:          # deleting a namespace deletes the veth ends (and pairs) in it
            ip("netns", "del", ns, check=False)
        for dev in (a.dev, b.dev):  # only if one never moved into a namespace
            if ip("link", "show", dev, check=False).returncode == 0:
                ip("link", "del", dev, check=False)


def two_host_run(lab: Lab, out: Path, domain: int, common: Sequence[str], *,
                 discovery: str = "subnet", host_a_nodes: str = "perfusion_sim,controller,audit_recorder",
                 host_b_nodes: str = "safety_filter,margin_adaptor", run_extra: Sequence[str] = (),
                 during: Callable[[Child], None] | None = None, timeout: float = 600.0,
                 python: str = sys.executable, serve_env: dict | None = None,
                 serve_stop: int = signal.SIGINT, serve_extra: Sequence[str] = ()) -> dict:
    """`glyco-guard serve` in namespace b, `glyco-guard run` (the supervisor) in namespace a, with
    the same scenario arguments `common`; `discovery`: subnet, or peers (each names the other's
    address). `during(run)` runs while the run does (e.g. cuts the link). Both are always stopped
    (serve first with `serve_stop`, then SIGINT, SIGTERM, SIGKILL); `serve_env`: extra environment
    of host b (e.g. a clock offset), `serve_extra` its extra arguments. Returns exit codes, both summaries and the log paths."""
    disc_a = discovery if discovery != "peers" else f"peers:{lab.b.addr}"
    disc_b = discovery if discovery != "peers" else f"peers:{lab.a.addr}"
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        filter(None, [str(REPO), os.environ.get("PYTHONPATH")])))
    env.pop("ROS_DOMAIN_ID", None)
    out.mkdir(parents=True, exist_ok=True)
    cli = [python, "-m", "glyco_guard.cli"]
    key = out / "shared.key"          # the key both hosts' nodes share (copied by an operator)
    if not key.exists():
        write_key_file(key)
    common = [*common, "--key-file", str(key)]
    serve = Child(lab.b.argv(cli + ["serve", "--nodes", host_b_nodes, "--domain", str(domain),
                                    "--discovery", disc_b, "--out", str(out / "host_b"), *common,
                                    *serve_extra]),
                  env=dict(env, **(serve_env or {})), log_path=out / "serve.log", cwd=REPO)
    run = Child(lab.a.argv(cli + ["run", "--nodes", host_a_nodes, "--domain", str(domain),
                                  "--discovery", disc_a, "--out", str(out / "host_a"), *common,
                                  *run_extra]),
                env=env, log_path=out / "run.log", cwd=REPO)
    code = None
    try:
        if during is not None:
            during(run)
        try:
            code = run.wait(timeout)
        except subprocess.TimeoutExpired:
            code = None
    finally:
        run_res = run.stop(timeout=20)
        serve.send_signal(serve_stop)           # as systemd or Ctrl-C would; stop() escalates if needed
        try:
            serve.wait(30)
        except subprocess.TimeoutExpired:
            pass
        serve_res = serve.stop(timeout=20)

    def load(p: Path) -> dict:
        return json.loads(p.read_text()) if p.exists() else {}
    return {"run_code": code if code is not None else run_res.returncode, "timed_out": code is None,
            "serve_code": serve_res.returncode, "run": load(out / "host_a" / "summary.json"),
            "serve": load(out / "host_b" / "summary.json"), "run_log": out / "run.log",
            "serve_log": out / "serve.log", "serve_pids": load(out / "host_b" / "pids.json"),
            "run_pids": load(out / "host_a" / "pids.json")}


def netns_of(pid: int) -> str:
    """The named network namespace a process is in ('' if none of the named ones)."""
    r = ip("netns", "identify", str(pid), check=False)
    return r.stdout.strip()


def clock_offset_library(build_dir: Path) -> Path:
    """Compile glyco_guard/testkit/clock_offset.c (gcc) into build_dir; LD_PRELOAD it with
    GG_CLOCK_OFFSET_S=S to run a process's wall clock S seconds off (the machine's stays)."""
    src = Path(__file__).with_name("clock_offset.c")
    lib = Path(build_dir) / "libgg_clock_offset.so"
    r = subprocess.run(["gcc", "-shared", "-fPIC", "-O2", "-o", str(lib), str(src), "-ldl"],
                       capture_output=True, text=True)
    if r.returncode != 0:
        raise NetlabError(f"cannot build {src.name} (gcc): {r.stderr.strip()[:300]}")
    return lib
