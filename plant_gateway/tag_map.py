"""The OPC UA tag map: which plant variable feeds which measurement entry, and how to reach it.

Plain Python (no asyncua, no rclpy), so a tag map is checked before anything connects. Every error
names the file and the field, because an automation engineer edits this file, not our code. A
value the graph receives is `raw * scale + offset` in the graph's unit (glyco_ros/measurement_msg.py);
`range` is checked on that value. NodeIds without `ns=`/`nsu=` are resolved in `namespace_uri`.
"""
from __future__ import annotations

import math
import re
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from glyco_ros.measurement_names import NAMES

# `sample` is the trigger's value; `input_source` (where the input of k-1 came from) is the gateway's
# own record of what it wrote, unless the DCS reports one (then a hold or local input it names wins)
GATEWAY_ENTRIES = ("sample",)
OPTIONAL_ENTRIES = ("input_source",)
REQUIRED_ENTRIES = tuple(n for n in NAMES if n not in GATEWAY_ENTRIES + OPTIONAL_ENTRIES)
POLICIES = ("Basic256Sha256", "Aes256Sha256RsaPss", "Aes128Sha256RsaOaep", "None")
MODES = ("SignAndEncrypt", "Sign", "None")
_NODE_ID = re.compile(r"^((ns=\d+|nsu=[^;]+);)?(s=.+|i=\d+|g=[0-9a-fA-F-]{36}|b=.+)$")
_SHA256 = re.compile(r"^([0-9a-fA-F]{2}:?){31}[0-9a-fA-F]{2}$")


class TagMapError(ValueError):
    """A tag map that cannot be used; the message names the file and the field."""


@dataclass(frozen=True)
class Tag:
    """One measurement entry <- one plant variable."""

    entry: str
    node: str
    unit: str
    scale: float = 1.0
    offset: float = 0.0
    low: float = -math.inf
    high: float = math.inf
    max_age_s: float = 30.0

    def convert(self, raw: float) -> float:
        return raw * self.scale + self.offset


@dataclass(frozen=True)
class Security:
    policy: str = "Basic256Sha256"
    mode: str = "SignAndEncrypt"
    certificate: str = ""           # the gateway's own certificate (DER or PEM)
    private_key: str = ""           # its key (PEM); never logged
    server_certificate_sha256: str = ""   # the pin ...
    trust_dir: str = ""             # ... or a folder of trusted server certificates

    @property
    def insecure(self) -> bool:
        return self.policy == "None"


@dataclass(frozen=True)
class TagMap:
    path: str
    endpoint: str
    namespace_uri: str
    security: Security
    trigger: str                    # the sample counter the DCS writes last for each sample
    setpoint: str
    setpoint_sample: str
    heartbeat: str
    tags: tuple = ()
    future_tolerance_s: float = 2.0
    extra: dict = field(default_factory=dict)

    def tag(self, entry: str) -> Tag:
        return next(t for t in self.tags if t.entry == entry)


def _need(d: dict, key: str, where: str, kind=str):
    if key not in d:
        raise TagMapError(f"{where}.{key}: missing")
    v = d[key]
    if kind is float:
        if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
            raise TagMapError(f"{where}.{key}: must be a finite number, got {v!r}")
        return float(v)
    if not isinstance(v, kind) or (kind is str and not v.strip()):
        raise TagMapError(f"{where}.{key}: must be a non-empty {kind.__name__}, got {v!r}")
    return v


def _node_id(d: dict, key: str, where: str) -> str:
    v = _need(d, key, where)
    if not _NODE_ID.match(v):
        raise TagMapError(f"{where}.{key}: not an OPC UA NodeId (e.g. 'ns=2;s=Bioreactor.q_glc' or "
                          f"'s=Bioreactor.q_glc'), got {v!r}")
    return v


def _tag(entry: str, d, where: str, defaults: dict) -> Tag:
    if not isinstance(d, dict):
        raise TagMapError(f"{where}: must be a mapping with node, unit, ..., got {d!r}")
    unknown = set(d) - {"node", "unit", "scale", "offset", "range", "max_age_s"}
    if unknown:
        raise TagMapError(f"{where}: unknown field(s) {sorted(unknown)}")
    d = {**defaults, **d}
    low, high = -math.inf, math.inf
    if "range" in d:
        r = d["range"]
        if not (isinstance(r, list) and len(r) == 2 and all(
                isinstance(v, (int, float)) and not isinstance(v, bool) and not math.isnan(v) for v in r)
                and r[0] < r[1]):
            raise TagMapError(f"{where}.range: must be [low, high] with low < high, got {r!r}")
        low, high = float(r[0]), float(r[1])
    scale = _need(d, "scale", where, float) if "scale" in d else 1.0
    if scale == 0.0:
        raise TagMapError(f"{where}.scale: must not be 0")
    age = _need(d, "max_age_s", where, float)
    if age <= 0:
        raise TagMapError(f"{where}.max_age_s: must be > 0, got {age!r}")
    return Tag(entry, _node_id(d, "node", where), _need(d, "unit", where), scale,
               _need(d, "offset", where, float) if "offset" in d else 0.0, low, high, age)


def _security(d, where: str, base: Path) -> Security:
    if not isinstance(d, dict):
        raise TagMapError(f"{where}: must be a mapping, got {d!r}")
    unknown = set(d) - {"policy", "mode", "certificate", "private_key", "server_certificate_sha256",
                        "trust_dir"}
    if unknown:
        raise TagMapError(f"{where}: unknown field(s) {sorted(unknown)}")
    policy, mode = d.get("policy", "Basic256Sha256"), d.get("mode", "SignAndEncrypt")
    if policy not in POLICIES:
        raise TagMapError(f"{where}.policy: must be one of {', '.join(POLICIES)}, got {policy!r}")
    if mode not in MODES:
        raise TagMapError(f"{where}.mode: must be one of {', '.join(MODES)}, got {mode!r}")
    if (policy == "None") != (mode == "None"):
        raise TagMapError(f"{where}.mode: policy {policy} needs mode "
                          f"{'None' if policy == 'None' else 'Sign or SignAndEncrypt'}, got {mode!r}")
    rel = lambda v: str((base / v).resolve()) if v else ""  # noqa: E731  (relative to the file)
    pin = str(d.get("server_certificate_sha256", "") or "")
    if pin and not _SHA256.match(pin):
        raise TagMapError(f"{where}.server_certificate_sha256: must be 32 hex bytes (64 hex digits, "
                          f"':' optional), got {pin!r}")
    sec = Security(policy, mode, rel(d.get("certificate", "")), rel(d.get("private_key", "")),
                   pin.replace(":", "").lower(), rel(d.get("trust_dir", "")))
    if not sec.insecure:
        for key in ("certificate", "private_key"):
            if not getattr(sec, key):
                raise TagMapError(f"{where}.{key}: missing (policy {policy} authenticates the gateway "
                                  "by its certificate; `glyco-guard opcua cert` makes one)")
        if not sec.server_certificate_sha256 and not sec.trust_dir:
            raise TagMapError(f"{where}: give server_certificate_sha256 (the pin) or trust_dir (a "
                              "folder of trusted server certificates): an unchecked server is refused")
    return sec


def parse(doc, path: str = "<tag map>") -> TagMap:
    """A TagMap from a loaded YAML document; TagMapError names `path` and the field."""
    where = str(path)
    if not isinstance(doc, dict):
        raise TagMapError(f"{where}: must be a mapping (endpoint, security, measurement, ...)")
    unknown = set(doc) - {"endpoint", "namespace_uri", "security", "trigger", "setpoint",
                          "setpoint_sample", "heartbeat", "measurement", "defaults", "future_tolerance_s"}
    if unknown:
        raise TagMapError(f"{where}: unknown field(s) {sorted(unknown)}")
    endpoint = doc.get("endpoint")
    if not isinstance(endpoint, str) or not endpoint.startswith("opc.tcp://"):
        raise TagMapError(f"{where}: endpoint: must be an opc.tcp:// address, got {endpoint!r}")
    return _parse_body(doc, where, endpoint, Path(path).parent if path != "<tag map>" else Path("."))


def _parse_body(doc: dict, where: str, endpoint: str, base: Path) -> TagMap:
    try:
        defaults = doc.get("defaults", {}) or {}
        if not isinstance(defaults, dict) or set(defaults) - {"max_age_s", "unit"}:
            raise TagMapError(f"defaults: only max_age_s may be given, got {defaults!r}")
        defaults = {"max_age_s": 30.0, **defaults}
        meas = doc.get("measurement")
        if not isinstance(meas, dict):
            raise TagMapError("measurement: missing (a mapping entry -> {node, unit, ...})")
        unknown = sorted(set(meas) - set(REQUIRED_ENTRIES) - set(OPTIONAL_ENTRIES))
        if unknown:
            raise TagMapError(f"measurement: unknown entr{'y' if len(unknown) == 1 else 'ies'} {unknown} "
                              "(sample is the trigger's value)")
        missing = [n for n in REQUIRED_ENTRIES if n not in meas]
        if missing:
            raise TagMapError(f"measurement: missing entries {missing[:4]}"
                              f"{'...' if len(missing) > 4 else ''} (the filter needs every one)")
        tags = tuple(_tag(n, meas[n], f"measurement.{n}", defaults)
                     for n in REQUIRED_ENTRIES + OPTIONAL_ENTRIES if n in meas)
        tol = _need(doc, "future_tolerance_s", "", float) if "future_tolerance_s" in doc else 2.0
        if tol < 0:
            raise TagMapError(f"future_tolerance_s: must be >= 0, got {tol!r}")
        ns = doc.get("namespace_uri", "")
        if not isinstance(ns, str):
            raise TagMapError(f"namespace_uri: must be a string, got {ns!r}")
        return TagMap(where, endpoint, ns, _security(doc.get("security", {}), "security", base),
                      _node_id(doc, "trigger", ""), _node_id(doc, "setpoint", ""),
                      _node_id(doc, "setpoint_sample", ""), _node_id(doc, "heartbeat", ""), tags, tol)
    except TagMapError as exc:
        raise TagMapError(f"{where}: {str(exc).lstrip('.')}") from None


def load(path) -> TagMap:
    """Read and check a tag map file (relative certificate paths are relative to it)."""
    p = Path(path)
    try:
        doc = yaml.safe_load(p.read_text())
    except OSError as exc:
        raise TagMapError(f"{p}: cannot read: {exc.strerror}") from None
    except yaml.YAMLError as exc:
        raise TagMapError(f"{p}: not YAML: {exc}") from None
    return parse(doc, str(p))
