"""Status records as strict JSON: the live view's `/glyco_guard/live/filter` and `.../adaptor` channels.

Foxglove's Plot panel does not plot strings, so every value of a DiagnosticStatus is parsed; the
result must still parse in a browser (JSON.parse rejects NaN/Infinity tokens, which json.dumps of the
parsed values let through), so each value is written as JSON text by hand. Plain Python, no ROS.
"""
from __future__ import annotations

import json
import math
import re

_FLOAT_START = frozenset("0123456789+-.")
_FLOAT_WORDS = frozenset(("nan", "inf", "infinity"))


def _number(v: str):
    """A status value as JSON: numbers, booleans, null and JSON lists/maps parsed, else the text.
    float() is tried only on what can be a number (a failed float() costs an exception)."""
    c = v[:1]
    if c in _FLOAT_START or c.isspace() or not c.isascii() or \
            v.lower().lstrip("+-") in _FLOAT_WORDS:
        try:
            return float(v)
        except ValueError:
            pass
    if v in ("True", "False", "None"):
        return {"True": True, "False": False, "None": None}[v]
    if v[:1] in ("[", "{"):
        try:
            return json.loads(v)
        except ValueError:
            pass
    return v


_JSON_NUMBER = re.compile(r"-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][+-]?[0-9]+)?")
_JSON_LITERALS = {"True": "true", "False": "false", "None": "null"}
_JSON_KEYS: dict[str, str] = {}     # key -> its JSON text (status keys repeat every sample)


def _no_constants(name: str):
    raise ValueError(f"{name} is not JSON")


_STRICT_JSON = json.JSONDecoder(parse_constant=_no_constants)   # made once: json.loads(**kw) makes one per call


def _json_value(v: str) -> str:
    """A status value as strict JSON text (what a browser's JSON.parse reads): the text itself
    where it already is a finite JSON number, list or map; true/false/null for Python's words;
    other numbers float() reads ('.5', '+3') as their repr; anything else, non-finite numbers
    included, as a JSON string (the text is kept, a plot skips it)."""
    if _JSON_NUMBER.fullmatch(v):
        if (len(v) < 20 and "e" not in v and "E" not in v) or math.isfinite(float(v)):
            return v
        return json.dumps(v)
    literal = _JSON_LITERALS.get(v)
    if literal is not None:
        return literal
    if v[:1] in ("[", "{"):
        try:
            _STRICT_JSON.decode(v)
            return v
        except ValueError:
            return json.dumps(v)
    x = _number(v)
    if isinstance(x, float) and math.isfinite(x):
        return repr(x)
    return json.dumps(v)


def status_json(message: str, pairs: list[tuple[str, str]]) -> bytes:
    """The JSON channel's message for one status record: every value as `_json_value` makes it,
    then "message"; always strict JSON (json.dumps of the parsed values let NaN through, which a
    browser's JSON.parse rejects)."""
    keys = _JSON_KEYS
    if len(keys) > 4096:              # a foreign publisher's ever-new keys: never unbounded
        keys.clear()
    texts = {k: _json_value(v) for k, v in pairs}
    texts.pop("message", None)        # the record's own message, last, wins over a value so named
    texts["message"] = json.dumps(message)
    parts = []
    for k, t in texts.items():
        kt = keys.get(k)
        if kt is None:
            kt = keys[k] = json.dumps(k)
        parts.append(kt + ":" + t)
    return ("{" + ",".join(parts) + "}").encode()
