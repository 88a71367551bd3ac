"""Data as strict JSON takes it: non-finite floats as None, bytes as base64 (no heavy imports: `dnctl` prints
wire data with it, model reports write their figures with it)."""
from __future__ import annotations

import base64
import math


def as_json(value):
    """``value`` as JSON-able data: non-finite floats as None (strict JSON has no NaN; json.dumps would write a
    bare NaN), bytes as base64 strings (wire images), maps and lists converted throughout (tuples as lists)."""
    if isinstance(value, dict):
        return {k: as_json(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [as_json(v) for v in value]
    if isinstance(value, (bytes, bytearray)):
        return base64.b64encode(bytes(value)).decode()
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value
