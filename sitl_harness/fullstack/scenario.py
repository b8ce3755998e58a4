"""The `swarmlink sim` scenario: every option of a full-stack run, validated, as one TOML file.

A scenario file (configs/scenarios/default.toml lists every key with its default) is read by
`load_scenario`, command-line options and `--set KEY=VALUE` overrides are merged over it
(`companion.configfile.merge_overrides`), and `scenario_to_toml` writes the resolved scenario next
to a run's results so that `swarmlink sim --scenario THAT_FILE` repeats the run. Every random part
of a run takes its seed from `derive_seeds(scenario.seed, drones)`.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator

from companion import configfile
from companion.core.methods import DEFAULT_METHOD, method_overrides
from sitl_harness.errors import ScenarioError

__all__ = [
    "SCENARIO_KEYS_DOC",
    "ArduPilotSection",
    "ChannelSection",
    "Px4Section",
    "Scenario",
    "ScenarioError",
    "VehicleSection",
    "derive_seeds",
    "load_scenario",
    "parse_scenario",
    "scenario_to_toml",
]

#: where every scenario key is documented (named in "unknown key" errors)
SCENARIO_KEYS_DOC = "configs/scenarios/default.toml"


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class ChannelSection(_Section):
    """The emulated radio channel (sitl_harness.channel.ChannelParams; paper sec. 6.1)."""

    pn_dbm: float = -63.0
    gamma: float = Field(2.0, gt=0)
    rssi_noise_db: float = Field(5.0, ge=0)
    lobes: bool = True
    lobe_weights: tuple[float, float, float, float, float, float] = (1.0,) * 6
    loss_prob: float = Field(0.0, ge=0, lt=1)
    delay_s: float = Field(0.0, ge=0, le=5)
    delay_jitter_s: float = Field(0.0, ge=0, le=5)
    max_range_m: float = Field(math.inf, gt=0)
    uwb_noise_m: float = Field(0.1, ge=0)


class VehicleSection(_Section):
    """The built-in vehicle (`swarmlink vehicle`)."""

    flavour: Literal["ardupilot", "px4"] = "ardupilot"
    rate_hz: float = Field(50.0, ge=10, le=1000, description="physics rate")
    truth_rate_hz: float = Field(20.0, ge=1, le=200)
    noise: str = Field("", description="report noise, e.g. vel=0.05,pos=0.1,yaw=0.01")


class ArduPilotSection(_Section):
    """Stock ArduPilot Copter SITL (`--autopilot ardupilot`)."""

    binary: Path | None = Field(None, description="path of the arducopter SITL binary")
    defaults: Path | None = Field(None, description="parameter file (e.g. copter.parm)")
    model: str = "+"
    speedup: float = Field(1.0, gt=0, le=1, description="only real time is supported here")
    boot_speedup: float = Field(
        10.0, ge=1, le=20,
        description="SIM_SPEEDUP while it boots (until its EKF has a position), then `speedup`",
    )  # fmt: skip


class Px4Section(_Section):
    """PX4 SITL with its SIH model (`--autopilot px4`)."""

    binary: Path | None = Field(None, description="path of the px4 SITL binary")


class Scenario(_Section):
    """Everything one `swarmlink sim` run needs; every key is settable from a scenario TOML."""

    swarm: str = Field("sim", pattern=r"^[A-Za-z0-9_-]{1,32}$")
    drones: int = Field(3, ge=1, le=64)
    arena_m: float = Field(4.0, gt=0.5, le=1000, description="side of the square arena")
    diameter_m: float = Field(0.5, gt=0, le=5, description="MAV diameter: closer is a collision")
    duration_s: float = Field(60.0, gt=0, le=86400, description="flight after all took off")
    autopilot: Literal["builtin", "ardupilot", "px4"] = "builtin"
    radio: Literal["rssi", "uwb"] = "rssi"
    seed: int = Field(0, ge=0, lt=2**32)
    method: str = Field(
        DEFAULT_METHOD,
        description="every daemon's task.method (companion.core.methods): swarmlink | paper",
    )
    avoidance: bool = Field(
        True, description="False: neighbours are estimated but never avoided: wall rule only"
    )
    stop_on_collision: bool = False
    mavlink_signing: bool | None = Field(
        None,
        description="MAVLink 2 signing, required at both ends, between each daemon and its "
        "autopilot; None: on with the built-in vehicle, off with ArduPilot/PX4 SITL (their keys "
        "would have to be set up in the autopilot first)",
    )
    takeoff_height_m: float = Field(1.5, gt=0.2, le=50)
    start_inset_m: float = Field(0.4, ge=0, description="homes this far in from the corners")
    yaw_deg: float = Field(0.0, ge=-360, le=360, description="every drone's heading (paper: 0)")
    nominal_speed_mps: float = Field(0.5, gt=0, le=5)
    safe_distance_m: float = Field(0.25, ge=0, description="d_safe of the wall rule M1")
    control_hz: float = Field(10.0, ge=5, le=50)
    radio_hz: float = Field(5.0, ge=0.5, le=50)
    live: Literal["auto", "tty", "plain", "off"] = "auto"
    boot_timeout_s: float = Field(60.0, gt=0, description="wait this long for processes")
    channel: ChannelSection = ChannelSection()
    vehicle: VehicleSection = VehicleSection()
    ardupilot: ArduPilotSection = ArduPilotSection()
    px4: Px4Section = Px4Section()
    daemon: dict[str, Any] = Field(
        default_factory=dict,
        description="extra keys merged into every daemon config (companion.config sections)",
    )

    @field_validator("method")
    @classmethod
    def _known_method(cls, value: str) -> str:
        method_overrides(value)  # ValueError naming the known methods
        return value

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        if self.autopilot == "ardupilot" and self.ardupilot.binary is None:
            raise ValueError("autopilot 'ardupilot' needs ardupilot.binary (--sitl-binary PATH)")
        if self.autopilot == "px4" and self.px4.binary is None:
            raise ValueError("autopilot 'px4' needs px4.binary (--px4-binary PATH)")
        binary = {"ardupilot": self.ardupilot.binary, "px4": self.px4.binary}.get(self.autopilot)
        if binary is not None and not (binary.is_file() and os.access(binary, os.X_OK)):
            raise ValueError(f"{self.autopilot}.binary {binary} is not an executable file")
        defaults = self.ardupilot.defaults
        if self.autopilot == "ardupilot" and defaults is not None and not defaults.is_file():
            raise ValueError(f"ardupilot.defaults {defaults} is not a file")
        if self.start_inset_m * 2 >= self.arena_m:
            raise ValueError(f"start_inset_m must be less than half of arena_m ({self.arena_m})")
        if self.mavlink_signing and self.autopilot != "builtin":
            raise ValueError(
                f"mavlink_signing is wired for the built-in vehicle only; set up signing in "
                f"{self.autopilot} yourself and leave mavlink_signing unset"
            )
        return self

    @property
    def signs_mavlink(self) -> bool:
        """Whether the daemon-autopilot links are signed (`mavlink_signing` resolved)."""
        if self.mavlink_signing is None:
            return self.autopilot == "builtin"
        return self.mavlink_signing


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a mapping into a Scenario; ScenarioError names every bad key."""
    return configfile.validate(
        Scenario, data, error=ScenarioError, source=source, what="scenario",
        keys_doc=SCENARIO_KEYS_DOC,
    )  # fmt: skip


def load_scenario(path: Path, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Read a scenario TOML, apply `overrides` (dotted keys allowed: "channel.loss_prob")."""
    data = configfile.read_toml(path, ScenarioError, "scenario")
    return parse_scenario(configfile.merge_overrides(data, overrides or {}), source=str(path))


def scenario_to_toml(scenario: Scenario) -> str:
    """The resolved scenario as TOML (loads back to the same Scenario; paths made absolute)."""
    header = "resolved scenario of this run (swarmlink sim --scenario THIS_FILE repeats it)"
    return configfile.dumps(scenario, header=header)


def derive_seeds(seed: int, n_drones: int) -> dict[str, Any]:
    """Independent seeds for every stochastic part, all derived from the scenario's one seed."""
    ss = np.random.SeedSequence(seed)
    air, *vehicles = ss.spawn(1 + n_drones)
    return {
        "scenario": seed,
        "air": int(air.generate_state(1)[0]),
        "vehicles": [int(v.generate_state(1)[0]) for v in vehicles],
    }
