"""Parameter sweeps of a campaign file: grids over cell parameters, expanded into variants.

A campaign file declares a sweep as a table of grids (every combination is simulated)::

    [sweeps.noise_team]
    description = "flight time against team size and RSSI noise"
    base = "avoidance"           # the variant whose settings are varied (default: [defaults])
    configs = [2]                # optional, as for a variant
    runs = 20                    # optional, as for a variant
    grid = { team_size = [2, 3, 4], "channel.rssi_noise_db" = [1.0, 3.0, 5.0] }

Grid keys are `team_size`, `avoidance`, `sim.FIELD` (`batch.SimParams`), `channel.FIELD`
(`channel.ChannelParams`) or `brain.PATH` (a `BrainParams` override, e.g. `brain.hypotheses` or
`brain.task.policy`). Each combination of the other keys becomes one variant named
`SWEEP[key=value,...]` (e.g. `noise_team[channel.rssi_noise_db=3]`); `team_size` stays the cells'
own dimension. Runs share their seeds across the sweep's points (common random numbers), so a
trend is not noise between points.
"""

from __future__ import annotations

import dataclasses
import itertools
from collections.abc import Mapping
from typing import Any

from pydantic import BaseModel, ConfigDict, Field, PositiveInt

from sitl_harness.batch.simulator import SimParams
from sitl_harness.channel import ChannelParams

__all__ = [
    "GRID_HEADS",
    "MAX_POINTS",
    "Sweep",
    "SweepPoint",
    "apply_point",
    "expand_sweep",
    "grid_problems",
]

#: what a grid key may start with
GRID_HEADS = ("team_size", "avoidance", "sim", "channel", "brain")
#: a sweep with more combinations than this is refused (a typo in a grid, not a study)
MAX_POINTS = 10_000

_FIELDS = {
    "sim": {f.name for f in dataclasses.fields(SimParams)},
    "channel": {f.name for f in dataclasses.fields(ChannelParams)},
}


class Sweep(BaseModel):
    """`[sweeps.NAME]` of a campaign file."""

    model_config = ConfigDict(extra="forbid")

    description: str = ""
    base: str | None = None  #: variant whose settings the grid varies (None: the defaults)
    grid: dict[str, list[Any]] = Field(min_length=1)
    configs: list[PositiveInt] | None = None  #: None: the base variant's
    runs: PositiveInt | None = None  #: None: the base variant's
    optional: bool = False  #: only run when named with --variants


@dataclasses.dataclass(frozen=True)
class SweepPoint:
    """One combination of a sweep's grid (team sizes aside): a variant of its own."""

    sweep: str
    variant: str  #: e.g. "noise_team[channel.rssi_noise_db=3]"
    values: dict[str, Any]  #: grid key -> value, without team_size
    team_sizes: tuple[int, ...] | None  #: the team_size grid, None if not swept


def grid_problems(name: str, sweep: Sweep) -> list[str]:
    """What is wrong with a sweep's grid keys and values, one `  field: message` line each."""
    problems = []
    where = f"sweeps.{name}.grid"
    for key, values in sweep.grid.items():
        head, _, rest = key.partition(".")
        if head not in GRID_HEADS:
            problems.append(
                f"  {where}.{key}: unknown parameter {head!r} (a grid key is team_size, "
                "avoidance, sim.FIELD, channel.FIELD or brain.PATH)"
            )
        elif head in ("team_size", "avoidance") and rest:
            problems.append(f"  {where}.{key}: {head} has no fields")
        elif head in _FIELDS and (not rest or "." in rest or rest not in _FIELDS[head]):
            known = ", ".join(sorted(_FIELDS[head]))
            problems.append(f"  {where}.{key}: unknown key {rest!r} of {head} (known: {known})")
        elif head == "brain" and not rest:
            problems.append(f"  {where}.{key}: name a brain parameter, e.g. brain.hypotheses")
        if not values:
            problems.append(f"  {where}.{key}: an empty grid")
        elif len({repr(v) for v in values}) != len(values):
            problems.append(f"  {where}.{key}: a value is listed twice")
        elif head == "team_size" and not all(isinstance(v, int) and v >= 1 for v in values):
            problems.append(f"  {where}.{key}: team sizes are positive integers")
        elif head == "avoidance" and not all(isinstance(v, bool) for v in values):
            problems.append(f"  {where}.{key}: avoidance is true or false")
    n_points = 1
    for values in sweep.grid.values():
        n_points *= max(1, len(values))
    if n_points > MAX_POINTS:
        problems.append(f"  {where}: {n_points} combinations (at most {MAX_POINTS})")
    return problems


def _label(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        return f"{value:g}"
    return str(value).replace(" ", "")


def expand_sweep(name: str, sweep: Sweep) -> list[SweepPoint]:
    """Every combination of the grid (team sizes aside), in grid order, with its variant name."""
    team = sweep.grid.get("team_size")
    keys = [k for k in sweep.grid if k != "team_size"]
    points = []
    for combo in itertools.product(*(sweep.grid[k] for k in keys)):
        values = dict(zip(keys, combo, strict=True))
        label = ",".join(f"{k}={_label(v)}" for k, v in values.items())
        variant = f"{name}[{label}]" if label else name
        points.append(SweepPoint(name, variant, values, tuple(team) if team else None))
    return points


def apply_point(base: Mapping[str, Any], point: SweepPoint, sweep: Sweep) -> dict[str, Any]:
    """The variant table of one sweep point: `base` (a variant's fields) with the grid values
    set (`sim.X` into base["sim"], `brain.a.b` into base["brain"]["a"]["b"], ...)."""
    out: dict[str, Any] = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in base.items()}
    for key, value in point.values.items():
        head, _, rest = key.partition(".")
        if head == "avoidance":
            out["avoidance"] = value
            continue
        table = out.setdefault(head, {})
        *parents, leaf = rest.split(".")
        for p in parents:
            table[p] = dict(table.get(p) or {})
            table = table[p]
        table[leaf] = value
    if point.team_sizes is not None:
        out["team_sizes"] = list(point.team_sizes)
    if sweep.configs is not None:
        out["configs"] = list(sweep.configs)
    if sweep.runs is not None:
        out["runs"] = sweep.runs
    out["description"] = sweep.description or f"sweep {point.sweep}"
    out["optional"] = False
    out["compare_to"] = None
    return out
