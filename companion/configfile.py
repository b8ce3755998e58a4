"""The one TOML configuration module: load, report every error, merge overrides, dump.

Every configuration file of the project (a daemon's `CompanionConfig`, a `swarmlink sim`
scenario, a campaign file) goes through these functions, so they all read, complain and write
the same way:

- `read_toml(path, error)`: the file's tables, or `error` saying it cannot be read / is not TOML;
- `validate(model, data, ...)`: a pydantic model from those tables, or `error` listing *every*
  problem as `source: N problem(s) in the WHAT:` and one `  field.path: what is wrong` line each;
- `merge_overrides(data, overrides)` and `parse_set(["a.b=1", ...])`: `--set KEY=VALUE` style
  overrides (dotted keys reach into sections, nested tables merge);
- `dumps(model_or_mapping)`: TOML text that `tomllib` reads back to the same values (strings
  escaped, paths absolute, inf/nan spelt as TOML spells them; None left out: TOML has no null).

The caller picks the exception class, so each package keeps its own error tree.
"""

from __future__ import annotations

import math
import re
import tomllib
from collections.abc import Mapping, Sequence
from enum import Enum
from pathlib import Path
from typing import Any, TypeVar

from pydantic import BaseModel, ValidationError

__all__ = [
    "dumps",
    "format_errors",
    "merge_overrides",
    "parse_set",
    "read_toml",
    "validate",
]

M = TypeVar("M", bound=BaseModel)

_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")
_ESCAPES = {
    '"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"
}  # fmt: skip


# ------------------------------------------------------------------------------------ reading


def read_toml(path: str | Path, error: type[Exception], what: str = "configuration") -> dict:
    """The tables of TOML file `path`; raises `error("PATH: ...")` if unreadable or not TOML."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as exc:
        raise error(f"{path}: cannot read the {what}: {exc.strerror}") from None
    except UnicodeDecodeError as exc:
        raise error(f"{path}: not UTF-8 text: {exc.reason}") from None
    try:
        return tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise error(f"{path}: not valid TOML: {exc}") from None


def format_errors(
    exc: ValidationError, source: str, what: str = "configuration", keys_doc: str | None = None
) -> str:
    """Every problem pydantic found, one line each, named by its dotted field path."""
    lines = [f"{source}: {exc.error_count()} problem(s) in the {what}:"]
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            hint = f" (typo? every key is listed in {keys_doc})" if keys_doc else ""
            msg = "unknown key" + hint
        elif err["type"] == "missing":
            msg = "required key is missing"
        got = err.get("input")
        shown = (
            ""
            if err["type"] in ("missing", "extra_forbidden")
            or isinstance(got, dict)
            or repr(got) in msg
            else f" (got {got!r})"
        )
        lines.append(f"  {loc}: {msg}{shown}")
    return "\n".join(lines)


def validate(
    model: type[M],
    data: Mapping[str, Any],
    *,
    error: type[Exception],
    source: str,
    what: str = "configuration",
    keys_doc: str | None = None,
    context: Mapping[str, Any] | None = None,
) -> M:
    """`model` validated from `data`; raises `error` listing every problem (`format_errors`)."""
    try:
        return model.model_validate(dict(data), context=dict(context or {}))
    except ValidationError as exc:
        raise error(format_errors(exc, source, what, keys_doc)) from None


# ---------------------------------------------------------------------------------- overrides


def merge_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """`data` with `overrides` applied; dotted keys and nested dicts merge into sections.

    Neither argument is modified. `{"a.b": 1}` and `{"a": {"b": 1}}` mean the same; a non-table
    value replaces whatever was there.
    """
    out: dict[str, Any] = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in data.items()}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            base = out.get(head)
            out[head] = merge_overrides(base if isinstance(base, Mapping) else {}, {rest: value})
        elif isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_overrides(out[key], value)
        else:
            out[key] = dict(value) if isinstance(value, Mapping) else value
    return out


def parse_set(items: Sequence[str]) -> dict[str, Any]:
    """`--set KEY=VALUE` items as overrides: VALUE is a TOML value, or else a bare string.

    Raises ValueError for an item without `=` or without a key.
    """
    out: dict[str, Any] = {}
    for item in items:
        key, sep, text = item.partition("=")
        if not sep or not key.strip():
            raise ValueError(f"--set {item!r}: use KEY=VALUE, e.g. --set channel.loss_prob=0.2")
        try:
            value = tomllib.loads(f"v = {text}")["v"]
        except tomllib.TOMLDecodeError:
            value = text  # a bare word: take it as a string
        out[key.strip()] = value
    return out


# ------------------------------------------------------------------------------------ writing


def dumps(value: BaseModel | Mapping[str, Any], header: str | None = None) -> str:
    """TOML text that `tomllib.loads` reads back to the same values.

    A model is dumped with its field values (None left out: TOML has no null; the schema's
    default must then be None too). Paths are written absolute (relative ones are taken from the
    current directory), so the file means the same wherever it is written. `header` becomes
    comment lines at the top.
    """
    data = value.model_dump(exclude_none=True) if isinstance(value, BaseModel) else value
    lines = [f"# {line}".rstrip() for line in header.splitlines()] if header else []
    lines += [f"{_key(k)} = {_inline(v)}" for k, v in data.items() if not _is_block(v)]
    for k, v in data.items():
        if isinstance(v, Mapping):
            lines.extend(_table([k], v))
        elif _is_block(v):
            for item in v:
                lines.extend(_table([k], item, array=True))
    return "\n".join(lines) + "\n"


def _is_block(v: Any) -> bool:
    """Written as a [table] / [[array of tables]] rather than inline."""
    if isinstance(v, Mapping):
        return True
    return isinstance(v, list | tuple) and len(v) > 0 and all(isinstance(x, Mapping) for x in v)


def _table(path: list[str], table: Mapping[str, Any], array: bool = False) -> list[str]:
    name = ".".join(_key(p) for p in path)
    lines = ["", f"[[{name}]]" if array else f"[{name}]"]
    subs = []
    for k, v in table.items():
        if v is None:
            continue
        if isinstance(v, Mapping):
            subs.append((k, v))
        else:  # arrays of tables inside a table are written inline
            lines.append(f"{_key(k)} = {_inline(v)}")
    for k, v in subs:
        lines.extend(_table([*path, k], v))
    return lines


def _key(key: Any) -> str:
    key = str(key)
    return key if _BARE_KEY.match(key) else _string(key)


def _string(text: str) -> str:
    out = []
    for ch in text:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _inline(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, Enum):
        value = value.value
    if isinstance(value, int):
        if not -(2**63) <= value < 2**63:
            raise ValueError(f"TOML integers are 64-bit; cannot write {value}")
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, Path):
        return _string(str(value.absolute()))
    if isinstance(value, str):
        return _string(value)
    if isinstance(value, Mapping):
        items = [f"{_key(k)} = {_inline(v)}" for k, v in value.items() if v is not None]
        return "{ " + ", ".join(items) + " }" if items else "{}"
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_inline(v) for v in value) + "]"
    if value is None:
        raise ValueError("TOML has no null: leave the key out instead")
    raise TypeError(f"no TOML form for {type(value).__name__}")
