"""MAVSDK 4 against `swarmlink vehicle --flavour px4` in another process: plain, and our backend."""

from __future__ import annotations

import asyncio
import math
import socket

import pytest

from companion.autopilot import open_autopilot
from companion.autopilot.errors import LinkLostError
from tests.conftest import free_port
from tests.conftest import until as _until
from tests.support.vehicle_process import running_vehicle

mavsdk_asyncio = pytest.importorskip("mavsdk.asyncio")

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import FlightMode, TelemetryAsync  # noqa: E402
from mavsdk.plugins.offboard import VelocityNedYaw  # noqa: E402


async def _first(stream, condition, timeout_s: float, what: str):
    """The first item of an async stream that satisfies `condition`."""

    async def scan():
        async for item in stream:
            if condition(item):
                return item

    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except TimeoutError:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}") from None


async def test_mavsdk_connects_arms_takes_off_flies_offboard_and_stops() -> None:
    port = free_port(socket.SOCK_DGRAM)
    with running_vehicle("px4", f"udpin:127.0.0.1:{port}", 1, "--home", "4,-3"):
        cfg = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        async with Mavsdk(cfg) as mavsdk:
            await mavsdk.add_any_connection(f"udpout://127.0.0.1:{port}")
            system = await mavsdk.first_autopilot(timeout_s=20)
            assert system is not None
            tel, action, offboard = (
                TelemetryAsync(system),
                ActionAsync(system),
                OffboardAsync(system),
            )
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 10, "HOLD")
            await action.set_takeoff_altitude(1.5)  # PARAM_SET MIS_TAKEOFF_ALT
            assert await action.get_takeoff_altitude() == pytest.approx(1.5)
            await action.arm()
            await _first(tel.subscribe_armed(), bool, 10, "armed")
            await action.takeoff()
            await _first(tel.subscribe_position(), lambda p: p.relative_altitude_m > 1.4, 20,
                         "take-off to 1.5 m")  # fmt: skip
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 90.0))
            await offboard.start()
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.OFFBOARD, 10,
                         "OFFBOARD")  # fmt: skip
            pv = await _first(tel.subscribe_position_velocity_ned(),
                              lambda pv: pv.velocity.east_m_s > 0.95, 20, "1 m/s east")  # fmt: skip
            assert pv.velocity.north_m_s == pytest.approx(0.0, abs=0.05)
            assert pv.position.north_m == pytest.approx(4.0, abs=0.05)  # the shared arena frame
            await _first(tel.subscribe_heading(), lambda h: abs(h.heading_deg - 90) < 2, 10,
                         "heading east")  # fmt: skip
            await offboard.stop()
            await _first(tel.subscribe_flight_mode(), lambda m: m == FlightMode.HOLD, 10,
                         "HOLD after offboard")  # fmt: skip
            await _first(tel.subscribe_position_velocity_ned(),
                         lambda pv: math.hypot(pv.velocity.north_m_s, pv.velocity.east_m_s) < 0.05,
                         10, "a stop in HOLD")  # fmt: skip


async def test_mavsdk_backend_flies_stops_commanding_and_survives_a_vehicle_restart() -> None:
    port = free_port(socket.SOCK_DGRAM)
    endpoint = f"udpin:127.0.0.1:{port}"
    async with open_autopilot(f"udpout://127.0.0.1:{port}", backend="mavsdk",
                              link_timeout_s=1.0, setpoint_hold_s=0.5) as ap:  # fmt: skip
        with running_vehicle("px4", endpoint, 2, "--home", "1,2") as first:
            state = await ap.wait_ready(20.0)
            assert (state.own.north_m, state.own.east_m) == pytest.approx((1, 2), abs=0.01)
            assert state.flavour == "px4" and not state.armed
            await ap.arm()
            await ap.takeoff(1.0)
            assert ap.latest.guided and ap.latest.mode == "OFFBOARD"
            rates = []
            for _ in range(300):
                await ap.send_velocity_ne(1.0, 0.0, math.radians(-45))
                s = ap.latest
                rates.append(s.own.yaw_rate_radps)
                if s.vn_mps > 0.95 and abs(s.own.yaw_rad - math.radians(-45)) < 0.02:
                    break
                await asyncio.sleep(0.05)
            # the turn to -45 degrees shows in the attitude's angular velocity (body yaw rate)
            assert all(math.isfinite(r) for r in rates) and min(rates) < -0.3, rates
            s = ap.latest
            assert s.vn_mps > 0.95 and s.own.yaw_rad == pytest.approx(math.radians(-45), abs=0.02)
            # body frame: flying north while facing north-west -> forward and right components
            assert s.own.vx_body_mps == pytest.approx(s.vn_mps * math.cos(math.pi / 4), abs=0.02)
            assert s.own.vy_body_mps == pytest.approx(s.vn_mps * math.sin(math.pi / 4), abs=0.02)
            # stop refreshing: the backend brakes and leaves offboard (PX4 holds)
            await _until(lambda: ap.latest.mode == "AUTO.LOITER", 10, "HOLD once setpoints stop")
            await _until(lambda: abs(ap.latest.vn_mps) < 0.05, 10, "the vehicle to stop")
            first.kill()
            await ap.wait_link(False, 10.0)
        with pytest.raises(LinkLostError):
            await ap.send_velocity_ne(0.0, 0.0, 0.0)
        with running_vehicle("px4", endpoint, 2, "--home", "7,8"):
            await ap.wait_link(True, 30.0)
            await _until(lambda: ap.latest.link_ok and abs(ap.latest.own.north_m - 7) < 0.01,
                         30.0, "state from the new vehicle")  # fmt: skip
            assert ap.links_lost >= 1
            await ap.arm()  # commands reach the new vehicle
            assert ap.latest.armed
