"""The OPC UA client of the gateway (asyncua, no rclpy): connect securely, follow samples, write setpoints.

asyncua runs its own asyncio loop in a thread of its own; the node talks to it through three
thread-safe calls (`start`, `write`, `stop`) and receives `on_sample`/`on_event` callbacks on that
thread (the node queues them for its executor). Why this shape: a ROS callback never waits on the
network, and the network never waits on a ROS callback.

- Security: the server's certificate, as offered in its endpoint, is checked against the pin
  (SHA-256 of the DER) or a trust-list folder *before* the session is opened; a mismatch, or a
  server refusing our certificate, fails the start (`PlantLinkRefused`), never retried.
- A sample: the DCS writes `sample` last for each new sample; a subscription on it triggers one Read
  of every tagged value (with status and SourceTimestamp, judged by plant_gateway/quality.py).
- A setpoint: `u_setpoint`, `setpoint_sample` and the incremented `heartbeat` in ONE Write request;
  a write the server refuses is reported with its status name, and never retried (the next sample's
  answer is the next write).
- A lost link (server restart, cable): reconnect with exponential backoff; the outage is reported.
"""
from __future__ import annotations

import asyncio
import concurrent.futures
import hashlib
import logging
import threading
import time
from pathlib import Path

from asyncua import Client, ua
from asyncua.crypto import security_policies
from cryptography import x509
from cryptography.hazmat.primitives.serialization import Encoding

from plant_gateway.quality import Reading
from plant_gateway.tag_map import TagMap

POLICY_CLASSES = {"Basic256Sha256": security_policies.SecurityPolicyBasic256Sha256,
                  "Aes256Sha256RsaPss": security_policies.SecurityPolicyAes256Sha256RsaPss,
                  "Aes128Sha256RsaOaep": security_policies.SecurityPolicyAes128Sha256RsaOaep}
BACKOFF_S = (0.5, 1.0, 2.0, 4.0, 8.0)
HEALTH_PERIOD_S = 0.5       # the link is probed this often (a read of the server's state)
SERVER_STATE = ua.NodeId(2259, 0)      # Server_ServerStatus_State
_SECURITY_FAILURES = ("BadSecurityChecksFailed", "BadCertificate", "BadSecurityPolicyRejected",
                      "BadIdentityTokenRejected", "BadUserAccessDenied", "BadCertificateUntrusted")


class PlantLinkRefused(RuntimeError):
    """The link cannot be made safely (wrong or untrusted certificate, bad tag map); not retried."""


def fingerprint(der: bytes) -> str:
    return hashlib.sha256(der).hexdigest()


def _trust_list(folder: str) -> dict:
    """{sha256: file name} of the certificates (DER or PEM) in a trust-list folder."""
    out = {}
    p = Path(folder)
    if not p.is_dir():
        raise PlantLinkRefused(f"security.trust_dir: {folder} is not a folder")
    for f in sorted(p.iterdir()):
        if f.suffix.lower() not in (".der", ".pem", ".crt", ".cer"):
            continue
        data = f.read_bytes()
        try:
            cert = x509.load_pem_x509_certificate(data) if b"-----BEGIN" in data else \
                x509.load_der_x509_certificate(data)
        except ValueError:
            continue
        out[fingerprint(cert.public_bytes(Encoding.DER))] = f.name
    return out


def check_server_certificate(tags: TagMap, der: bytes) -> str:
    """The server certificate's fingerprint if it is the pinned or a trusted one; else refuse."""
    fp = fingerprint(der)
    sec = tags.security
    if sec.server_certificate_sha256:
        if fp != sec.server_certificate_sha256:
            raise PlantLinkRefused(f"{tags.endpoint}: server certificate SHA-256 {fp} is not the pinned "
                                   f"{sec.server_certificate_sha256} ({tags.path}: "
                                   "security.server_certificate_sha256)")
        return fp
    trusted = _trust_list(sec.trust_dir)
    if fp not in trusted:
        raise PlantLinkRefused(f"{tags.endpoint}: server certificate SHA-256 {fp} is not in the trust "
                               f"list {sec.trust_dir} ({len(trusted)} certificate(s); {tags.path}: "
                               "security.trust_dir)")
    return fp


def _application_uri(cert_path: str) -> str:
    """The client's application URI must be the one in its certificate (asyncua checks it)."""
    data = Path(cert_path).read_bytes()
    cert = x509.load_pem_x509_certificate(data) if b"-----BEGIN" in data else x509.load_der_x509_certificate(data)
    try:
        san = cert.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
        uris = san.get_values_for_type(x509.UniformResourceIdentifier)
    except x509.ExtensionNotFound:
        uris = []
    if not uris:
        raise PlantLinkRefused(f"security.certificate: {cert_path} has no application URI in its "
                               "SubjectAltName (`glyco-guard opcua cert` writes one)")
    return uris[0]


def to_reading(dv: ua.DataValue | None) -> Reading | None:
    if dv is None:
        return None
    st = dv.StatusCode if dv.StatusCode is not None else ua.StatusCode()
    var = dv.Value
    return Reading(var.Value if var is not None else None,
                   var.VariantType.name if var is not None else "Null",
                   st.is_good(), st.name, dv.SourceTimestamp)


class PlantLink:
    """One OPC UA session to the DCS, kept up. `on_sample(k, readings, t_monotonic)` per new sample;
    `on_event(kind, text)` for link and write events (kinds: connected, lost, write_ok,
    write_refused, write_failed, read_failed)."""

    def __init__(self, tags: TagMap, on_sample, on_event, read_only: bool = False,
                 connect_timeout_s: float = 20.0, log: logging.Logger | None = None):
        self.tags, self.on_sample, self.on_event = tags, on_sample, on_event
        self.read_only, self.connect_timeout_s = read_only, connect_timeout_s
        self.log = log or logging.getLogger("plant_gateway")
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="opcua", daemon=True)
        self.client: Client | None = None
        self.nodes: dict = {}
        self.heartbeat = 0
        self.last_sample = -1
        self.connected = threading.Event()
        self.security_mode = ""
        self.server_fingerprint = ""
        self.counts = {"connects": 0, "link_losses": 0, "writes": 0, "writes_refused": 0,
                       "writes_failed": 0, "reads_failed": 0}
        self._stopping = False
        self._task = None

    # ------------------------------------------------------------------ thread-safe API
    def start(self) -> None:
        """Connect (blocking, up to connect_timeout_s) and keep the link up afterwards."""
        self.thread.start()
        first = asyncio.run_coroutine_threadsafe(self._connect_first(), self.loop)
        try:
            first.result(timeout=self.connect_timeout_s + 10.0)
        except concurrent.futures.TimeoutError:
            first.cancel()
            raise PlantLinkRefused(f"{self.tags.endpoint}: no session within "
                                   f"{self.connect_timeout_s + 10.0:g} s") from None
        self._task = asyncio.run_coroutine_threadsafe(self._keep_up(), self.loop)

    def write(self, k: int, u: float) -> None:
        """Write the setpoint for sample k (non-blocking; the outcome comes as an event)."""
        if self.read_only:
            self.on_event("write_skipped", f"read-only: sample {k} u={u!r} not written")
            return
        asyncio.run_coroutine_threadsafe(self._write(k, u), self.loop)

    def stop(self) -> None:
        self._stopping = True
        if self._task is not None:
            self._task.cancel()
        if self.thread.is_alive():
            try:
                asyncio.run_coroutine_threadsafe(self._disconnect(), self.loop).result(timeout=5.0)
            except Exception:   # noqa: BLE001  (a dead link: nothing to close)
                pass
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(timeout=5.0)

    # ------------------------------------------------------------------ connection
    async def _connect_first(self) -> None:
        deadline = time.monotonic() + self.connect_timeout_s
        attempt = 0
        while True:
            try:
                await self._connect()
                return
            except PlantLinkRefused:
                raise
            except Exception as exc:  # noqa: BLE001  (network: retried until the deadline)
                if time.monotonic() > deadline:
                    raise PlantLinkRefused(f"{self.tags.endpoint}: no connection within "
                                           f"{self.connect_timeout_s:g} s: {_why(exc)}") from None
                await asyncio.sleep(BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)])
                attempt += 1

    async def _connect(self) -> None:
        t, sec = self.tags, self.tags.security
        client = Client(t.endpoint, timeout=4.0)
        if sec.insecure:
            self.security_mode = "None"
        else:
            client.application_uri = _application_uri(sec.certificate)
            der = await self._server_certificate(t.endpoint, sec.policy, sec.mode)
            self.server_fingerprint = check_server_certificate(t, der)
            await client.set_security(POLICY_CLASSES[sec.policy], sec.certificate, sec.private_key,
                                      server_certificate=der,
                                      mode=getattr(ua.MessageSecurityMode, sec.mode))
            self.security_mode = f"{sec.policy} {sec.mode}"
        try:
            await client.connect()
        except ua.UaStatusCodeError as exc:
            name = ua.StatusCode(exc.code).name
            if any(name.startswith(s) for s in _SECURITY_FAILURES):
                raise PlantLinkRefused(f"{t.endpoint}: the server refused the session ({name}): is "
                                       f"the gateway's certificate {sec.certificate} in its trust "
                                       "list?") from None
            raise
        except (ConnectionError, OSError, asyncio.TimeoutError):
            raise
        except Exception as exc:    # noqa: BLE001  (asyncua closes a refused channel abruptly)
            if not sec.insecure and "closed" not in str(exc).lower() and "refused" not in str(exc).lower():
                raise
            raise PlantLinkRefused(f"{t.endpoint}: the server closed the secure channel ({_why(exc)}): "
                                   f"is the gateway's certificate {sec.certificate} in its trust "
                                   "list?") from None
        try:
            await self._resolve(client)
            await self._subscribe(client)
        except Exception:
            await _quiet(client.disconnect())
            raise
        self.client = client
        self.counts["connects"] += 1
        self.connected.set()
        self.on_event("connected", f"{t.endpoint} ({self.security_mode})")

    async def _server_certificate(self, endpoint: str, policy: str, mode: str) -> bytes:
        """The certificate the server offers for our policy and mode (GetEndpoints, unsecured as
        the standard allows), so we can check it before trusting it with a session."""
        probe = Client(endpoint, timeout=4.0)
        endpoints = await probe.connect_and_get_server_endpoints()
        uri = POLICY_CLASSES[policy].URI
        mode_v = getattr(ua.MessageSecurityMode, mode)
        for ep in endpoints:
            if ep.SecurityPolicyUri == uri and ep.SecurityMode == mode_v:
                return bytes(ep.ServerCertificate)
        offered = sorted({f"{e.SecurityPolicyUri.rsplit('#', 1)[-1]} {e.SecurityMode.name}" for e in endpoints})
        raise PlantLinkRefused(f"{endpoint}: the server offers no {policy} {mode} endpoint "
                               f"(offered: {', '.join(offered)})")

    async def _resolve(self, client: Client) -> None:
        t = self.tags
        idx = await client.get_namespace_index(t.namespace_uri) if t.namespace_uri else None

        def node(text: str):
            if not text.startswith(("ns=", "nsu=")):
                if idx is None:
                    raise PlantLinkRefused(f"{t.path}: NodeId {text!r} has no ns= and the tag map "
                                           "gives no namespace_uri")
                text = f"ns={idx};{text}"
            return client.get_node(text)
        self.nodes = {tag.entry: node(tag.node) for tag in t.tags}
        self.trigger = node(t.trigger)
        self.writes = [node(t.setpoint), node(t.setpoint_sample), node(t.heartbeat)]
        # the heartbeat counts on from the server's value (a restarted gateway is no reset)
        dv = await client.read_attributes([self.trigger, self.writes[2]])
        for dv_, what in zip(dv, ("trigger", "heartbeat")):
            if not dv_.StatusCode.is_good():
                raise PlantLinkRefused(f"{t.path}: {what} node: {dv_.StatusCode.name}")
        self.heartbeat = int(dv[1].Value.Value or 0)

    async def _subscribe(self, client: Client) -> None:
        sub = await client.create_subscription(50, _TriggerHandler(self))
        await sub.subscribe_data_change(self.trigger, queuesize=4)

    async def _keep_up(self) -> None:
        """Probe the link; on a loss reconnect with backoff (forever, until stopped)."""
        while not self._stopping:
            await asyncio.sleep(HEALTH_PERIOD_S)
            try:
                await asyncio.wait_for(self.client.read_attributes([self.client.get_node(SERVER_STATE)]), 3.0)
                continue
            except Exception as exc:    # noqa: BLE001
                if self._stopping:
                    return
                self.connected.clear()
                self.counts["link_losses"] += 1
                self.on_event("lost", _why(exc))
            await _quiet(self.client.disconnect())
            attempt = 0
            while not self._stopping:
                await asyncio.sleep(BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)])
                attempt += 1
                try:
                    await self._connect()
                    break
                except PlantLinkRefused as exc:
                    self.on_event("refused", str(exc))    # e.g. a server now with another certificate
                except Exception:  # noqa: BLE001
                    continue

    async def _disconnect(self) -> None:
        if self.client is not None:
            await _quiet(self.client.disconnect())

    # ------------------------------------------------------------------ samples and setpoints
    def _on_trigger(self, k) -> None:
        if isinstance(k, bool) or not isinstance(k, int) or k <= self.last_sample:
            return
        self.last_sample = k
        asyncio.get_running_loop().create_task(self._read_sample(k, time.monotonic()))

    async def _read_sample(self, k: int, t0: float) -> None:
        entries = list(self.nodes)
        try:
            dvs = await self.client.read_attributes([self.nodes[e] for e in entries])
        except Exception as exc:  # noqa: BLE001  (the link: the health probe reconnects)
            self.counts["reads_failed"] += 1
            self.on_event("read_failed", f"sample {k}: {_why(exc)}")
            return
        self.on_sample(k, {e: to_reading(dv) for e, dv in zip(entries, dvs)}, t0)

    async def _write(self, k: int, u: float) -> None:
        if not self.connected.is_set():
            self.counts["writes_failed"] += 1
            self.on_event("write_failed", f"sample {k}: link down, u={u!r} not written")
            return
        hb = self.heartbeat = (self.heartbeat + 1) % 2**32     # taken before the await: writes overlap
        values = [ua.Variant(float(u), ua.VariantType.Double), ua.Variant(int(k), ua.VariantType.UInt64),
                  ua.Variant(hb, ua.VariantType.UInt32)]
        try:
            results = await self.client.write_values(self.writes, values, raise_on_partial_error=False)
        except Exception as exc:  # noqa: BLE001
            self.counts["writes_failed"] += 1
            self.on_event("write_failed", f"sample {k}: {_why(exc)}")
            return
        bad = [f"{n}: {r.name}" for n, r in zip(("u_setpoint", "setpoint_sample", "heartbeat"), results)
               if not r.is_good()]
        if bad:
            self.counts["writes_refused"] += 1
            self.on_event("write_refused", f"sample {k} u={u!r}: " + ", ".join(bad))
        else:
            self.counts["writes"] += 1
            self.on_event("write_ok", f"{k} {u!r}")


class _TriggerHandler:
    def __init__(self, link: PlantLink):
        self.link = link

    def datachange_notification(self, node, val, data) -> None:
        self.link._on_trigger(val)

    def status_change_notification(self, status) -> None:
        pass


def _why(exc: BaseException) -> str:
    if isinstance(exc, ua.UaStatusCodeError):
        return ua.StatusCode(exc.code).name
    return f"{type(exc).__name__}: {exc}" if str(exc) else type(exc).__name__


async def _quiet(coro) -> None:
    try:
        await asyncio.wait_for(coro, 3.0)
    except Exception:   # noqa: BLE001  (closing a dead link)
        pass
