"""A virtual DCS (`glyco-guard plant-server`) in its own process on a free port, certificates made
by `glyco-guard opcua cert`, and a real asyncua client: the parts the DCS and plant-link tests share."""
from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import yaml

REPO = Path(__file__).resolve().parents[2]
NS_URI = "urn:glyco_guard:virtual_dcs"
DCS_URI = "urn:glyco_guard:test:dcs"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def make_cert(out: Path, name: str, uri: str) -> tuple[Path, Path]:
    r = subprocess.run([sys.executable, "-m", "glyco_guard.cli", "opcua", "cert", "--out", str(out),
                        "--name", name, "--uri", uri], capture_output=True, text=True, cwd=REPO)
    assert r.returncode == 0, r.stderr
    return out / f"{name}_cert.der", out / f"{name}_key.pem"


@dataclass
class Pki:
    """The DCS's certificate, a trusted client's and an untrusted one's."""

    root: Path

    def __post_init__(self):
        self.trust = self.root / "trusted"
        self.trust.mkdir(parents=True, exist_ok=True)
        self.dcs = make_cert(self.root, "dcs", DCS_URI)
        self.client = make_cert(self.root, "gateway", "urn:glyco_guard:test:gateway")
        self.stranger = make_cert(self.root, "stranger", "urn:glyco_guard:test:stranger")
        (self.trust / "gateway_cert.der").write_bytes(self.client[0].read_bytes())


class DcsProcess:
    """`glyco-guard plant-server` with the given DCS settings; stop() by SIGINT, then SIGKILL."""

    def __init__(self, tmp: Path, pki: Pki, settings: dict | None = None, *, time_scale: float = 0.002,
                 samples: int = 0, extra: list[str] | None = None, port: int | None = None,
                 secure: bool = True, wrap: list[str] | None = None):
        self.port = port or free_port()
        self.endpoint = f"opc.tcp://127.0.0.1:{self.port}/glyco_guard/"
        self.log = tmp / f"dcs_{self.port}.jsonl"
        self.out = tmp / f"dcs_{self.port}.out"
        cfg = tmp / f"dcs_{self.port}.yaml"
        cfg.write_text(yaml.safe_dump({"plant_server": {"ros__parameters": settings or {}}}))
        argv = [sys.executable, "-m", "glyco_guard.cli", "plant-server", "--endpoint", self.endpoint,
                "--time-scale", str(time_scale), "--log", str(self.log), "--server-config", str(cfg)]
        if samples:
            argv += ["--samples", str(samples)]
        if secure:
            argv += ["--cert", str(pki.dcs[0]), "--key", str(pki.dcs[1]), "--trust-dir", str(pki.trust)]
        argv += extra or []
        self.argv = (wrap or []) + argv
        self.proc = subprocess.Popen(self.argv, stdout=open(self.out, "wb"), stderr=subprocess.STDOUT,
                                     cwd=REPO, env=dict(os.environ, PYTHONUNBUFFERED="1"),
                                     start_new_session=True)

    def wait_listening(self, timeout: float = 90.0) -> None:
        end = time.monotonic() + timeout
        while time.monotonic() < end:
            if b"listening on" in self.out.read_bytes():
                return
            if self.proc.poll() is not None:
                raise AssertionError(f"plant-server exited {self.proc.returncode}: {self.text()}")
            time.sleep(0.1)
        raise AssertionError(f"plant-server not listening after {timeout} s: {self.text()}")

    def text(self) -> str:
        return self.out.read_text(errors="replace")

    def events(self, kind: str | None = None) -> list[dict]:
        from glyco_guard.plant_server.dcs_log import read_log
        ev = read_log(self.log) if self.log.exists() else []
        return [e for e in ev if kind is None or e["event"] == kind]

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(5)
        return self.proc.returncode


async def connect(endpoint: str, cert_key: tuple[Path, Path] | None, uri: str = "urn:glyco_guard:test:gateway",
                  server_cert: Path | None = None):
    """A connected asyncua Client: SignAndEncrypt Basic256Sha256 with `cert_key`, or None security."""
    from asyncua import Client, ua
    from asyncua.crypto.security_policies import SecurityPolicyBasic256Sha256
    client = Client(endpoint, timeout=10)
    client.application_uri = uri
    if cert_key is not None:
        await client.set_security(SecurityPolicyBasic256Sha256, str(cert_key[0]), str(cert_key[1]),
                                  server_certificate=str(server_cert) if server_cert else None,
                                  mode=ua.MessageSecurityMode.SignAndEncrypt)
    await client.connect()
    return client


async def nodes(client):
    """{short name: Node} of the Bioreactor object."""
    from asyncua import ua
    idx = await client.get_namespace_index(NS_URI)
    names = ["sample", "q_glc", "p_g0", "u_applied", "u_setpoint", "setpoint_sample", "heartbeat",
             "mode", "mode_reason", "local_setpoint_samples"]
    return idx, {n: client.get_node(ua.NodeId(f"Bioreactor.{n}", idx)) for n in names}


async def write_setpoint(client, n: dict, u: float, sample: int, heartbeat: int):
    """One write request: setpoint_sample, u_setpoint and heartbeat, as the gateway writes them.
    Returns the three StatusCodes."""
    from asyncua import ua
    values = [(n["setpoint_sample"], ua.Variant(sample, ua.VariantType.UInt64)),
              (n["u_setpoint"], ua.Variant(u, ua.VariantType.Double)),
              (n["heartbeat"], ua.Variant(heartbeat, ua.VariantType.UInt32))]
    params = ua.WriteParameters()
    for node, variant in values:
        params.NodesToWrite.append(ua.WriteValue(NodeId=node.nodeid, AttributeId=ua.AttributeIds.Value,
                                                 Value=ua.DataValue(variant)))
    return await client.uaclient.write(params)
