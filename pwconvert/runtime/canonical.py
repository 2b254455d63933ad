"""RFC 8785 (JCS) canonical JSON: the text bundle.json's hashes are taken over, so any language can recompute them.

Python's json.dumps writes 500.0 and 1e-05 where JavaScript writes 500 and 0.00001; JCS fixes one text per value:
keys sorted by UTF-16 code units, no whitespace, strings escaped as JSON.stringify does, numbers as ECMAScript's
Number.prototype.toString writes the same double.
"""

from __future__ import annotations

import json
import math
from decimal import Decimal
from typing import Any

SAFE_INTEGER = 2**53
"""Integers beyond this are not exactly a double, so no JSON parser in JavaScript reads them back unchanged."""


def number_text(value: float | int) -> str:
    """ECMAScript's shortest round-trip text of a double: 500, 0.00001, 1e-7, 1.5e+300."""
    if isinstance(value, int):
        if abs(value) > SAFE_INTEGER:
            raise ValueError(f"integer {value} is beyond 2**53: a JSON reader in JavaScript would change it")
        value = float(value)
    if not math.isfinite(value):
        raise ValueError(f"{value} has no JSON form")
    if value == 0:
        return "0"
    sign, digits, exponent = Decimal(repr(abs(value))).normalize().as_tuple()
    text = "".join(map(str, digits))
    k, n = len(text), len(text) + int(exponent)  # the value is 0.<text> * 10**n
    if k <= n <= 21:
        body = text + "0" * (n - k)
    elif 0 < n <= 21:
        body = f"{text[:n]}.{text[n:]}"
    elif -6 < n <= 0:
        body = f"0.{'0' * -n}{text}"
    else:
        mantissa = text[0] + (f".{text[1:]}" if k > 1 else "")
        body = f"{mantissa}e{'+' if n - 1 >= 0 else '-'}{abs(n - 1)}"
    return ("-" if value < 0 else "") + body


def canonical(value: Any) -> str:
    """`value` (parsed JSON: dict, list, str, number, bool, None) as RFC 8785 text."""
    if value is None or isinstance(value, bool):
        return json.dumps(value)
    if isinstance(value, (int, float)):
        return number_text(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)
    if isinstance(value, (list, tuple)):
        return "[" + ",".join(canonical(v) for v in value) + "]"
    if isinstance(value, dict):
        keys = sorted(value, key=lambda key: key.encode("utf-16-be"))
        return "{" + ",".join(f"{canonical(key)}:{canonical(value[key])}" for key in keys) + "}"
    raise TypeError(f"{type(value).__name__} is not a JSON value")
