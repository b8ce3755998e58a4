"""The pymavlink backend against `swarmlink vehicle` (ArduPilot and PX4 flavours), a real process.

Real MAVLink 2 over loopback UDP/TCP; the vehicle is a real child process. What is checked: it
locks on to the vehicle and adopts its system id, arms, takes off and ends in the guided mode,
flies the setpoints it is given, stops a stale setpoint stream by itself, hands back in the
position-hold mode, reports refusals with the autopilot's result, and notices a vanished vehicle
(a link-down sample) and a new one (fresh state, never the old one again).
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import os
import socket
import threading
import time

import pytest

from companion.autopilot import open_autopilot
from companion.autopilot.errors import AutopilotTimeout, CommandRejected, LinkLostError
from companion.autopilot.mavlink import MavlinkAutopilot
from tests.conftest import free_port
from tests.support.vehicle_process import running_vehicle


async def _until(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        assert time.monotonic() < deadline, f"timed out after {timeout_s} s waiting for {what}"
        await asyncio.sleep(0.02)


async def test_arducopter_arm_takeoff_fly_and_hand_back() -> None:
    port = free_port(socket.SOCK_DGRAM)
    with running_vehicle("ardupilot", f"udpin:127.0.0.1:{port}", 7, "--home", "3,-1"):
        ap = open_autopilot(f"udpout:127.0.0.1:{port}", origin_ne_m=(10.0, 0.0))
        assert isinstance(ap, MavlinkAutopilot)
        async with ap:
            state = await ap.wait_ready(20.0)
            assert (ap.target_system, ap.flavour) == (7, "ardupilot")
            assert ap._codec.system == 7  # the companion shares its autopilot's system id
            assert state.link_ok and not state.armed and state.mode == "STABILIZE"
            # the arena origin is added to the vehicle's local frame
            assert state.own.north_m == pytest.approx(13.0, abs=0.05)
            assert state.own.east_m == pytest.approx(-1.0, abs=0.05)
            with pytest.raises(CommandRejected, match="NAV_TAKEOFF.*GUIDED and armed"):
                await ap.takeoff(1.0)  # not armed
            await ap.set_guided()
            await ap.arm()
            await ap.takeoff(1.5)
            assert ap.mode == "GUIDED" and ap.armed and ap.latest.own.height_m > 1.4
            north0 = ap.latest.own.north_m
            for _ in range(30):  # 3 s at 10 Hz: 1 m/s north, heading held
                await ap.send_velocity_ne(1.0, 0.0, 0.0)
                await asyncio.sleep(0.1)
            assert ap.latest.vn_mps == pytest.approx(1.0, abs=0.15)
            assert ap.latest.own.north_m - north0 > 1.5
            # the caller goes silent: after setpoint_hold_s one zero setpoint, then nothing
            sent = ap.setpoints_sent
            await _until(lambda: abs(ap.latest.vn_mps) < 0.05, 10.0, "the brake")
            stopped = ap.setpoints_sent
            assert stopped > sent
            await asyncio.sleep(0.5)
            assert ap.setpoints_sent == stopped
            await ap.hold()
            assert ap.mode == "LOITER" and ap.latest.mode == "LOITER"


async def test_px4_takeoff_ends_in_offboard_hovering() -> None:
    port = free_port(socket.SOCK_STREAM)
    with running_vehicle("px4", f"tcpin:127.0.0.1:{port}", 2):
        async with open_autopilot(f"tcp:127.0.0.1:{port}") as ap:
            await ap.wait_ready(20.0)
            assert ap.flavour == "px4" and ap.mode == "AUTO.LOITER"
            await ap.arm()
            await ap.takeoff(1.0)
            # PX4 takes off in AUTO.TAKEOFF; the backend ends it in OFFBOARD, streaming a hover
            assert ap.mode == "OFFBOARD" and ap.latest.guided
            sent = ap.setpoints_sent
            await asyncio.sleep(0.5)
            assert ap.setpoints_sent > sent  # the hover is held (PX4 leaves OFFBOARD without)
            for _ in range(20):  # 2 s east at 0.5 m/s
                await ap.send_velocity_ne(0.0, 0.5, 0.0)
                await asyncio.sleep(0.1)
            assert ap.latest.ve_mps == pytest.approx(0.5, abs=0.1) and ap.mode == "OFFBOARD"
            await ap.land()
            await _until(lambda: ap.mode == "AUTO.LAND", 5.0, "AUTO.LAND")


async def test_a_vanished_vehicle_is_noticed_and_a_new_one_reports_afresh() -> None:
    port = free_port(socket.SOCK_DGRAM)
    async with open_autopilot(f"udpout:127.0.0.1:{port}", link_timeout_s=0.3) as ap:
        no_hb = f"no autopilot heartbeat on udpout:127.0.0.1:{port}"
        with pytest.raises(AutopilotTimeout, match=no_hb):
            await ap.wait_ready(0.5)
        states = ap.states()
        with running_vehicle("ardupilot", f"udpin:127.0.0.1:{port}", 1, "--home", "1,1") as v:
            await ap.wait_ready(20.0)
            await ap.set_guided()
            await ap.arm()
            first = ap.latest
            v.kill()
            down = await asyncio.wait_for(_first_down(states), 5.0)
            assert not ap.link_ok and down.own == ap.latest.own
            assert down.t_s - first.t_s >= 0.0
            with pytest.raises(LinkLostError, match="down"):
                await ap.send_velocity_ne(0.1, 0.0, 0.0)
            with pytest.raises(LinkLostError):
                await ap.arm()
        lost_at = ap._clock()
        with running_vehicle("ardupilot", f"udpin:127.0.0.1:{port}", 1, "--home", "5,5"):
            back = await ap.wait_ready(20.0)
            # the new vehicle's own fresh state: disarmed, where it is now, not the old one
            assert back.link_ok and back.t_s > lost_at and not back.armed
            assert back.own.north_m == pytest.approx(5.0, abs=0.05)
            assert ap.links_lost == 1
        await states.aclose()


async def _first_down(states):
    """The first link-down sample of a states() stream."""
    async for s in states:
        if not s.link_ok:
            return s
    raise AssertionError("the state stream ended")


def test_setpoint_speed_limit_and_rate_come_from_the_options() -> None:
    ap = MavlinkAutopilot("udpout:127.0.0.1:9", max_speed_mps=1.0, setpoint_rate_hz=5.0)
    assert ap.setpoint_rate_hz == 5.0 and ap.max_speed_mps == 1.0
    assert not math.isfinite(ap._setpoint_t)  # nothing commanded yet


class BootingAutopilot:
    """An ArduPilot as it boots: 1 Hz heartbeats, nothing else (a real MAVLink peer on UDP)."""

    def __init__(self, port: int) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.m = mavutil.mavlink
        self.conn = mavutil.mavlink_connection(
            f"udpin:127.0.0.1:{port}", source_system=1, source_component=1
        )
        self.beating = threading.Event()
        self.beating.set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            self.conn.recv_match(blocking=True, timeout=0.05)  # learns the client's address
            if self.beating.is_set() and time.monotonic() >= next_hb:
                with contextlib.suppress(Exception):  # udpin: nobody to send to yet
                    self.conn.mav.heartbeat_send(
                        self.m.MAV_TYPE_QUADROTOR, self.m.MAV_AUTOPILOT_ARDUPILOTMEGA, 0, 0, 3
                    )
                next_hb = time.monotonic() + 1.0

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.conn.close()


async def test_a_booting_autopilot_does_not_flap_the_link_and_its_position_wait_says_so() -> None:
    port = free_port(socket.SOCK_DGRAM)
    boot = BootingAutopilot(port)
    try:
        async with open_autopilot(f"udpout:127.0.0.1:{port}", link_timeout_s=0.5) as ap:
            with pytest.raises(AutopilotTimeout, match="answers .heartbeats. but reported no pos"):
                await ap.wait_ready(10.0, state_timeout_s=3.5)
            # 1 Hz heartbeats and no streams for > 3.5 s: never counted as a lost link
            assert ap.link_ok and ap.links_lost == 0
            boot.beating.clear()
            await ap.wait_link(False, 6.0)  # silent: lost after the boot limit (3 s), not 0.5
            assert ap.links_lost == 1
    finally:
        boot.close()


async def _turn(ap, yaw_rad: float, duration_s: float) -> list:
    """Stream a hover setpoint holding `yaw_rad` (10 Hz) for `duration_s`; own states seen."""
    seen, t_end, next_send = [], time.monotonic() + duration_s, 0.0
    while time.monotonic() < t_end:
        if time.monotonic() >= next_send:
            await ap.send_velocity_ne(0.0, 0.0, yaw_rad)
            next_send = time.monotonic() + 0.1
        own = ap.latest.own
        if not seen or own.t_s != seen[-1].t_s:
            seen.append(own)
        await asyncio.sleep(0.01)
    return seen


async def test_the_vehicles_yaw_rate_reaches_the_own_state() -> None:
    from sitl_harness.vehicle_model import YAW_RATE_RADPS

    port = free_port(socket.SOCK_DGRAM)
    with running_vehicle("ardupilot", f"udpin:127.0.0.1:{port}", 3):
        async with open_autopilot(f"udpout:127.0.0.1:{port}") as ap:
            await ap.wait_ready(20.0)
            await ap.set_guided()
            await ap.arm()
            await ap.takeoff(1.0)
            held = await _turn(ap, 0.0, 1.0)
            assert all(abs(s.yaw_rate_radps) < 1e-3 for s in held)  # heading held: no rate
            # a new heading 2.5 rad away: the vehicle turns at its 90 deg/s limit, then settles
            left = await _turn(ap, 2.5, 3.0)
            right = await _turn(ap, 0.5, 3.0)
    for turn, sign in ((left, 1.0), (right, -1.0)):
        rates = [s.yaw_rate_radps for s in turn]
        assert sign * max(rates, key=abs) == pytest.approx(YAW_RATE_RADPS, abs=0.02)
        assert abs(rates[-1]) < 0.05  # arrived
        # the reported rate is the yaw's rate of change (the telemetry's own timing)
        fast = [s for s in turn if abs(s.yaw_rate_radps) > 0.9 * YAW_RATE_RADPS]
        assert len(fast) >= 5, rates
        a, b = fast[0], fast[-1]
        slope = (b.yaw_rad - a.yaw_rad) / (b.t_s - a.t_s)
        assert slope == pytest.approx(sign * YAW_RATE_RADPS, rel=0.25), (slope, len(fast))
