"""What a campaign TOML means: its schema, the cells (variant x configuration x team size) it
expands into and the seed of every run, checked before anything is simulated.

The file (see configs/campaigns/paper.toml for a documented example)::

    [campaign]   name, seed, runs, team_sizes, baseline (the variant z-tests compare against)
    [[configs]]  id, arena_side_m, diameter_m, note
    [defaults]   sim = {...}, channel = {...}, brain = {...}   (for every variant)
    [variants.NAME]  description, avoidance, configs, team_sizes, runs, compare_to,
                     optional (run only when named with --variants),
                     sim = {...}, channel = {...}, brain = {...}

`sim` keys are `batch.SimParams` fields, `channel` keys `channel.ChannelParams` fields, `brain`
keys `BrainParams` fields (nested tables for nested parameter groups). Unknown keys and bad values
fail with a message naming every one of them (`companion.configfile`). A run's seed depends on
(campaign seed, configuration, team size, run index) but not on the variant, so variants are
compared on the same noise.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt

from companion import configfile
from companion.configfile import merge_overrides
from sitl_harness.batch.simulator import Cell, SimParams, validate_brain_overrides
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


class Overrides(_Strict):
    sim: dict[str, Any] = Field(default_factory=dict)
    channel: dict[str, Any] = Field(default_factory=dict)
    brain: dict[str, Any] = Field(default_factory=dict)


class Variant(Overrides):
    description: str = ""
    avoidance: bool = True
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

    @property
    def n_runs(self) -> int:
        return sum(len(t.runs) for t in self.tasks)

    def compare_to(self, variant: str) -> str | None:
        v = self.spec.variants[variant]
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
    tasks = _expand(spec, variants, problems)
    if problems:
        raise CampaignConfigError(
            "\n".join([f"{path}: {len(problems)} problem(s) in the campaign:"] + problems)
        )
    return Campaign(path, spec, tuple(tasks))


def _expand(
    spec: CampaignFile, variants: Sequence[str] | None, problems: list[str]
) -> list[CellTask]:
    """The cells of `spec` (variants `variants`, default: every non-optional one); every
    problem found is appended to `problems` as an indented `  field: message` line."""
    configs = {c.id: c for c in spec.configs}
    if len(configs) != len(spec.configs):
        problems.append("  configs: configuration ids must be unique")
    base = spec.campaign.baseline
    if base is not None and base not in spec.variants:
        problems.append(f"  campaign.baseline: no variant named {base!r}")
    if variants is None:
        chosen = [name for name, v in spec.variants.items() if not v.optional]
    else:
        chosen = list(variants)
    known = ", ".join(spec.variants)
    for name in chosen:
        if name not in spec.variants:
            problems.append(f"  --variants: no variant named {name!r} (known: {known})")
    tasks = []
    for name in (n for n in chosen if n in spec.variants):
        v = spec.variants[name]
        where = f"variants.{name}"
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
                try:
                    cell = Cell(c.arena_side_m, c.diameter_m, m, v.avoidance, sim, channel, brain)
                    validate_brain_overrides(cell)
                except (ParameterError, TypeError, ValueError) as exc:
                    problems.append(f"  {where} (config {cid}, {m} MAVs): {exc}")
                    continue
                runs = tuple(range(v.runs or spec.campaign.runs))
                seeds = tuple(run_seed(spec.campaign.seed, cid, m, r) for r in runs)
                tasks.append(CellTask(name, cid, m, cell, runs, seeds))
    return tasks
