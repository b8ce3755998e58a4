"""The simulated autopilot's logic, pure of I/O: modes, commands, setpoints, timeouts, dynamics.

`SimVehicle` is what `swarmlink vehicle` (sitl_harness/vehicle.py) puts on the wire: it decides
like ArduPilot Copter or PX4 would (which modes arm, what take-off needs, how long a setpoint
lasts) and flies `sitl_harness.dynamics.Dynamics` for the horizontal motion (the ArduPilot
flavour the model fitted to ArduPilot SITL's GUIDED steps, PX4 the first-order lag), with a
first-order height loop and a rate-limited yaw. Time comes in as arguments, so tests run it on a
simulated clock. Command methods return the MAV_RESULT the autopilot would answer.
"""

from __future__ import annotations

import logging
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from companion.autopilot import modes
from companion.autopilot.codec import mavlink2
from companion.autopilot.connection import Endpoint
from companion.autopilot.signing import MavlinkSigning
from companion.core.frames import body_to_ne, wrap_angle
from ground.geo import SIM_ORIGIN_LAT_LON
from sitl_harness.dynamics import Dynamics, DynamicsName, GuidedParams, MulticopterParams
from sitl_harness.errors import ParameterError

log = logging.getLogger(__name__)

ORIGIN_LAT_DEG, ORIGIN_LON_DEG = SIM_ORIGIN_LAT_LON  #: the arena's origin (ground.geo)
ORIGIN_ALT_AMSL_M = 45.0
#: parameters each flavour answers (PARAM_REQUEST_READ/LIST, PARAM_SET; all REAL32); the
#: setpoint timeouts (ArduPilot GUID_TIMEOUT, PX4 COM_OF_LOSS_T) and PX4's take-off height act
DEFAULT_PARAMS: dict[str, dict[str, float]] = {
    "ardupilot": {"GUID_TIMEOUT": 3.0, "WPNAV_SPEED": 500.0, "PILOT_TKOFF_ALT": 0.0},
    "px4": {"COM_OF_LOSS_T": 1.0, "MIS_TAKEOFF_ALT": 2.5, "MPC_XY_VEL_MAX": 12.0},
}
AUTO_DISARM_S = 10.0  #: both flavours disarm on the ground this long after arming
CLIMB_MPS, LAND_MPS, YAW_RATE_RADPS = 1.5, 0.7, math.radians(90)
TAU_VERTICAL_S = 0.2  #: with the 1.2 /s height gain: critically damped
ARM_MODES = {
    "ardupilot": {"STABILIZE", "ALT_HOLD", "LOITER", "POSHOLD", "GUIDED", "ACRO", "BRAKE"},
    "px4": {"MANUAL", "ALTCTL", "POSCTL", "AUTO.LOITER", "AUTO.READY", "OFFBOARD", "STABILIZED"},
}
ACCEPTED, TEMPORARILY_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4  #: MAV_RESULT
_MASK_POS, _MASK_VEL = 0b111, 0b111000
_MASK_YAW, _MASK_YAW_RATE = 1 << 10, 1 << 11


@dataclass(frozen=True)
class Noise:
    """Standard deviations of the Gaussian noise on what the vehicle reports (truth is exact)."""

    vel_mps: float = 0.0
    pos_m: float = 0.0
    yaw_rad: float = 0.0
    height_m: float = 0.0

    @classmethod
    def parse(cls, text: str) -> Noise:
        """`vel=0.05,pos=0.1,yaw=0.01,height=0.02` (any subset; empty for none)."""
        values: dict[str, float] = {}
        names = {"vel": "vel_mps", "pos": "pos_m", "yaw": "yaw_rad", "height": "height_m"}
        for item in filter(None, (p.strip() for p in text.split(","))):
            key, sep, value = item.partition("=")
            if not sep or key.strip() not in names:
                raise ParameterError(f"--noise item {item!r}: use KEY=SIGMA, KEY in {list(names)}")
            try:
                sigma = float(value)
            except ValueError:
                raise ParameterError(f"--noise {key}: {value!r} is not a number") from None
            if not (math.isfinite(sigma) and sigma >= 0):
                raise ParameterError(f"--noise {key}: sigma must be >= 0, got {sigma}")
            values[names[key.strip()]] = sigma
        return cls(**values)


@dataclass
class VehicleConfig:
    """Everything one simulated vehicle needs; `swarmlink vehicle` builds it from its options."""

    flavour: modes.Flavour
    endpoint: Endpoint
    system_id: int
    home_ne_m: tuple[float, float] = (0.0, 0.0)
    yaw_rad: float = 0.0
    rate_hz: float = 50.0
    noise: Noise = field(default_factory=Noise)
    seed: int = 0
    distance_sensor: bool = False
    swarm: str | None = None
    zenoh: str | None = None
    truth_rate_hz: float = 20.0
    params: MulticopterParams = field(default_factory=MulticopterParams)  #: "paper" dynamics
    guided: GuidedParams = field(default_factory=GuidedParams)  #: "ardupilot" dynamics
    #: horizontal vehicle model; None: by flavour (ardupilot: "ardupilot", px4: "paper")
    dynamics: DynamicsName | None = None
    signing: MavlinkSigning | None = None  #: MAVLink 2 signing (key, unsigned refused or not)
    #: a second MAVLink port (a ground station's); the vehicle routes between its ports
    gcs_endpoint: Endpoint | None = None

    def __post_init__(self) -> None:
        if self.flavour not in ("ardupilot", "px4"):
            raise ParameterError(f"flavour must be ardupilot or px4, got {self.flavour!r}")
        if not 1 <= self.system_id <= 250:
            raise ParameterError(f"--id must be a system id in 1..250, got {self.system_id}")
        if not (self.rate_hz >= 5 and self.truth_rate_hz > 0):
            raise ParameterError("--rate-hz must be >= 5 and --truth-rate-hz > 0")
        for ep in (self.endpoint, self.gcs_endpoint):
            if ep is not None and ep.kind == "serial":
                raise ParameterError("the simulated vehicle speaks UDP or TCP, not serial")
        if (self.zenoh is None) != (self.swarm is None):
            raise ParameterError("--zenoh and --swarm go together (publishing needs both)")


@dataclass
class _Setpoint:
    """A setpoint already turned into the local frame at the moment it arrived."""

    t_s: float
    vel_ne: np.ndarray | None
    pos_ne: np.ndarray | None
    vz_up: float | None
    yaw_rad: float | None
    yaw_rate: float | None


class SimVehicle:
    """The vehicle's state and its autopilot logic; pure of I/O (time comes in as arguments)."""

    def __init__(self, cfg: VehicleConfig, now_s: float):
        self.cfg = cfg
        self.flavour = cfg.flavour
        self.boot_s = now_s
        name = cfg.dynamics or ("ardupilot" if cfg.flavour == "ardupilot" else "paper")
        self.dynamics = Dynamics(name, paper=cfg.params, guided=cfg.guided)
        self.dynamics.start(np.array(cfg.home_ne_m, dtype=float), np.zeros(2))
        self.height_m = 0.0
        self.vz_up = 0.0
        self.yaw_rad = float(wrap_angle(cfg.yaw_rad))
        self.yaw_rate = 0.0
        self.armed = False
        self.mode = "STABILIZE" if cfg.flavour == "ardupilot" else "AUTO.LOITER"
        self.hold_height_m = 0.0
        self.takeoff_to_m: float | None = None
        self.setpoint: _Setpoint | None = None
        self.last_setpoint_s = -math.inf
        self.ground_since_s = now_s
        self.texts: list[tuple[int, str]] = []  # STATUSTEXTs to send
        self.setpoints_received = 0
        self.setpoints_refused = 0  #: setpoints with a NaN or infinite value in a used field
        self.params: dict[str, float] = dict(DEFAULT_PARAMS[cfg.flavour])

    @property
    def setpoint_timeout_s(self) -> float:
        """Setpoint silence the flavour tolerates (ArduPilot stops, PX4 leaves OFFBOARD)."""
        name = "GUID_TIMEOUT" if self.flavour == "ardupilot" else "COM_OF_LOSS_T"
        return self.params[name]

    @property
    def pos_ne(self) -> np.ndarray:
        return self.dynamics.pos_ne_m

    @property
    def vel_ne(self) -> np.ndarray:
        return self.dynamics.vel_ne_mps

    @property
    def accel_ne(self) -> np.ndarray:
        return self.dynamics.accel_ne_mps2

    # -- status -----------------------------------------------------------------------------

    @property
    def airborne(self) -> bool:
        return self.height_m > 0.05

    @property
    def guided(self) -> bool:
        return self.mode == modes.GUIDED_MODE[self.flavour]

    def custom_mode(self) -> int:
        return modes.custom_mode_of(self.flavour, self.mode)

    def base_mode(self) -> int:
        flags = (
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
        )
        if self.guided or self.mode.startswith("AUTO") or self.mode in ("LAND", "RTL"):
            flags |= mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
        if self.armed:
            flags |= mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        return flags

    def landed_state(self) -> int:
        if not self.airborne:
            return mavlink2.MAV_LANDED_STATE_ON_GROUND
        if self.takeoff_to_m is not None:
            return mavlink2.MAV_LANDED_STATE_TAKEOFF
        if self.mode in ("LAND", "AUTO.LAND"):
            return mavlink2.MAV_LANDED_STATE_LANDING
        return mavlink2.MAV_LANDED_STATE_IN_AIR

    def _text(self, text: str, severity: int = mavlink2.MAV_SEVERITY_INFO) -> None:
        self.texts.append((severity, text))
        log.info("vehicle %d: %s", self.cfg.system_id, text)

    # -- commands ---------------------------------------------------------------------------

    def set_mode(self, name: str, now_s: float) -> int:
        """Switch mode if this flavour allows it now; the MAV_RESULT."""
        if name == self.mode:
            return ACCEPTED
        if name == "OFFBOARD" and now_s - self.last_setpoint_s > self.setpoint_timeout_s:
            self._text("Switching to Offboard rejected: no setpoints", mavlink2.MAV_SEVERITY_ERROR)
            return TEMPORARILY_REJECTED
        if name in ("AUTO.TAKEOFF",) and not self.armed:
            return DENIED
        self.mode = name
        self.takeoff_to_m = None
        if name == "GUIDED":
            self.setpoint = None  # ArduPilot enters GUIDED hovering; PX4 flies its buffered one
        self.hold_height_m = self.height_m
        self._text(f"Mode {name}")
        return ACCEPTED

    def arm(self, arm: bool, force: bool, now_s: float) -> int:
        if arm:
            if self.armed:
                return ACCEPTED
            if self.mode not in ARM_MODES[self.flavour] and not force:
                self._text(f"Arm: mode {self.mode} not armable", mavlink2.MAV_SEVERITY_CRITICAL)
                return FAILED
            self.armed = True
            self.ground_since_s = now_s
            self.hold_height_m = self.height_m
            self._text("Arming motors")
            return ACCEPTED
        if not self.armed:
            return ACCEPTED
        if self.airborne and not force:
            self._text("Disarm rejected: in the air", mavlink2.MAV_SEVERITY_CRITICAL)
            return DENIED
        self._disarm()
        return ACCEPTED

    def _disarm(self) -> None:
        self.armed = False
        self.takeoff_to_m = None
        self.setpoint = None
        self._text("Disarming motors")

    def takeoff(self, param7: float) -> int:
        if not self.armed:
            return DENIED if self.flavour == "px4" else FAILED
        if self.flavour == "ardupilot":
            if not self.guided or self.airborne:
                return FAILED
            height = param7
        else:
            default = self.params["MIS_TAKEOFF_ALT"]
            height = default if not math.isfinite(param7) else param7 - ORIGIN_ALT_AMSL_M
            self.mode = "AUTO.TAKEOFF"
        if not (math.isfinite(height) and 0.5 <= height <= 100):
            return DENIED
        self.takeoff_to_m = float(height)
        self.hold_height_m = float(height)
        self._text(f"Takeoff to {height:.1f} m")
        return ACCEPTED

    def setpoint_local_ned(self, msg: Any, now_s: float) -> None:
        """SET_POSITION_TARGET_LOCAL_NED: store it in the local frame (body frames rotated now)."""
        mask, frame = msg.type_mask, msg.coordinate_frame
        if frame not in (
            mavlink2.MAV_FRAME_LOCAL_NED,
            mavlink2.MAV_FRAME_BODY_NED,
            mavlink2.MAV_FRAME_BODY_OFFSET_NED,
            mavlink2.MAV_FRAME_LOCAL_OFFSET_NED,
        ):
            return
        body = frame in (mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED)
        vel = pos = None
        vz = None
        if not mask & _MASK_VEL:
            v = np.array([msg.vx, msg.vy], dtype=float)
            vel = body_to_ne(v, self.yaw_rad) if body else v
            vz = -float(msg.vz)
        if not mask & _MASK_POS:
            p = np.array([msg.x, msg.y], dtype=float)
            if frame == mavlink2.MAV_FRAME_BODY_OFFSET_NED:
                pos = self.pos_ne + body_to_ne(p, self.yaw_rad)
            elif frame == mavlink2.MAV_FRAME_LOCAL_OFFSET_NED:
                pos = self.pos_ne + p
            else:
                pos = p
        yaw = None if mask & _MASK_YAW else float(msg.yaw)
        if yaw is not None and body:
            yaw = float(wrap_angle(self.yaw_rad + yaw))
        rate = None if mask & _MASK_YAW_RATE else float(msg.yaw_rate)
        targets = [x for x in (vel, pos) if x is not None]
        used = [*targets, *(x for x in (vz, yaw, rate) if x is not None)]
        if not targets:
            return
        if not all(np.all(np.isfinite(x)) for x in used):  # NaN / inf: refused, never flown
            self.setpoints_refused += 1
            return
        self.setpoints_received += 1
        self.last_setpoint_s = now_s
        if self.guided and self.flavour == "ardupilot" and self.takeoff_to_m is not None:
            # ArduPilot: a setpoint in GUIDED replaces the take-off under way (a vehicle armed
            # on the ground and fed zero-vz setpoints stays there and disarms after 10 s)
            self.takeoff_to_m = None
            self.hold_height_m = self.height_m
            self._text("Takeoff overridden by a setpoint", mavlink2.MAV_SEVERITY_WARNING)
        if self.guided or self.flavour == "px4":  # PX4 buffers them even outside OFFBOARD
            self.setpoint = _Setpoint(now_s, vel, pos, vz, yaw, rate)

    # -- physics ----------------------------------------------------------------------------

    def step(self, now_s: float, dt_s: float) -> None:
        """Advance the flight logic and the dynamics by `dt_s`."""
        self._timeouts(now_s)
        cmd_ne, vz_cmd, yaw_target, yaw_rate = self._commands(now_s)
        if not self.airborne and vz_cmd <= 0:
            cmd_ne = np.zeros(2)
            self.dynamics.stop()
        self.dynamics.advance(cmd_ne, dt_s)
        gain = 1.0 - math.exp(-dt_s / TAU_VERTICAL_S)
        self.vz_up += (vz_cmd - self.vz_up) * gain
        self.height_m += self.vz_up * dt_s
        if self.height_m <= 0.0:
            self.height_m, self.vz_up = 0.0, max(0.0, self.vz_up)
        self._turn(yaw_target, yaw_rate, dt_s)
        self._ground_logic(now_s)

    def _timeouts(self, now_s: float) -> None:
        silent = now_s - self.last_setpoint_s > self.setpoint_timeout_s
        if self.flavour == "px4":  # PX4 leaves OFFBOARD when the stream stops
            if self.mode == "OFFBOARD" and silent:
                self.mode = "AUTO.LOITER"
                self.setpoint = None
                self.hold_height_m = self.height_m
                self._text("Offboard lost: holding", mavlink2.MAV_SEVERITY_WARNING)
            return
        if self.setpoint is not None and silent:  # ArduPilot GUIDED stops, stays in GUIDED
            self.setpoint = None
            if not self.guided:  # a setpoint left over from GUIDED: nothing to stop
                return
            self.hold_height_m = self.height_m
            self._text(
                "Guided: velocity command timed out, stopping", mavlink2.MAV_SEVERITY_WARNING
            )

    def _commands(self, now_s: float) -> tuple[np.ndarray, float, float | None, float | None]:
        """Horizontal velocity, climb rate, yaw target and yaw rate the autopilot flies now."""
        zero = np.zeros(2)
        if not self.armed:
            return zero, (-5.0 if self.airborne else 0.0), None, None
        if self.mode in ("LAND", "AUTO.LAND"):
            return zero, -max(0.3, min(LAND_MPS, self.height_m)), None, None
        if self.takeoff_to_m is not None:
            err = self.takeoff_to_m - self.height_m
            if abs(err) < 0.05:
                self.takeoff_to_m = None
                if self.flavour == "px4":
                    self.mode = "AUTO.LOITER"
            return zero, float(np.clip(1.2 * err, -CLIMB_MPS, CLIMB_MPS)), None, None
        hold_vz = float(np.clip(1.2 * (self.hold_height_m - self.height_m), -CLIMB_MPS, CLIMB_MPS))
        sp = self.setpoint
        if sp is None or not self.guided:
            return zero, hold_vz, None, None
        cmd = zero
        if sp.pos_ne is not None:
            err_ne = sp.pos_ne - self.pos_ne
            cmd = err_ne * min(1.0, self.cfg.params.max_speed_mps / max(np.hypot(*err_ne), 1e-9))
        if sp.vel_ne is not None:
            cmd = cmd + sp.vel_ne
        vz = hold_vz
        if sp.vz_up is not None:
            vz = float(np.clip(sp.vz_up, -CLIMB_MPS, CLIMB_MPS))
            self.hold_height_m = self.height_m
        yaw = sp.yaw_rad
        if yaw is None and sp.yaw_rate is None and self.flavour == "ardupilot":
            if float(np.hypot(*cmd)) > 0.5:  # ArduPilot faces where it goes when yaw is ignored
                yaw = math.atan2(cmd[1], cmd[0])
        return cmd, vz, yaw, sp.yaw_rate

    def _turn(self, yaw_target: float | None, yaw_rate: float | None, dt_s: float) -> None:
        if not self.airborne:
            self.yaw_rate = 0.0
            return
        if yaw_target is not None:
            err = float(wrap_angle(yaw_target - self.yaw_rad))
            rate = float(np.clip(2.0 * err, -YAW_RATE_RADPS, YAW_RATE_RADPS))
        elif yaw_rate is not None:
            rate = float(np.clip(yaw_rate, -YAW_RATE_RADPS, YAW_RATE_RADPS))
        else:
            rate = 0.0
        self.yaw_rate = rate
        self.yaw_rad = float(wrap_angle(self.yaw_rad + rate * dt_s))

    def _ground_logic(self, now_s: float) -> None:
        if self.airborne or self.takeoff_to_m is not None or self.vz_up > 0.05:
            self.ground_since_s = now_s
            return
        if not self.armed:
            return
        if self.mode in ("LAND", "AUTO.LAND"):
            self._text("Landed")
            self._disarm()
        elif now_s - self.ground_since_s > AUTO_DISARM_S:
            self._text("Auto-disarm: not taken off")
            self._disarm()
