"""What a campaign TOML means: its schema, the cells (variant x configuration x team size) it
expands into and the seed of every run, checked before anything is simulated.

The file (see configs/campaigns/paper.toml for a documented example)::

    [campaign]   name, seed, runs, team_sizes, baseline (the variant z-tests compare against)
    [[configs]]  id, arena_side_m, diameter_m, note, team_sizes (only these; e.g. an arena
                 sized for one team size)
    [defaults]   sim = {...}, channel = {...}, brain = {...}   (for every variant)
    [variants.NAME]  description, avoidance, decider ("brain" | "oracle": the decision on
                     true relative states), configs, team_sizes, runs, compare_to,
                     optional (run only when named with --variants),
                     sim = {...}, channel = {...}, brain = {...}
    [sweeps.NAME]    description, base, configs, runs, optional,
                     grid = {team_size = [...], "channel.rssi_noise_db" = [...], ...}
                     (every combination becomes a variant: `sitl_harness.batch.sweep`)

`sim` keys are `batch.SimParams` fields, `channel` keys `channel.ChannelParams` fields, `brain`
keys `BrainParams` fields (nested tables for nested parameter groups) and `method`, the named
method they override (`companion.core.methods`: "swarmlink" unless the table says "paper").
Unknown keys and bad values fail with a message naming every one of them
(`companion.configfile`). A run's seed depends on
(campaign seed, configuration, team size, run index) but not on the variant, so variants are
compared on the same noise.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt, ValidationError

from companion import configfile
from companion.configfile import merge_overrides
from sitl_harness.batch.simulator import Cell, SimParams, validate_brain_overrides
from sitl_harness.batch.sweep import Sweep, SweepPoint, apply_point, expand_sweep, grid_problems
from sitl_harness.channel import ChannelParams
from sitl_harness.errors import CampaignConfigError, ParameterError


class _Strict(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=False)


class CampaignSection(_Strict):
    name: str
    seed: int = 0
    runs: PositiveInt = 100
    team_sizes: list[PositiveInt] = [2, 3]
    baseline: str | None = None  #: variant that z-tests compare against


class ConfigEntry(_Strict):
    id: PositiveInt
    arena_side_m: PositiveFloat
    diameter_m: PositiveFloat
    note: str = ""
    team_sizes: list[PositiveInt] | None = None  #: None: every team size; else only these


class Overrides(_Strict):
    sim: dict[str, Any] = Field(default_factory=dict)
    channel: dict[str, Any] = Field(default_factory=dict)
    brain: dict[str, Any] = Field(default_factory=dict)


class Variant(Overrides):
    description: str = ""
    avoidance: bool = True
    decider: Literal["brain", "oracle"] = "brain"  #: "oracle": the decision on true states
    configs: list[PositiveInt] | None = None  #: None: every configuration
    team_sizes: list[PositiveInt] | None = None  #: None: the campaign's
    runs: PositiveInt | None = None  #: None: the campaign's
    compare_to: str | None = None  #: None: the campaign's baseline
    optional: bool = False  #: only run when named with --variants


class CampaignFile(_Strict):
    campaign: CampaignSection
    configs: list[ConfigEntry]
    defaults: Overrides = Field(default_factory=Overrides)
    variants: dict[str, Variant]
    sweeps: dict[str, Sweep] = Field(default_factory=dict)


@dataclass(frozen=True)
class CellTask:
    """One cell to simulate: which runs, with which seeds."""

    variant: str
    config: int
    team_size: int
    cell: Cell
    runs: tuple[int, ...]
    seeds: tuple[int, ...]

    @property
    def key(self) -> tuple[str, int, int]:
        return (self.variant, self.config, self.team_size)


@dataclass(frozen=True)
class Campaign:
    """A loaded, validated campaign: its cells and every run's seed."""

    path: Path
    spec: CampaignFile
    tasks: tuple[CellTask, ...]
    #: every variant by name: the file's own and one per sweep point
    variants: dict[str, Variant] = dataclasses.field(default_factory=dict)
    #: the sweeps' points by sweep name
    sweeps: dict[str, tuple[SweepPoint, ...]] = dataclasses.field(default_factory=dict)

    @property
    def n_runs(self) -> int:
        return sum(len(t.runs) for t in self.tasks)

    def sweep_meta(self) -> dict[str, Any]:
        """What the report needs to plot the sweeps: their grid keys and every point's values."""
        return {
            name: {
                "keys": list(self.spec.sweeps[name].grid),
                "description": self.spec.sweeps[name].description,
                "points": {p.variant: p.values for p in points},
            }
            for name, points in self.sweeps.items()
        }

    def compare_to(self, variant: str) -> str | None:
        v = self.variants[variant]
        base = v.compare_to if v.compare_to is not None else self.spec.campaign.baseline
        return None if base == variant else base


def run_seed(campaign_seed: int, config: int, team_size: int, run: int) -> int:
    """The seed of one run: independent of the variant (common random numbers)."""
    ss = np.random.SeedSequence([campaign_seed & 0xFFFFFFFF, config, team_size, run])
    return int(ss.generate_state(1, dtype=np.uint64)[0] >> 1)


def _build(kind: type, values: dict[str, Any]) -> Any:
    """`kind(**values)` for a parameter dataclass; ValueError names an unknown or bad key."""
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise ValueError(f"unknown key {unknown[0]!r} (known: {', '.join(sorted(names))})")
    try:
        return kind(**values)
    except TypeError as exc:
        raise ValueError(str(exc)) from exc


#: where the campaign file's keys are documented (named in "unknown key" errors)
CAMPAIGN_KEYS_DOC = "configs/campaigns/paper.toml"


def load_campaign(path: str | Path, variants: Sequence[str] | None = None) -> Campaign:
    """Read and validate a campaign file; CampaignConfigError names every bad key."""
    path = Path(path)
    raw = configfile.read_toml(path, CampaignConfigError, "campaign")
    spec = configfile.validate(
        CampaignFile, raw, error=CampaignConfigError, source=str(path), what="campaign",
        keys_doc=CAMPAIGN_KEYS_DOC,
    )  # fmt: skip
    problems: list[str] = []
    every, sweeps, where = _all_variants(spec, problems)
    tasks = _expand(spec, every, where, _chosen(spec, sweeps, variants, problems), problems)
    if problems:
        raise CampaignConfigError(
            "\n".join([f"{path}: {len(problems)} problem(s) in the campaign:"] + problems)
        )
    return Campaign(path, spec, tuple(tasks), every, sweeps)


def _all_variants(
    spec: CampaignFile, problems: list[str]
) -> tuple[dict[str, Variant], dict[str, tuple[SweepPoint, ...]], dict[str, str]]:
    """The file's variants plus one per sweep point, the sweeps' points, and where each variant
    is declared in the file (for messages)."""
    every = dict(spec.variants)
    where = {name: f"variants.{name}" for name in spec.variants}
    sweeps: dict[str, tuple[SweepPoint, ...]] = {}
    for name, sweep in spec.sweeps.items():
        found = grid_problems(name, sweep)
        if sweep.base is not None and sweep.base not in spec.variants:
            found.append(f"  sweeps.{name}.base: no variant named {sweep.base!r}")
        if name in spec.variants:
            found.append(f"  sweeps.{name}: a variant has the same name")
        problems.extend(found)
        if found:
            continue
        base = spec.variants[sweep.base] if sweep.base is not None else Variant()
        points = expand_sweep(name, sweep)
        for point in points:
            try:
                variant = Variant.model_validate(apply_point(base.model_dump(), point, sweep))
            except ValidationError as exc:
                problems.append(f"  sweeps.{name} ({point.variant}): {exc.errors()[0]['msg']}")
                continue
            if point.variant in every:
                problems.append(f"  sweeps.{name}: {point.variant} is also a variant's name")
            every[point.variant] = variant
            where[point.variant] = f"sweeps.{name} ({point.variant})"
        sweeps[name] = tuple(points)
    return every, sweeps, where


def _chosen(
    spec: CampaignFile,
    sweeps: dict[str, tuple[SweepPoint, ...]],
    variants: Sequence[str] | None,
    problems: list[str],
) -> list[str]:
    """The variants to run: `variants` (variants, sweep points, or a sweep's name for all its
    points) or, by default, every variant and sweep not marked optional."""
    if variants is None:
        names = [name for name, v in spec.variants.items() if not v.optional]
        for name, points in sweeps.items():
            if not spec.sweeps[name].optional:
                names.extend(p.variant for p in points)
        return names
    names = []
    known = ", ".join([*spec.variants, *spec.sweeps])
    points = {p.variant for ps in sweeps.values() for p in ps}
    for name in variants:
        if name in spec.variants or name in points:
            names.append(name)
        elif name in sweeps:
            names.extend(p.variant for p in sweeps[name])
        elif name not in spec.sweeps:  # a broken sweep is reported already
            problems.append(f"  --variants: no variant or sweep named {name!r} (known: {known})")
    return names


def _expand(
    spec: CampaignFile,
    every: dict[str, Variant],
    where_declared: dict[str, str],
    chosen: list[str],
    problems: list[str],
) -> list[CellTask]:
    """The cells of the `chosen` variants (of `every`); every problem found is appended to
    `problems` as an indented `  field: message` line."""
    configs = {c.id: c for c in spec.configs}
    if len(configs) != len(spec.configs):
        problems.append("  configs: configuration ids must be unique")
    base = spec.campaign.baseline
    if base is not None and base not in spec.variants:
        problems.append(f"  campaign.baseline: no variant named {base!r}")
    tasks = []
    for name in chosen:
        v = every[name]
        where = where_declared[name]
        if v.compare_to is not None and v.compare_to not in spec.variants:
            problems.append(f"  {where}.compare_to: no variant named {v.compare_to!r}")
        try:
            sim = _build(SimParams, merge_overrides(spec.defaults.sim, v.sim))
        except ValueError as exc:
            problems.append(f"  {where}.sim: {exc}")
            sim = None
        try:
            channel = _build(ChannelParams, merge_overrides(spec.defaults.channel, v.channel))
        except ValueError as exc:
            problems.append(f"  {where}.channel: {exc}")
            channel = None
        brain = merge_overrides(spec.defaults.brain, v.brain)
        for cid in v.configs if v.configs is not None else list(configs):
            if cid not in configs:
                problems.append(f"  {where}.configs: no configuration with id {cid}")
                continue
            if sim is None or channel is None:
                continue
            c = configs[cid]
            for m in v.team_sizes or spec.campaign.team_sizes:
                if c.team_sizes is not None and m not in c.team_sizes:
                    continue
                try:
                    cell = Cell(
                        c.arena_side_m,
                        c.diameter_m,
                        m,
                        v.avoidance,
                        sim,
                        channel,
                        brain,
                        v.decider,
                    )
                    validate_brain_overrides(cell)
                except (ParameterError, TypeError, ValueError) as exc:
                    problems.append(f"  {where} (config {cid}, {m} MAVs): {exc}")
                    continue
                runs = tuple(range(v.runs or spec.campaign.runs))
                seeds = tuple(run_seed(spec.campaign.seed, cid, m, r) for r in runs)
                tasks.append(CellTask(name, cid, m, cell, runs, seeds))
    return tasks
