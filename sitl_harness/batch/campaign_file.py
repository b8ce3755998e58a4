"""What a campaign TOML means: its schema, the cells (variant x configuration x team size) it
expands into and the seed of every run, checked before anything is simulated.

The file (see configs/campaigns/paper.toml for a documented example)::

    [campaign]   name, seed, runs, team_sizes, baseline (the variant z-tests compare against)
    [[configs]]  id, arena_side_m, diameter_m, note, team_sizes (only these; e.g. an arena
                 sized for one team size)
    [defaults]   sim = {...}, channel = {...}, brain = {...}   (for every variant)
    [variants.NAME]  description, avoidance, configs, team_sizes, runs, compare_to,
                     optional (run only when named with --variants),
                     sim = {...}, channel = {...}, brain = {...}

`sim` keys are `batch.SimParams` fields, `channel` keys `channel.ChannelParams` fields, `brain`
keys `BrainParams` fields (nested tables for nested parameter groups). Unknown keys and bad values
fail with a message naming them. A run's seed depends on (campaign seed, configuration, team
size, run index) but not on the variant, so variants are compared on the same noise.
"""

from __future__ import annotations

import dataclasses
import tomllib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, PositiveFloat, PositiveInt, ValidationError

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
    team_sizes: list[PositiveInt] | None = None  #: None: every team size; else only these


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


def _merge(base: dict[str, Any], over: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in over.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def _build(kind: type, values: dict[str, Any], where: str) -> Any:
    names = {f.name for f in dataclasses.fields(kind)}
    unknown = sorted(set(values) - names)
    if unknown:
        raise CampaignConfigError(
            f"{where}: unknown key {unknown[0]!r} (known: {', '.join(sorted(names))})"
        )
    try:
        return kind(**values)
    except (TypeError, ValueError) as exc:
        raise CampaignConfigError(f"{where}: {exc}") from exc


def load_campaign(path: str | Path, variants: Sequence[str] | None = None) -> Campaign:
    """Read and validate a campaign file; raises CampaignConfigError naming the bad key."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise CampaignConfigError(f"{path}: no such campaign file") from exc
    except tomllib.TOMLDecodeError as exc:
        raise CampaignConfigError(f"{path}: not valid TOML: {exc}") from exc
    try:
        spec = CampaignFile.model_validate(raw)
    except ValidationError as exc:
        first = exc.errors()[0]
        loc = ".".join(str(p) for p in first["loc"])
        raise CampaignConfigError(f"{path}: {loc}: {first['msg']}") from exc

    configs = {c.id: c for c in spec.configs}
    if len(configs) != len(spec.configs):
        raise CampaignConfigError(f"{path}: configs: configuration ids must be unique")
    base = spec.campaign.baseline
    if base is not None and base not in spec.variants:
        raise CampaignConfigError(f"{path}: campaign.baseline: no variant named {base!r}")
    if variants is None:
        chosen = [name for name, v in spec.variants.items() if not v.optional]
    else:
        chosen = list(variants)
    for name in chosen:
        if name not in spec.variants:
            known = ", ".join(spec.variants)
            raise CampaignConfigError(f"{path}: no variant named {name!r} (known: {known})")

    tasks = []
    for name in chosen:
        v = spec.variants[name]
        if v.compare_to is not None and v.compare_to not in spec.variants:
            raise CampaignConfigError(
                f"{path}: variants.{name}.compare_to: no variant named {v.compare_to!r}"
            )
        where = f"{path}: variants.{name}"
        sim = _build(SimParams, _merge(spec.defaults.sim, v.sim), f"{where}.sim")
        channel = _build(
            ChannelParams, _merge(spec.defaults.channel, v.channel), f"{where}.channel"
        )
        brain = _merge(spec.defaults.brain, v.brain)
        for cid in v.configs if v.configs is not None else list(configs):
            if cid not in configs:
                raise CampaignConfigError(f"{where}.configs: no configuration with id {cid}")
            c = configs[cid]
            for m in v.team_sizes or spec.campaign.team_sizes:
                if c.team_sizes is not None and m not in c.team_sizes:
                    continue
                try:
                    cell = Cell(c.arena_side_m, c.diameter_m, m, v.avoidance, sim, channel, brain)
                    validate_brain_overrides(cell)
                except (ParameterError, TypeError, ValueError) as exc:
                    raise CampaignConfigError(f"{where} (config {cid}, {m} MAVs): {exc}") from exc
                runs = tuple(range(v.runs or spec.campaign.runs))
                seeds = tuple(run_seed(spec.campaign.seed, cid, m, r) for r in runs)
                tasks.append(CellTask(name, cid, m, cell, runs, seeds))
    return Campaign(path, spec, tuple(tasks))
