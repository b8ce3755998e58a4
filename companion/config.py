"""The companion daemon's configuration: pydantic models loaded from TOML, clear errors out.

A bad file never half-starts a drone: `load_config` raises `ConfigError` whose message names every
offending field (`safety.max_speed_mps: ...`) and what is wrong with it; the CLI exits 2 on it.
`drone_config(i, ...)` and `to_toml(cfg)` let the simulator generate configs for drone i. Reading,
error formatting and writing are `companion.configfile`'s; key files are `companion.keys`'s.
Relative paths in a file (key file, flight log) are taken relative to that file's directory.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any, Literal, NamedTuple, TypeVar

from pydantic import (
    BaseModel,
    ConfigDict,
    Field,
    ValidationInfo,
    field_validator,
    model_validator,
)

from companion import configfile
from companion.core.brain import BrainParams
from companion.core.methods import DEFAULT_METHOD, method_overrides
from companion.core.sanity import SanityLimits
from companion.errors import ConfigError
from companion.keys import load_swarm_keys

__all__ = [
    "ArenaConfig",
    "AutopilotConfig",
    "CompanionConfig",
    "ConesConfig",
    "ConfigError",
    "EkfConfig",
    "FlightConfig",
    "LogConfig",
    "RadioConfig",
    "RatesConfig",
    "SafetyConfig",
    "SanityConfig",
    "Setting",
    "TaskConfig",
    "drone_config",
    "load_config",
    "parse_config",
    "to_toml",
    "write_config",
]


class _Section(BaseModel):
    """Common model settings: unknown keys are errors (a typo must not be silently ignored)."""

    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


_T = TypeVar("_T")


def _in_file_dir(path: Path, info: ValidationInfo) -> Path:
    """A relative path taken relative to the directory of the file being loaded (the
    `base_dir` of the validation context), an absolute one as it is."""
    base = (info.context or {}).get("base_dir")
    return path if path.is_absolute() or base is None else Path(base) / path


_PAPER = BrainParams()  #: the paper's method: the defaults of every key that sets the Brain


def _brain_value(params: Any, path: str) -> Any:
    """The BrainParams field at a dotted path (`"models.rssi.pn_dbm"`)."""
    for name in path.split("."):
        params = getattr(params, name)
    return params


def _brain_key(path: str, **constraints: Any) -> Any:
    """A config key that sets the BrainParams field at `path`: its default is that field's
    (so the two cannot disagree) and it is found by `brain_paths` (no table to keep)."""
    default = _brain_value(_PAPER, path)
    return Field(default, json_schema_extra={"brain": path}, **constraints)


def _accepted(value: _T, check: Callable[[_T], object], error: type[Exception]) -> _T:
    """`value` if `check` accepts it; the `error` it raises becomes the ValueError pydantic
    reports against the field (its message only: the user acts on what, not on a traceback)."""
    try:
        check(value)
    except error as exc:
        raise ValueError(str(exc)) from None
    return value


class AutopilotConfig(_Section):
    """How to reach the flight controller."""

    connection: str = Field(
        "udpin:0.0.0.0:14550",
        min_length=3,
        description="pymavlink-style (udpin:HOST:PORT, tcp:HOST:PORT, serial:/dev/X:BAUD) "
        "or MAVSDK-style (udpin://HOST:PORT) endpoint",
    )
    backend: Literal["pymavlink", "mavsdk"] = "pymavlink"
    connect_timeout_s: float = Field(
        10.0, gt=0, le=600, description="wait this long for the autopilot's heartbeat"
    )
    position_timeout_s: float = Field(
        90.0, gt=0, le=900, description="then this long for a first position (cold ArduPilot ~40 s)"
    )
    link_timeout_s: float = Field(0.5, gt=0, le=10, description="silence that counts as link loss")
    signing_key_file: Path | None = Field(
        None,
        description="MAVLink 2 signing key shared with the autopilot (64 hex digits or 32 raw "
        "bytes, chmod 600); None: the link is not signed (pymavlink backend only)",
    )
    require_signing: bool = Field(
        True, description="with a signing key: refuse (and count) unsigned autopilot packets"
    )

    @field_validator("signing_key_file")
    @classmethod
    def _signing_key_safe(cls, value: Path | None, info: ValidationInfo) -> Path | None:
        if value is None:
            return None
        from companion.autopilot.errors import SigningKeyError
        from companion.autopilot.signing import load_signing_key

        return _accepted(_in_file_dir(value, info), load_signing_key, SigningKeyError)

    @model_validator(mode="after")
    def _signing_needs_pymavlink(self) -> AutopilotConfig:
        if self.signing_key_file is not None and self.backend != "pymavlink":
            raise ValueError('MAVLink signing (signing_key_file) needs backend = "pymavlink"')
        return self

    def signing(self) -> Any:
        """The `MavlinkSigning` these settings ask for, or None (reads the key file)."""
        if self.signing_key_file is None:
            return None
        from companion.autopilot.signing import MavlinkSigning

        return MavlinkSigning.from_file(self.signing_key_file, require=self.require_signing)

    @field_validator("connection")
    @classmethod
    def _known_endpoint(cls, value: str) -> str:
        from companion.autopilot.connection import parse_endpoint
        from companion.autopilot.errors import EndpointError

        return _accepted(value, parse_endpoint, EndpointError)


class RadioConfig(_Section):
    """Which radio driver carries the swarm messages (a spec string, see radio_drivers)."""

    spec: str = Field(
        "zenoh:{swarm}/{node}?connect=tcp/127.0.0.1:7447",
        min_length=3,
        description="driver spec; {swarm} and {node} are replaced by swarm and node_id",
    )

    @field_validator("spec")
    @classmethod
    def _known_driver(cls, value: str) -> str:
        from radio_drivers.errors import RadioSpecError
        from radio_drivers.registry import parse_spec  # imports no driver

        return _accepted(value, parse_spec, RadioSpecError)


class RatesConfig(_Section):
    """Loop rates: the paper's radio rate is 5 Hz; setpoints stream at 10-20 Hz."""

    radio_hz: float = Field(5.0, ge=0.5, le=50)
    control_hz: float = Field(10.0, ge=5, le=50)
    step_on_reception: bool = Field(
        True,
        description="event-driven: each reception steps the Brain and its setpoint goes out at "
        "once (ms latency; one step per message), the control tick only steps when none came "
        "in half a period; false: receptions wait for the next control tick (less CPU, up to "
        "1/control_hz of extra latency)",
    )


class SafetyConfig(_Section):
    """Limits the daemon enforces whatever the Brain says."""

    max_speed_mps: float = _brain_key(
        "max_command_speed_mps", gt=0, le=15, description="horizontal setpoint clamp"
    )
    stale_state_s: float = Field(
        0.5, gt=0, le=5, description="own state older than this: stop commanding"
    )
    shutdown_action: Literal["land", "hold", "handback"] = "land"


#: SanityLimits's field defaults: the one place the plausibility numbers are defined
_SANITY_DEFAULTS: dict[str, Any] = {f.name: f.default for f in dataclasses.fields(SanityLimits)}


class SanityConfig(_Section):
    """Plausibility limits on own states, neighbour messages and radio measurements.

    Anything outside is refused before the Brain sees it (companion/core/sanity.py); the
    defaults are `SanityLimits`'s, wide on purpose. Tighten them to catch glitches indoors.
    """

    max_speed_mps: float = Field(
        _SANITY_DEFAULTS["max_speed_mps"], gt=0, le=200,
        description="horizontal speed above this is refused (own state and neighbours)",
    )  # fmt: skip
    min_height_m: float = Field(
        _SANITY_DEFAULTS["min_height_m"], ge=-1000, le=10_000,
        description="height above the take-off point below this is refused",
    )  # fmt: skip
    max_height_m: float = Field(
        _SANITY_DEFAULTS["max_height_m"], ge=-1000, le=10_000,
        description="height above the take-off point above this is refused",
    )  # fmt: skip
    max_abs_yaw_rad: float = Field(
        _SANITY_DEFAULTS["max_abs_yaw_rad"], ge=math.pi, le=1000,
        description="yaw further from north than this either way is refused (at least pi: "
        "every wrapped yaw stays plausible)",
    )  # fmt: skip
    max_abs_position_m: float = Field(
        _SANITY_DEFAULTS["max_abs_position_m"], gt=0, le=10_000_000,
        description="own position further than this north or east of the origin is refused",
    )  # fmt: skip
    min_rssi_dbm: float = Field(
        _SANITY_DEFAULTS["min_rssi_dbm"], ge=-200, le=50,
        description="a reception's RSSI below this is refused (a broken receiver)",
    )  # fmt: skip
    max_rssi_dbm: float = Field(
        _SANITY_DEFAULTS["max_rssi_dbm"], ge=-200, le=50,
        description="a reception's RSSI above this is refused",
    )  # fmt: skip
    max_range_m: float = Field(
        _SANITY_DEFAULTS["max_range_m"], gt=0, le=100_000,
        description="a measured range beyond this (or negative) is refused",
    )  # fmt: skip
    max_abs_yaw_rate_radps: float = Field(
        _SANITY_DEFAULTS["max_abs_yaw_rate_radps"], gt=0, le=1000,
        description="an own yaw rate (the autopilot's, rad/s) faster than this either way is "
        "refused",
    )  # fmt: skip

    @model_validator(mode="after")
    def _ordered(self) -> SanityConfig:
        for low, high in (("min_height_m", "max_height_m"), ("min_rssi_dbm", "max_rssi_dbm")):
            if getattr(self, low) >= getattr(self, high):
                raise ValueError(
                    f"{low} ({getattr(self, low)}) must be below {high} ({getattr(self, high)})"
                )
        return self

    def limits(self) -> SanityLimits:
        """The `SanityLimits` these settings describe (what the daemon checks against)."""
        return SanityLimits(**self.model_dump())


class FlightConfig(_Section):
    """What the daemon does with the vehicle when it starts."""

    arm_and_takeoff: bool = Field(
        False, description="set GUIDED/OFFBOARD, arm and take off (else wait for the pilot)"
    )
    takeoff_height_m: float = Field(1.5, gt=0.2, le=100)
    takeoff_timeout_s: float = Field(30.0, gt=0, le=600)


class EkfConfig(_Section):
    """Relative-localization filter (paper sec. 3.3, eq. 3, 6, 7); defaults are the paper's.

    As in [cones] and [task]: a key the file leaves unset takes the value of `task.method`
    where the method sets it (`companion.core.methods`), the paper's (`BrainParams`'s) value
    otherwise; a key set in the file always wins over the method.
    """

    rssi_at_1m_dbm: float = _brain_key(
        "models.rssi.pn_dbm", ge=-120, le=20, description="P_n of eq. 3"
    )
    path_loss_exponent: float = _brain_key(
        "models.rssi.gamma", ge=1.0, le=8.0, description="gamma_l of eq. 3"
    )
    sigma_rssi_db: float = _brain_key("models.rssi.sigma_dbm", gt=0, le=30)
    sigma_range_m: float = _brain_key(
        "models.uwb.sigma_m", gt=0, le=10, description="UWB range noise"
    )
    sigma_velocity_mps: float = _brain_key("models.own.sigma_v_mps", gt=0, le=5)
    sigma_yaw_rad: float = _brain_key("models.own.sigma_psi_rad", gt=0, le=math.pi)
    sigma_height_m: float = _brain_key("models.own.sigma_z_m", gt=0, le=10)
    q_position: float = _brain_key(
        "models.process.sigma_qp", gt=0, le=10, description="sigma_Qp of eq. 7"
    )
    q_velocity: float = _brain_key("models.process.sigma_qv", gt=0, le=10)
    q_yaw: float = _brain_key("models.process.sigma_qpsi", gt=0, le=10)
    q_height: float = _brain_key("models.process.sigma_qz", gt=0, le=10)
    neighbour_timeout_s: float = _brain_key(
        "silence_timeout_s", gt=0, le=60, description="a neighbour silent this long is forgotten"
    )
    max_neighbours: int = _brain_key("n_slots", ge=1, le=256, description="filter slots")
    init_guess: Literal["flight_direction", "one_metre"] = _brain_key(
        "init_guess", description="where a new neighbour's filter starts"
    )
    init_distance_m: float | None = _brain_key(
        "init_distance_m", gt=0, le=1000,
        description="fixed first range guess (default: the measured one)",
    )  # fmt: skip
    init_position_sd_m: float = _brain_key("init_position_sd_m", gt=0, le=1000)
    gate_chi2: float | None = _brain_key(
        "gate_chi2", gt=0, le=1000,
        description="range innovation gate (chi-square, 1 dof); off if unset",
    )  # fmt: skip
    hypotheses: int = _brain_key(
        "hypotheses", ge=1, le=16,
        description="EKFs per neighbour, started around the first guess; the best-fitting one is "
        "the estimate (default: from the method; 1 = the paper's single filter)",
    )  # fmt: skip
    hypothesis_memory_s: float = _brain_key(
        "hypothesis_memory_s", gt=0, le=600,
        description="how long a hypothesis' range fit counts (fading; default: from the method)",
    )  # fmt: skip
    yaw_rate_model: bool = _brain_key(
        "yaw_rate_model",
        description="predict with the autopilot's yaw rate (the own body frame turns) instead "
        "of the paper's constant headings (default: from the method; false = the paper)",
    )


class ConesConfig(_Section):
    """Collision cones and the escape search (paper sec. 4, eq. 8-14)."""

    drone_radius_m: float = _brain_key("cones.radius_m", ge=0, le=5, description="r of eq. 12")
    kappa_alpha: float = _brain_key("cones.kappa_alpha", gt=0, le=10)
    alpha_eq_rad: float = _brain_key(
        "cones.alpha_eq_rad", gt=0, lt=math.pi, description="expansion at rho_eq"
    )
    rho_eq_m: float | None = _brain_key(
        "cones.rho_eq_m", gt=0, le=1000,
        description="distance of alpha_eq (default: half the arena side)",
    )  # fmt: skip
    epsilon_alpha_m: float | None = _brain_key(
        "cones.epsilon_alpha_m", ge=-10, le=100,
        description="explicit eq. 12 margin; overrides rho_eq/alpha_eq",
    )  # fmt: skip
    search_step_deg: float = _brain_key("cones.step_deg", gt=0, le=180)
    escape_speeds_mps: tuple[float, ...] = _brain_key(
        "cones.escape_speeds_mps", min_length=1, max_length=8,
        description="higher speeds tried in order",
    )  # fmt: skip
    max_escape_speed_mps: float = _brain_key("cones.max_escape_speed_mps", gt=0, le=15)

    @model_validator(mode="after")
    def _asymptote(self) -> ConesConfig:
        asymptote = 2.0 * math.atan(1.0 / self.kappa_alpha)
        if self.alpha_eq_rad <= asymptote:
            raise ValueError(
                f"alpha_eq_rad {self.alpha_eq_rad} must exceed the cone asymptote "
                f"2 atan(1/kappa_alpha) = {asymptote:.3f} rad"
            )
        if not all(v > 0 and math.isfinite(v) for v in self.escape_speeds_mps):
            raise ValueError(f"escape_speeds_mps must be positive, got {self.escape_speeds_mps}")
        return self


class TaskConfig(_Section):
    """The room task (paper sec. 5.1): fly at nominal speed, M1 wall rule over M2 cones."""

    method: str = Field(
        DEFAULT_METHOD,
        description="the named avoidance method (companion.core.methods) whose settings the "
        'Brain keys left unset take: "swarmlink" (default) or "paper" (the paper\'s exactly)',
    )
    nominal_speed_mps: float = _brain_key("task.v_nominal_mps", gt=0, le=10)
    safe_distance_m: float = _brain_key(
        "task.d_safe_m", ge=0, le=100, description="d_safe of rule M1"
    )
    policy: Literal["paper", "combined", "orca"] = _brain_key(
        "task.policy", description='decision rule (default: from the method; "paper" = sec. 5.1)'
    )
    avoidance: bool = _brain_key(
        "task.avoidance", description="false: estimate neighbours but never steer away (a baseline)"
    )

    @field_validator("method")
    @classmethod
    def _known_method(cls, value: str) -> str:
        return _accepted(value, method_overrides, ValueError)


#: the arena's corners lie within this of the origin (as `sanity.max_abs_position_m` at most)
_ARENA_LIMIT_M = 10_000_000.0


class ArenaConfig(_Section):
    """The flight area, a rectangle in the arena frame (north, east metres).

    `origin_*` place the autopilot's local-frame origin (its EKF origin / home) in the arena
    frame, so a drone can take off anywhere in the arena.
    """

    north_min_m: float = Field(0.0, ge=-_ARENA_LIMIT_M, le=_ARENA_LIMIT_M)
    north_max_m: float = Field(4.0, ge=-_ARENA_LIMIT_M, le=_ARENA_LIMIT_M)
    east_min_m: float = Field(0.0, ge=-_ARENA_LIMIT_M, le=_ARENA_LIMIT_M)
    east_max_m: float = Field(4.0, ge=-_ARENA_LIMIT_M, le=_ARENA_LIMIT_M)
    origin_north_m: float = Field(0.0, ge=-_ARENA_LIMIT_M, le=_ARENA_LIMIT_M)
    origin_east_m: float = Field(0.0, ge=-_ARENA_LIMIT_M, le=_ARENA_LIMIT_M)

    @model_validator(mode="after")
    def _ordered(self) -> ArenaConfig:
        if not (self.north_max_m > self.north_min_m and self.east_max_m > self.east_min_m):
            raise ValueError("arena needs north_max_m > north_min_m and east_max_m > east_min_m")
        from companion.core.task import Arena

        _accepted(self.vertices_ne_m, Arena, ValueError)  # the core's own checks (area, ...)
        return self

    @property
    def vertices_ne_m(self) -> tuple[tuple[float, float], ...]:
        """The rectangle's corners (north, east), counter-clockwise in the (n, e) plane."""
        n0, n1, e0, e1 = self.north_min_m, self.north_max_m, self.east_min_m, self.east_max_m
        return ((n0, e0), (n0, e1), (n1, e1), (n1, e0))


class LogConfig(_Section):
    """The MCAP flight log."""

    path: Path = Field(
        Path("flightlog-{node}-{utc}.mcap"),
        description="{node}, {swarm} and {utc} (YYYYmmddTHHMMSSZ) are filled in",
    )
    flush_interval_s: float = Field(1.0, gt=0, le=10, description="at most this much is lost")
    max_rejects_per_s: int = Field(
        20,
        ge=1,
        le=100_000,
        description="/reject records written in full per second and (reason, why); the rest "
        "of that second are summed in one summary record (exact counts, bounded disk use)",
    )
    level: Literal["DEBUG", "INFO", "WARNING", "ERROR"] = "INFO"

    @field_validator("path")
    @classmethod
    def _relative_to_file(cls, value: Path, info: ValidationInfo) -> Path:
        return _in_file_dir(value, info)


class CompanionConfig(_Section):
    """Everything one drone's daemon needs; see configs/companion.example.toml."""

    node_id: int = Field(ge=1, le=254, description="this drone's swarm id (sender id on the wire)")
    swarm: str = Field("swarm", pattern=r"^[A-Za-z0-9_-]{1,32}$")
    key_file: Path | None = Field(
        None, description="swarm HMAC key; None sends and accepts unauthenticated messages"
    )
    allowed_senders: list[int] | None = Field(
        None, description="swarm ids that may speak (None: anyone holding the key); see keys.py"
    )
    max_message_age_s: float | None = Field(
        None, gt=0, description="refuse messages whose seq says older/ahead (replays; needs NTP)"
    )
    autopilot: AutopilotConfig = AutopilotConfig()
    radio: RadioConfig = RadioConfig()
    rates: RatesConfig = RatesConfig()
    safety: SafetyConfig = SafetyConfig()
    sanity: SanityConfig = SanityConfig()
    flight: FlightConfig = FlightConfig()
    ekf: EkfConfig = EkfConfig()
    cones: ConesConfig = ConesConfig()
    task: TaskConfig = TaskConfig()
    arena: ArenaConfig = ArenaConfig()
    log: LogConfig = LogConfig()

    @field_validator("key_file")
    @classmethod
    def _key_file_safe(cls, value: Path | None, info: ValidationInfo) -> Path | None:
        if value is None:
            return None
        value = _in_file_dir(value, info)
        load_swarm_keys(value)  # mode and contents; KeyFileError is a ValueError: pydantic's
        return value

    @model_validator(mode="after")
    def _consistent(self) -> CompanionConfig:
        if self.task.nominal_speed_mps > self.safety.max_speed_mps:
            raise ValueError(
                f"task.nominal_speed_mps ({self.task.nominal_speed_mps}) exceeds "
                f"safety.max_speed_mps ({self.safety.max_speed_mps})"
            )
        if self.cones.max_escape_speed_mps > self.safety.max_speed_mps:
            raise ValueError(
                f"cones.max_escape_speed_mps ({self.cones.max_escape_speed_mps}) exceeds "
                f"safety.max_speed_mps ({self.safety.max_speed_mps})"
            )
        if self.sanity.max_speed_mps <= self.safety.max_speed_mps:
            raise ValueError(
                f"sanity.max_speed_mps ({self.sanity.max_speed_mps}) must exceed "
                f"safety.max_speed_mps ({self.safety.max_speed_mps}): the drone's own commanded "
                "speed would be refused as implausible"
            )
        if self.rates.control_hz < self.rates.radio_hz:
            raise ValueError("rates.control_hz must be at least rates.radio_hz")
        return self

    def in_force(self, section: str, key: str) -> Any:
        """The value the daemon uses for `section.key` (what a ground station must be shown)."""
        return self.setting(section, key).value

    def setting(self, section: str, key: str) -> Setting:
        """`section.key`'s value in force and where it came from: the file (or the caller's
        overrides) when it set the key; else `task.method` where the method sets its Brain
        field; else the default (BrainParams's for a Brain key). The one rule for all keys."""
        table = getattr(self, section)
        name = f"{section}.{key}"
        if key in table.model_fields_set:
            return Setting(name, getattr(table, key), "file")
        path = brain_paths().get((section, key))
        if path is not None:
            found, value = _method_value(self.task.method, path)
            if found:
                return Setting(name, value, "method")
        return Setting(name, getattr(table, key), "default")

    def settings(self) -> list[Setting]:
        """Every key of the configuration with its value in force and where it came from."""
        out = [
            Setting(k, getattr(self, k), "file" if k in self.model_fields_set else "default")
            for k, info in type(self).model_fields.items()
            if not _is_section(info.annotation)
        ]
        for section, info in type(self).model_fields.items():
            if _is_section(info.annotation):
                out += [self.setting(section, key) for key in info.annotation.model_fields]
        return out

    @property
    def radio_spec(self) -> str:
        """The radio spec with {swarm} and {node} filled in."""
        return self.radio.spec.replace("{swarm}", self.swarm).replace("{node}", str(self.node_id))

    def brain_params(self) -> BrainParams:
        """The `companion.core.brain.BrainParams` these settings describe: `task.method` on the
        paper's parameters (with this arena), the keys it does not decide as `setting` says."""
        from companion.core.methods import override, with_method
        from companion.core.task import Arena

        values: dict[str, Any] = {}
        for (section, key), path in brain_paths().items():
            s = self.setting(section, key)
            if s.source != "method":
                *parents, leaf = path.split(".")
                node = values
                for name in parents:
                    node = node.setdefault(name, {})
                node[leaf] = tuple(s.value) if isinstance(s.value, list | tuple) else s.value
        base = override(_PAPER, {"task": {"arena": Arena(self.arena.vertices_ne_m)}})
        return with_method(base, self.task.method, values)

    def log_path(self, utc_stamp: str) -> Path:
        """The flight-log path for a run started at `utc_stamp` (YYYYmmddTHHMMSSZ)."""
        text = str(self.log.path)
        for key, val in (("{node}", str(self.node_id)), ("{swarm}", self.swarm)):
            text = text.replace(key, val)
        return Path(text.replace("{utc}", utc_stamp))


Source = Literal["file", "method", "default"]


class Setting(NamedTuple):
    """One key of a configuration as the daemon uses it."""

    key: str  #: dotted, e.g. "ekf.hypotheses"
    value: Any
    source: Source  #: "file" (or the caller's overrides), "method" (task.method's), "default"


def _is_section(annotation: Any) -> bool:
    return isinstance(annotation, type) and issubclass(annotation, _Section)


@functools.cache
def brain_paths() -> dict[tuple[str, str], str]:
    """(section, key) of every config key that sets a BrainParams field -> its dotted path."""
    out: dict[tuple[str, str], str] = {}
    for section, info in CompanionConfig.model_fields.items():
        if _is_section(info.annotation):
            for key, field_info in info.annotation.model_fields.items():
                extra = field_info.json_schema_extra
                if isinstance(extra, dict) and "brain" in extra:
                    out[(section, key)] = str(extra["brain"])
    return out


def _method_value(method: str, path: str) -> tuple[bool, Any]:
    """(does the method set the BrainParams field at `path`, the value it sets)."""
    node: Any = method_overrides(method)
    for name in path.split("."):
        if not isinstance(node, Mapping) or name not in node:
            return False, None
        node = node[name]
    return True, node


#: where every key of a daemon configuration is documented (named in "unknown key" errors)
KEYS_DOC = "configs/companion.example.toml"


def parse_config(
    data: Mapping[str, Any], *, base_dir: Path | None = None, source: str = "<config>"
) -> CompanionConfig:
    """Validate a mapping (parsed TOML) into a `CompanionConfig`; raises `ConfigError`."""
    return configfile.validate(
        CompanionConfig, data, error=ConfigError, source=source, keys_doc=KEYS_DOC,
        context={"base_dir": base_dir},
    )  # fmt: skip


def load_config(path: str | Path) -> CompanionConfig:
    """Read and validate a TOML config file; raises `ConfigError` naming each bad field."""
    path = Path(path)
    data = configfile.read_toml(path, ConfigError, "configuration")
    return parse_config(data, base_dir=path.resolve().parent, source=str(path))


def drone_config(node_id: int, **overrides: Any) -> CompanionConfig:
    """Build drone `node_id`'s config from defaults plus nested overrides.

    Overrides are top-level keys or sections as dicts, e.g.
    `drone_config(2, swarm="t", autopilot={"connection": "udpin:127.0.0.1:14560"},
    log={"path": "/tmp/d2.mcap"})`. Raises `ConfigError` like `load_config`.
    """
    data: dict[str, Any] = {"node_id": node_id}
    for key, value in overrides.items():
        data[key] = value.model_dump() if isinstance(value, BaseModel) else value
    return parse_config(data, source=f"drone_config({node_id})")


def to_toml(cfg: CompanionConfig) -> str:
    """The config as TOML text that `load_config` reads back to the same meaning.

    Paths are written absolute (relative ones taken from the current directory), so the file
    means the same wherever it is written (`companion.configfile.dumps`). A key that sets the
    Brain is written only when it was set: left unset, it reads back unset and keeps taking
    `task.method`'s value or its default.
    """
    data = cfg.model_dump(exclude_none=True)
    for section, key in brain_paths():
        if key not in getattr(cfg, section).model_fields_set:
            data[section].pop(key, None)
    return configfile.dumps(data)


def write_config(cfg: CompanionConfig, path: str | Path) -> Path:
    """Write `cfg` as TOML to `path` (absolute paths inside stay absolute); returns the path."""
    path = Path(path)
    path.write_text(to_toml(cfg), encoding="utf-8")
    return path
