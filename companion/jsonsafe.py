"""Strict JSON of the project's records: NaN and infinity as null, numpy values as Python, bytes
as hex, paths as text. One sanitiser for the flight log, the ground's record and report, and the
simulators' outputs (JSON has no NaN, and Foxglove and `json.loads` refuse one)."""

from __future__ import annotations

import json
import math
import os
from collections.abc import Mapping
from typing import Any


def json_safe(value: Any) -> Any:
    """`value` with every non-finite float turned to None, mappings to dicts with text keys,
    tuples to lists, numpy scalars and arrays to Python (through `.tolist()`, without importing
    numpy), bytes to hex and paths to text; anything else as it is."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, bytes | bytearray):
        return value.hex()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    if hasattr(value, "tolist"):  # numpy arrays and scalars
        return json_safe(value.tolist())
    return value


def _default(value: Any) -> Any:
    if hasattr(value, "tolist"):
        return value.tolist()
    if isinstance(value, bytes | bytearray):
        return value.hex()
    if isinstance(value, os.PathLike):
        return os.fspath(value)
    raise TypeError(f"cannot write a {type(value).__name__} as JSON")


#: one encoder for every record (json.dumps with options builds a new one per call)
_COMPACT = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_default).encode


def dumps_compact(record: Any) -> str:
    """Compact strict JSON of `record`: the fast encoder first, `json_safe` only when a NaN or
    an infinity is in it (records are written thousands of times a second)."""
    try:
        return _COMPACT(record)
    except ValueError:
        return json.dumps(json_safe(record), separators=(",", ":"), allow_nan=False)
