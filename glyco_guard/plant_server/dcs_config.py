"""The virtual DCS's settings: `plant_server: ros__parameters:` in a YAML file (config/plant_server.yaml
is the default), checked field by field so a typo fails the start naming file and field.

`faults` schedules what a real plant link does to a supervisory layer, by sample window
[at_sample, at_sample + samples): `status` (the values carry a Bad or Uncertain StatusCode),
`stale_timestamp` (SourceTimestamp `age_s` in the past), `deny_writes` (setpoint writes refused
with BadUserAccessDenied), `setpoint_range` (the accepted range narrowed: writes outside get
BadOutOfRange), `server_restart` (the OPC UA endpoint goes away for `down_s` wall seconds while the
plant runs on).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

import yaml

from glyco_guard.params.config import CONFIG_DIR, ConfigFileError

DEFAULT_FILE = CONFIG_DIR / "plant_server.yaml"
NODE = "plant_server"
FAULT_KINDS = ("status", "stale_timestamp", "deny_writes", "setpoint_range", "server_restart")
# per kind: its own fields and their defaults (beyond kind, at_sample, samples)
FAULT_FIELDS = {
    "status": {"code": "BadSensorFailure", "node": "*"},
    "stale_timestamp": {"age_s": 3600.0, "node": "*"},
    "deny_writes": {},
    "setpoint_range": {"min": 0.0, "max": 1.0},
    "server_restart": {"down_s": 5.0},
}


@dataclass(frozen=True)
class Fault:
    kind: str
    at_sample: int
    samples: int = 1
    options: dict = field(default_factory=dict)

    def active(self, k: int) -> bool:
        return self.at_sample <= k < self.at_sample + self.samples


@dataclass(frozen=True)
class DcsConfig:
    heartbeat_timeout_s: float = 10.0
    remote_after_good_writes: int = 3
    local_law: str = "p"                 # "p": controller_node's P law; "safe": local_safe_input
    local_safe_input: float = 1.0
    setpoint_min: float = 0.0
    setpoint_max: float = 1.0
    start_timeout_s: float = 4.0         # step anyway this long after sample 0 without a write
    poll_s: float = 0.05                 # heartbeat check period
    faults: tuple = ()

    def fault(self, kind: str, k: int) -> Fault | None:
        return next((f for f in self.faults if f.kind == kind and f.active(k)), None)


def _number(where: str, v, lo: float, hi: float, integer: bool = False):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and not isinstance(v, int)):
        raise ConfigFileError(f"{where}: must be {'an integer' if integer else 'a number'}, got {v!r}")
    if not math.isfinite(v) or not lo <= v <= hi:
        raise ConfigFileError(f"{where}: must be in [{lo:g}, {hi:g}], got {v!r}")
    return int(v) if integer else float(v)


def _fault(where: str, d) -> Fault:
    if not isinstance(d, dict):
        raise ConfigFileError(f"{where}: must be a mapping with kind and at_sample")
    kind = d.get("kind")
    if kind not in FAULT_KINDS:
        raise ConfigFileError(f"{where}.kind: one of {', '.join(FAULT_KINDS)}, got {kind!r}")
    own = FAULT_FIELDS[kind]
    unknown = set(d) - {"kind", "at_sample", "samples"} - set(own)
    if unknown:
        raise ConfigFileError(f"{where}: unknown field(s) {sorted(unknown)} for kind {kind}")
    at = _number(f"{where}.at_sample", d.get("at_sample"), 0, 10**9, integer=True)
    n = _number(f"{where}.samples", d.get("samples", 1), 1, 10**9, integer=True)
    opts = dict(own)
    for key, default in own.items():
        value = d.get(key, default)
        if isinstance(default, str):
            if not isinstance(value, str) or not value:
                raise ConfigFileError(f"{where}.{key}: must be a non-empty string, got {value!r}")
        else:
            value = _number(f"{where}.{key}", value, 0.0, 1e6)
        opts[key] = value
    if kind == "status":
        from asyncua import ua
        code = getattr(ua.StatusCodes, opts["code"], None)
        if code is None or ua.StatusCode(code).is_good():
            raise ConfigFileError(f"{where}.code: an OPC UA Bad or Uncertain status name "
                                  f"(e.g. BadSensorFailure, UncertainLastUsableValue), got {opts['code']!r}")
    if kind == "setpoint_range" and not 0 <= opts["min"] <= opts["max"] <= 1:
        raise ConfigFileError(f"{where}: need 0 <= min <= max <= 1, got {opts['min']}, {opts['max']}")
    return Fault(kind, at, n, opts)


def dcs_config_from_params(params: dict, where: str) -> DcsConfig:
    """A DcsConfig from a ros__parameters mapping; `where` names file and node in errors."""
    known = set(DcsConfig.__dataclass_fields__)
    unknown = set(params) - known
    if unknown:
        raise ConfigFileError(f"{where}: unknown field(s) {sorted(unknown)}; known: {sorted(known)}")
    kw: dict = {}
    ranges = {"heartbeat_timeout_s": (0.01, 3600.0), "local_safe_input": (0.0, 1.0),
              "setpoint_min": (0.0, 1.0), "setpoint_max": (0.0, 1.0),
              "start_timeout_s": (0.0, 3600.0), "poll_s": (0.001, 10.0)}
    for key, (lo, hi) in ranges.items():
        if key in params:
            kw[key] = _number(f"{where}.{key}", params[key], lo, hi)
    if "remote_after_good_writes" in params:
        kw["remote_after_good_writes"] = _number(f"{where}.remote_after_good_writes",
                                                 params["remote_after_good_writes"], 1, 10**6, True)
    if "local_law" in params:
        if params["local_law"] not in ("p", "safe"):
            raise ConfigFileError(f"{where}.local_law: 'p' (the P law) or 'safe' "
                                  f"(local_safe_input), got {params['local_law']!r}")
        kw["local_law"] = params["local_law"]
    faults = params.get("faults") or []
    if not isinstance(faults, list):
        raise ConfigFileError(f"{where}.faults: must be a list")
    kw["faults"] = tuple(_fault(f"{where}.faults[{i}]", d) for i, d in enumerate(faults))
    cfg = DcsConfig(**kw)
    if cfg.setpoint_min > cfg.setpoint_max:
        raise ConfigFileError(f"{where}: setpoint_min {cfg.setpoint_min} > setpoint_max {cfg.setpoint_max}")
    return cfg


def load_dcs_config(*paths: Path | str) -> DcsConfig:
    """The DCS settings: the default file, then each of `paths` over it (key by key)."""
    merged: dict = {}
    where = ""
    for path in (DEFAULT_FILE, *paths):
        path = Path(path)
        try:
            doc = yaml.safe_load(path.read_text())
        except OSError as exc:
            raise ConfigFileError(f"{path}: cannot read ({exc.strerror})") from None
        except yaml.YAMLError as exc:
            raise ConfigFileError(f"{path}: not valid YAML: {exc}") from None
        block = doc.get(NODE) if isinstance(doc, dict) else None
        if not isinstance(block, dict) or not isinstance(block.get("ros__parameters"), dict):
            raise ConfigFileError(f"{path}: expected '{NODE}: ros__parameters:' with a mapping")
        extra = set(doc) - {NODE}
        if extra:
            raise ConfigFileError(f"{path}: unknown node(s) {sorted(extra)} (only {NODE})")
        merged.update(block["ros__parameters"])
        where = f"{path}: {NODE}"
        dcs_config_from_params(merged, where)        # each file's result checked, naming it
    return dcs_config_from_params(merged, where)
