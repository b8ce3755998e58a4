"""The ground asks each vehicle for its streams (as QGC and MAVProxy do) and lists vehicles only.

ArduPilot sends a port only what was requested there; the built-in vehicle now does the same,
so these are checked against it over real MAVLink, and the request timing as a pure unit.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket

os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from ground.app import Ground  # noqa: E402
from ground.endpoints import parse_endpoint  # noqa: E402
from ground.streams import StreamRequests  # noqa: E402
from ground.view import SwarmView, is_autopilot_heartbeat  # noqa: E402
from sitl_harness.vehicle import VehicleServer  # noqa: E402
from sitl_harness.vehicle_model import VehicleConfig  # noqa: E402
from tests.conftest import free_port  # noqa: E402


def _heartbeat(sysid: int, compid: int, mav_type: int, autopilot: int) -> mavlink2.MAVLink_message:
    enc = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
    msg = enc.heartbeat_encode(mav_type, autopilot, 0, 0, 3)
    msg.pack(enc)  # sets the source ids as a received message has them
    return msg


def test_requests_when_found_when_back_and_while_positions_are_missing() -> None:
    req = StreamRequests(stale_s=3.0, retry_s=5.0)
    nan = math.nan
    assert req.due(1, 0.0, nan, nan, back=False)  # found: ask at once
    assert not req.due(1, 1.0, nan, nan, back=False)  # asked a second ago
    assert req.due(1, 5.0, nan, nan, back=False)  # still nothing after retry_s: ask again
    assert not req.due(1, 11.0, 10.5, 10.9, back=False)  # fresh position and attitude
    assert req.due(1, 11.5, 10.5, 10.9, back=True)  # lost and back (a reboot forgets requests)
    assert not req.due(1, 14.0, 13.9, 13.9, back=False)
    assert req.due(1, 30.0, 14.0, 29.0, back=False)  # position stale for 16 s: ask again
    assert req.due(2, 30.0, nan, nan, back=False)  # every system on its own
    assert dict(req.intervals_us())[32] == 1e5  # LOCAL_POSITION_NED at 10 Hz


def test_only_an_autopilot_heartbeat_makes_a_vehicle() -> None:
    view = SwarmView()
    helper = _heartbeat(250, 25, 18, 8)  # a harness helper: onboard controller, no autopilot
    companion_first = _heartbeat(3, 191, 18, 8)  # a companion heard before its autopilot
    gcs = _heartbeat(200, 190, 6, 8)
    for msg in (helper, companion_first, gcs):
        assert not is_autopilot_heartbeat(msg)
        view.handle(msg, "ep", 0.0)
    assert view.vehicles == {}
    view.handle(_heartbeat(3, 1, 2, 3), "ep", 1.0)  # ArduPilot quadrotor
    view.handle(companion_first, "ep", 1.1)
    assert list(view.vehicles) == [3] and view.companions() == [3]


async def test_the_ground_gets_positions_only_by_asking_for_them_on_its_port() -> None:
    """The built-in vehicle streams to its GCS port only what was asked there (as ArduPilot)."""
    port, gcs_port = free_port(socket.SOCK_STREAM), free_port(socket.SOCK_STREAM)
    cfg = VehicleConfig(
        system_id=4,
        endpoint=parse_vehicle(f"tcpin:127.0.0.1:{port}"),
        gcs_endpoint=parse_vehicle(f"tcpin:127.0.0.1:{gcs_port}"),
        flavour="ardupilot",
    )
    server = VehicleServer(cfg)
    stop = asyncio.Event()
    task = asyncio.create_task(server.run(stop))

    async def step_until(ground: Ground, done, timeout_s: float) -> bool:
        for _ in range(int(timeout_s / 0.05)):
            await asyncio.sleep(0.05)
            ground.step()
            if done():
                return True
        return False

    try:
        with Ground([parse_endpoint(f"tcp:127.0.0.1:{gcs_port}")]) as ground:
            ground.streams = _NeverAsk()
            assert await step_until(ground, lambda: 4 in ground.view.vehicles, 6.0)
            await step_until(ground, lambda: False, 1.5)  # heartbeats only, nothing asked
            v = ground.view.vehicles[4]
            assert not v.has_position and not math.isfinite(v.attitude_t_s)
            ground.streams = StreamRequests(retry_s=1e9)  # now ask, once
            assert await step_until(ground, lambda: v.has_position, 6.0)
            await step_until(ground, lambda: v.battery_pct is not None, 3.0)
            assert math.isfinite(v.attitude_t_s) and v.battery_pct is not None
        assert ground.streams.requests_sent == 1
        assert server.port_rates_hz[1][mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED] == 10.0
        assert mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED not in server.port_rates_hz[0]
    finally:
        stop.set()
        await task


class _NeverAsk(StreamRequests):
    def due(self, *args: object, **kwargs: object) -> bool:
        return False


def parse_vehicle(spec: str):
    from companion.autopilot.connection import parse_endpoint as parse

    return parse(spec)
