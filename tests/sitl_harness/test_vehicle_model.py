"""The simulated autopilot's logic (vehicle_model) on a simulated clock: modes, timeouts, frames."""

from __future__ import annotations

import math
from types import SimpleNamespace

import numpy as np
import pytest

from companion.autopilot.codec import mavlink2
from companion.autopilot.connection import parse_endpoint
from sitl_harness.errors import ParameterError
from sitl_harness.vehicle_model import Noise, SimVehicle, VehicleConfig

DT = 0.04
MASK_VEL_YAW = 2503
MASK_VEL = 3527


def _vehicle(flavour: str, yaw_deg: float = 0.0) -> SimVehicle:
    cfg = VehicleConfig(flavour, parse_endpoint("udpin:127.0.0.1:1"), 1, (3.0, 4.0),
                        math.radians(yaw_deg))  # fmt: skip
    return SimVehicle(cfg, 0.0)


def _fly(v: SimVehicle, t0: float, seconds: float) -> float:
    t = t0
    for _ in range(round(seconds / DT)):
        t += DT
        v.step(t, DT)
    return t


def _sp(vn: float, ve: float, frame: int = 1, mask: int = MASK_VEL_YAW, yaw: float = 0.0):
    return SimpleNamespace(type_mask=mask, coordinate_frame=frame, x=0, y=0, z=0, vx=vn, vy=ve,
                           vz=0.0, yaw=yaw, yaw_rate=0.0)  # fmt: skip


def _airborne(flavour: str, yaw_deg: float = 0.0) -> tuple[SimVehicle, float]:
    v = _vehicle(flavour, yaw_deg)
    t = 0.0
    if flavour == "ardupilot":
        assert v.set_mode("GUIDED", t) == 0
    assert v.arm(True, False, t) == 0
    assert v.takeoff(2.0 if flavour == "ardupilot" else 45.0 + 2.0) == 0
    t = _fly(v, t, 6.0)
    assert v.height_m == pytest.approx(2.0, abs=0.06)
    if flavour == "px4":
        assert v.mode == "AUTO.LOITER"
        assert v.set_mode("OFFBOARD", t) == 1  # rejected: no setpoints streaming yet
        v.setpoint_local_ned(_sp(0, 0), t)
        assert v.set_mode("OFFBOARD", t) == 0
    return v, t


def test_ardupilot_guided_velocity_is_followed_then_stops_3s_after_the_last_setpoint() -> None:
    v, t = _airborne("ardupilot")
    for _ in range(50):  # 2 s of 1 m/s north at 25 Hz setpoints
        v.setpoint_local_ned(_sp(1.0, 0.0), t)
        t = _fly(v, t, DT)
    # ArduPilot SITL itself reads 0.955 m/s 2 s into a 1 m/s step (its dynamics are fitted)
    assert v.vel_ne == pytest.approx([1.0, 0.0], abs=0.05)
    t = _fly(v, t, 2.8)  # still inside the 3 s timeout: keeps going
    assert v.vel_ne[0] > 0.95
    t = _fly(v, t, 2.5)
    assert np.hypot(*v.vel_ne) < 0.05 and v.mode == "GUIDED"
    assert any("timed out" in text for _, text in v.texts)


def test_px4_leaves_offboard_1s_after_the_stream_stops() -> None:
    v, t = _airborne("px4")
    for _ in range(50):
        v.setpoint_local_ned(_sp(0.0, -1.0), t)
        t = _fly(v, t, DT)
    assert v.mode == "OFFBOARD" and v.vel_ne[1] < -0.9
    t = _fly(v, t, 0.9)
    assert v.mode == "OFFBOARD"
    t = _fly(v, t, 0.3)
    assert v.mode == "AUTO.LOITER"
    _fly(v, t, 2.0)
    assert np.hypot(*v.vel_ne) < 0.05


@pytest.mark.parametrize("frame", [mavlink2.MAV_FRAME_BODY_NED, mavlink2.MAV_FRAME_BODY_OFFSET_NED])
def test_body_frame_velocity_is_rotated_by_the_heading(frame: int) -> None:
    v, t = _airborne("ardupilot", yaw_deg=90.0)  # facing east
    for _ in range(75):
        v.setpoint_local_ned(_sp(1.0, 0.0, frame=frame, yaw=0.0), t)  # forward, yaw offset 0
        t = _fly(v, t, DT)
    assert v.vel_ne == pytest.approx([0.0, 1.0], abs=0.03)
    assert v.yaw_rad == pytest.approx(math.pi / 2, abs=0.02)


def test_local_ned_yaw_is_held_and_ardupilot_faces_travel_when_yaw_ignored() -> None:
    v, t = _airborne("ardupilot")
    for _ in range(100):
        v.setpoint_local_ned(_sp(0.0, 1.0, yaw=0.3), t)
        t = _fly(v, t, DT)
    assert v.yaw_rad == pytest.approx(0.3, abs=0.01)
    for _ in range(100):
        v.setpoint_local_ned(_sp(0.0, 1.0, mask=MASK_VEL), t)
        t = _fly(v, t, DT)
    assert v.yaw_rad == pytest.approx(math.pi / 2, abs=0.02)


def test_ardupilot_takeoff_needs_guided_and_armed_and_land_disarms() -> None:
    v = _vehicle("ardupilot")
    assert v.takeoff(2.0) == 4  # FAILED: not armed
    assert v.arm(True, False, 0.0) == 0
    assert v.takeoff(2.0) == 4  # FAILED: STABILIZE
    assert v.set_mode("LAND", 0.0) == 0 and v.arm(False, False, 0.0) == 0
    assert v.arm(True, False, 0.0) == 4  # LAND is not armable
    v, t = _airborne("ardupilot")
    assert v.arm(False, False, t) == 2  # no disarm in the air
    assert v.set_mode("LAND", t) == 0
    _fly(v, t, 8.0)
    assert v.height_m == 0.0 and not v.armed


def test_disarms_itself_10s_after_arming_without_take_off() -> None:
    v = _vehicle("px4")
    assert v.arm(True, False, 0.0) == 0
    t = _fly(v, 0.0, 9.0)
    assert v.armed
    _fly(v, t, 1.5)
    assert not v.armed


def test_ground_ignores_horizontal_setpoints_and_guided_climbs_with_vz() -> None:
    v = _vehicle("px4")
    v.setpoint_local_ned(_sp(1.0, 0.0), 0.0)
    assert v.set_mode("OFFBOARD", 0.0) == 0 and v.arm(True, False, 0.0) == 0
    t = _fly(v, 0.0, 0.5)
    assert v.pos_ne == pytest.approx([3.0, 4.0])  # on the ground, vz = 0: no sliding
    up = _sp(0.0, 0.0)
    up.vz = -1.0  # NED: climb
    for _ in range(100):
        v.setpoint_local_ned(up, t)
        t = _fly(v, t, DT)
    assert v.height_m > 1.0


@pytest.mark.parametrize(
    ("text", "words"),
    [("vel=x", "not a number"), ("speed=1", "KEY=SIGMA"), ("pos=-1", ">= 0")],
)
def test_bad_noise_options_are_named(text: str, words: str) -> None:
    with pytest.raises(ParameterError, match=words):
        Noise.parse(text)
    assert Noise.parse("vel=0.1, yaw=0.02") == Noise(vel_mps=0.1, yaw_rad=0.02)


def test_bad_config_is_refused() -> None:
    ep = parse_endpoint("udpin:127.0.0.1:1")
    with pytest.raises(ParameterError, match="system id"):
        VehicleConfig("px4", ep, 0)
    with pytest.raises(ParameterError, match="go together"):
        VehicleConfig("px4", ep, 1, zenoh="tcp/127.0.0.1:7447")
    with pytest.raises(ParameterError, match="serial"):
        VehicleConfig("px4", parse_endpoint("/dev/ttyUSB0"), 1)


def test_px4_leaves_offboard_even_if_the_stream_stops_right_after_the_switch() -> None:
    v = _vehicle("px4")
    v.setpoint_local_ned(_sp(0.0, 0.0), 0.0)
    assert v.set_mode("OFFBOARD", 0.1) == 0
    _fly(v, 0.1, 1.2)
    assert v.mode == "AUTO.LOITER"


def test_setpoint_timeouts_follow_the_flavours_parameters() -> None:
    v, t = _airborne("ardupilot")
    v.params["GUID_TIMEOUT"] = 1.0
    v.setpoint_local_ned(_sp(1.0, 0.0), t)
    t = _fly(v, t, 0.8)
    assert v.setpoint is not None
    _fly(v, t, 0.4)
    assert v.setpoint is None and v.mode == "GUIDED"


def test_flavours_fly_their_own_dynamics() -> None:
    # ArduPilot: the model fitted to ArduPilot SITL (a dead time, then a slower rise); PX4 keeps
    # the first-order lag; either may be chosen explicitly
    ardu, t_a = _airborne("ardupilot")
    px4, t_p = _airborne("px4")
    assert ardu.dynamics.name == "ardupilot" and px4.dynamics.name == "paper"
    for _ in range(4):  # 0.16 s of a 1 m/s north setpoint
        ardu.setpoint_local_ned(_sp(1.0, 0.0), t_a)
        px4.setpoint_local_ned(_sp(1.0, 0.0), t_p)
        t_a, t_p = _fly(ardu, t_a, DT), _fly(px4, t_p, DT)
    assert ardu.vel_ne[0] < 0.05 < 0.2 < px4.vel_ne[0]
    cfg = VehicleConfig("px4", parse_endpoint("udpin:127.0.0.1:1"), 1, dynamics="ardupilot")
    assert SimVehicle(cfg, 0.0).dynamics.name == "ardupilot"
