"""Named avoidance methods: the one place that says what "paper" and "swarmlink" mean.

A method is a nested table of `BrainParams` overrides (nested tables for nested parameter
groups, as in a campaign's `brain` table). "paper" overrides nothing: the dataclass defaults of
`BrainParams` are the paper's method (Coppola et al. 2018) exactly, bit for bit. "swarmlink" is
the default of every front end (daemon config, `swarmlink sim`, campaigns): what measured best
beyond the paper. Front ends apply a method to their base parameters (arena, drone radius,
slots), then their own explicit settings on top (`with_method`).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any, TypeVar

if TYPE_CHECKING:  # the module stays light: the daemon's config validates method names with it
    from companion.core.brain import BrainParams

__all__ = ["DEFAULT_METHOD", "METHODS", "method_overrides", "override", "with_method"]

#: method name -> BrainParams overrides (keep each one literal, here only)
METHODS: Mapping[str, Mapping[str, Any]] = {
    "paper": {},
    # chosen by the ablation of configs/campaigns/ablation.toml (its results are in the docs):
    # 8 hypotheses whose likelihoods fade over 30 s, a 4 s start weave at 0.4 rad/s, cones
    # widened by 2 SD of the estimate, the prediction with the own yaw rate; the paper's rule
    # (M1 over M2), not the joint "combined" one
    "swarmlink": {
        "hypotheses": 8,
        "hypothesis_memory_s": 30.0,
        "task": {"start_weave_s": 4.0, "start_weave_radps": 0.4},
        "cones": {"uncertainty_sigmas": 2.0},
        "yaw_rate_model": True,
    },
}

#: what every front end flies unless told otherwise
DEFAULT_METHOD = "swarmlink"

_T = TypeVar("_T")


def method_overrides(method: str) -> Mapping[str, Any]:
    """The BrainParams overrides of a named method; ValueError naming the known ones."""
    try:
        return METHODS[method]
    except (KeyError, TypeError):
        known = ", ".join(sorted(METHODS))
        raise ValueError(f"unknown method {method!r} (known: {known})") from None


def override(obj: _T, values: Mapping[str, Any], where: str = "brain") -> _T:
    """`dataclasses.replace` recursively: nested tables replace fields of nested dataclasses,
    lists become tuples. Unknown keys and values the dataclasses refuse raise ValueError naming
    the key's path (`where.key...`)."""
    if not isinstance(values, Mapping):
        raise ValueError(f"{where} must be a table of parameters, got {values!r}")
    assert dataclasses.is_dataclass(obj) and not isinstance(obj, type)
    names = {f.name for f in dataclasses.fields(obj)}
    changes = {}
    for key, value in values.items():
        if key not in names:
            known = ", ".join(sorted(names))
            raise ValueError(f"{where}: unknown key {key!r} (known: {known})")
        current = getattr(obj, key)
        if dataclasses.is_dataclass(current) and isinstance(value, Mapping):
            changes[key] = override(current, value, f"{where}.{key}")
        else:
            changes[key] = tuple(value) if isinstance(value, list) else value
    try:
        return dataclasses.replace(obj, **changes)  # type: ignore[type-var]
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}: {exc}") from exc


def with_method(
    base: BrainParams,
    method: str = DEFAULT_METHOD,
    overrides: Mapping[str, Any] | None = None,
    where: str = "brain",
) -> BrainParams:
    """`base` with the named method's overrides, then the caller's explicit `overrides` on top
    (an explicit setting always wins over the method). `with_method(base, "paper")` is `base`."""
    params = override(base, method_overrides(method), where)
    return override(params, overrides or {}, where)
