"""Hypothesis strategies that draw configuration tables from a pydantic model's own schema.

`tables(Model, special)` draws the raw TOML-like mapping a user could write for `Model`: every
field either left out (its default) or drawn from its annotation and constraints (bounds, lengths,
patterns, literals, optional, nested models, free `dict[str, Any]` tables). `special` replaces
the strategy of a dotted field path (e.g. "autopilot.connection") where the schema alone cannot
say what is valid (endpoints, existing key files). Whatever the model then rejects is rejected
by the test (`hypothesis.reject`), so the round trip is checked on exactly what the schema
accepts.
"""

from __future__ import annotations

import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from hypothesis import strategies as st
from pydantic import BaseModel

#: any TOML value tomllib gives back unchanged (no NaN: it is not equal to itself)
toml_scalars = st.one_of(
    st.booleans(),
    st.integers(min_value=-(2**63), max_value=2**63 - 1),
    st.floats(allow_nan=False),
    st.text(),
)
toml_values = st.recursive(
    toml_scalars,
    lambda inner: st.one_of(
        st.lists(inner, max_size=3), st.dictionaries(st.text(max_size=6), inner, max_size=3)
    ),
    max_leaves=8,
)
toml_tables = st.dictionaries(st.text(max_size=8), toml_values, max_size=4)

#: absolute paths whose names may hold anything a file name can (newlines, quotes, unicode)
abs_paths = st.text(
    st.characters(blacklist_characters="/\x00", blacklist_categories=("Cs",)), min_size=1
).map(lambda name: Path("/tmp") / name)


def _bounds(metadata: list[Any]) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for m in metadata:
        for name in ("ge", "gt", "le", "lt", "min_length", "max_length", "pattern"):
            value = getattr(m, name, None)
            if value is not None:
                out[name] = value
    return out


def for_annotation(annotation: Any, metadata: list[Any] | None = None) -> st.SearchStrategy:
    """A strategy for values of `annotation` honouring pydantic field constraints."""
    b = _bounds(metadata or [])
    origin, args = typing.get_origin(annotation), typing.get_args(annotation)
    if origin is typing.Annotated:
        return for_annotation(args[0], [*(metadata or []), *args[1:]])
    if origin is typing.Literal:
        return st.sampled_from(args)
    if origin in (typing.Union, types.UnionType):
        return st.one_of(*(for_annotation(a, metadata) for a in args))
    if annotation is Any:
        return toml_values
    if annotation is type(None):
        return st.none()
    if annotation is bool:
        return st.booleans()
    if annotation is int:
        lo = b.get("ge", b["gt"] + 1 if "gt" in b else -(2**63))
        hi = b.get("le", b["lt"] - 1 if "lt" in b else 2**63 - 1)
        return st.integers(min_value=lo, max_value=hi)
    if annotation is float:
        lo, hi = b.get("ge", b.get("gt")), b.get("le", b.get("lt"))
        return st.floats(
            min_value=lo,
            max_value=hi,
            exclude_min="gt" in b,
            exclude_max="lt" in b,
            allow_nan=False,
            allow_infinity=lo is None or hi is None,
        )
    if annotation is str:
        if "pattern" in b:
            return st.from_regex(b["pattern"], fullmatch=True)
        return st.text(min_size=b.get("min_length", 0), max_size=b.get("max_length", 12))
    if annotation is Path:
        return abs_paths
    if origin is tuple:
        if len(args) == 2 and args[1] is Ellipsis:
            return st.lists(
                for_annotation(args[0]),
                min_size=b.get("min_length", 0),
                max_size=b.get("max_length", 4),
            ).map(tuple)
        return st.tuples(*(for_annotation(a) for a in args))
    if origin is list:
        return st.lists(for_annotation(args[0]), max_size=4)
    if origin is dict:
        if args and args[1] is Any:
            return toml_tables
        return st.dictionaries(for_annotation(args[0]), for_annotation(args[1]), max_size=3)
    if isinstance(annotation, type) and issubclass(annotation, BaseModel):
        return tables(annotation)
    raise TypeError(f"no strategy for {annotation!r}")


def tables(
    model: type[BaseModel],
    special: Mapping[str, st.SearchStrategy] | None = None,
    prefix: str = "",
) -> st.SearchStrategy[dict[str, Any]]:
    """Raw tables for `model`: required fields always drawn, the others drawn or left out."""
    special = special or {}
    required: dict[str, st.SearchStrategy] = {}
    optional: dict[str, st.SearchStrategy] = {}
    for name, field in model.model_fields.items():
        path = f"{prefix}{name}"
        annotation = field.annotation
        if path in special:
            strategy = special[path]
        elif isinstance(annotation, type) and issubclass(annotation, BaseModel):
            strategy = tables(annotation, special, f"{path}.")
        elif typing.get_origin(annotation) is list and _is_model(typing.get_args(annotation)[0]):
            item = typing.get_args(annotation)[0]
            strategy = st.lists(tables(item, special, f"{path}."), min_size=1, max_size=3)
        elif typing.get_origin(annotation) is dict and _is_model(typing.get_args(annotation)[1]):
            item = typing.get_args(annotation)[1]
            strategy = st.dictionaries(
                st.text(min_size=1, max_size=6), tables(item, special, f"{path}."), max_size=3
            )
        else:
            strategy = for_annotation(annotation, list(field.metadata))
        (required if field.is_required() else optional)[name] = strategy
    return st.fixed_dictionaries(required, optional=optional)


def _is_model(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, BaseModel)
