"""Malformed MAVLink at the built-in vehicle and at the daemon's autopilot link: ignored, counted.

Broken frames (noise, truncated, bad CRC, flipped bits, lying lengths) and well-formed frames
with absurd values (NaN setpoints and command parameters, NaN attitude, a 655 m rangefinder)
are thrown at a running vehicle and at a flying daemon over real UDP; both keep working, count
what they refused, and no handler raised (no exception in the logs).
"""

from __future__ import annotations

import asyncio
import logging
import math
import random
import socket
from pathlib import Path

import numpy as np
import pytest

from companion.autopilot.codec import MavlinkCodec
from companion.autopilot.mavlink import MavlinkAutopilot
from companion.daemon import Daemon
from companion.flightlog import read_flightlog
from tests.faults.mavlink_faults import (
    flying,
    flying_config,
    free_port,
    malformed_frames,
    mavlink2,
    running_vehicle,
    send_paced,
    udp_socket,
)

NAN, INF = math.nan, math.inf
M = mavlink2


def absurd_commands(codec: MavlinkCodec) -> tuple[list[bytes], int]:
    """Valid frames with absurd values for a vehicle; also how many are setpoints to refuse."""
    mav = codec.mav

    def sp(mask: int, vx=0.0, vy=0.0, vz=0.0, yaw=0.0, rate=0.0, x=0.0) -> bytes:
        return codec.pack(mav.set_position_target_local_ned_encode(
            0, 1, 1, M.MAV_FRAME_LOCAL_NED, mask, x, 0, 0, vx, vy, vz, 0, 0, 0, yaw, rate,
        ))  # fmt: skip

    def cmd(command: int, *p: float) -> bytes:
        p = (*p, *([0.0] * (7 - len(p))))
        return codec.pack(mav.command_long_encode(1, 1, command, 0, *p))

    setpoints = [
        sp(2503, vx=NAN),  # velocity + yaw: NaN north velocity
        sp(2503, vy=INF),
        sp(2503, yaw=NAN),  # a NaN heading would spin the yaw state to NaN
        sp(3527, vz=-INF),  # a climb rate of infinity
        sp(1479, rate=NAN),  # velocity + yaw rate: NaN rate
        sp(3576, x=NAN),  # position only: NaN north
    ]
    others = [
        cmd(M.MAV_CMD_COMPONENT_ARM_DISARM, NAN),
        cmd(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, NAN, NAN, NAN, INF),
        cmd(M.MAV_CMD_DO_SET_MODE, NAN, NAN),
        cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, M.MAVLINK_MSG_ID_LOCAL_POSITION_NED, NAN),
        cmd(M.MAV_CMD_SET_MESSAGE_INTERVAL, NAN, 1e6),
        cmd(M.MAV_CMD_REQUEST_MESSAGE, NAN),
        cmd(65535, INF, -INF, NAN),
        codec.pack(mav.command_int_encode(
            1, 1, 6, 22, 0, 0, NAN, NAN, NAN, NAN, 2**31 - 1, -(2**31), INF
        )),
        codec.pack(mav.param_set_encode(1, 1, b"GUID_TIMEOUT", NAN, 9)),
        codec.pack(mav.param_set_encode(1, 1, b"\xff\xfe\x00garbage", 1.0, 9)),
        codec.pack(mav.set_mode_encode(1, 1, 0xFFFFFFFF)),
        codec.pack(mav.request_data_stream_encode(1, 1, 0, 65535, 1)),
        codec.pack(mav.statustext_encode(255, b"\xff" * 50, 0, 255)),
    ]  # fmt: skip
    return setpoints + others, len(setpoints)


def no_exceptions(caplog: pytest.LogCaptureFixture) -> list[str]:
    return [f"{r.name}: {r.getMessage()}" for r in caplog.records if r.exc_info]


async def test_the_vehicle_survives_and_counts_malformed_and_absurd_mavlink(caplog) -> None:
    caplog.set_level(logging.WARNING)
    port = free_port(socket.SOCK_DGRAM)
    addr = ("127.0.0.1", port)
    attacker = MavlinkCodec(255, 190)
    broken = malformed_frames(seed=11, codec=attacker)
    absurd, n_setpoints = absurd_commands(attacker)
    async with running_vehicle(port, "ardupilot") as server:
        v = server.vehicle
        async with MavlinkAutopilot(f"udpout:127.0.0.1:{port}") as ap:
            await ap.wait_ready(20.0)
            await ap.set_guided()
            with udp_socket() as noise, udp_socket() as insider:  # two peers: two parsers
                await send_paced(lambda f: noise.sendto(f, addr), broken)
                await send_paced(lambda f: insider.sendto(f, addr), absurd)
                deadline = asyncio.get_running_loop().time() + 20.0
                while v.setpoints_refused < n_setpoints or server.malformed + server.stray < 100:
                    assert asyncio.get_running_loop().time() < deadline, (
                        v.setpoints_refused, server.malformed, server.stray,
                    )  # fmt: skip
                    await asyncio.sleep(0.02)
            # nothing absurd was acted on; the state and the stream rates stay finite
            assert v.setpoints_refused == n_setpoints and v.setpoints_received == 0
            assert not v.armed and v.mode == "GUIDED" and v.params["GUID_TIMEOUT"] == 3.0
            await asyncio.sleep(0.2)  # a few physics steps after the barrage
            state = [*v.pos_ne, *v.vel_ne, v.height_m, v.yaw_rad, v.vz_up, v.yaw_rate]
            assert np.all(np.isfinite(state)), state
            assert all(math.isfinite(r) for r in server.rates_hz.values()), server.rates_hz
            # and it still flies for a well-behaved companion
            await ap.arm()
            await ap.takeoff(1.0)
            for _ in range(100):
                await ap.send_velocity_ne(1.0, 0.0, 0.0)
                if ap.latest.vn_mps > 0.8:
                    break
                await asyncio.sleep(0.05)
            assert ap.latest.vn_mps > 0.8 and abs(ap.latest.own.yaw_rad) < 0.05
    # 280 broken datagrams make 149 bad-data runs when fed in one go (frames swallow others):
    # broken frames (malformed) and bytes that start no frame at all (stray)
    assert server.malformed >= 20 and server.malformed + server.stray >= 100, (
        server.malformed, server.stray,
    )  # fmt: skip
    assert server.codec.received > 0
    assert no_exceptions(caplog) == []


async def test_a_flying_daemon_survives_and_counts_malformed_mavlink(
    tmp_path: Path, caplog
) -> None:
    caplog.set_level(logging.WARNING)
    port = free_port(socket.SOCK_DGRAM)
    async with running_vehicle(port, "ardupilot") as server:
        daemon = Daemon(flying_config(tmp_path, port, f"malformed{port}"))
        async with flying(daemon) as until:
            ap = daemon.autopilot
            codec = server.codec  # frames "from the vehicle": its system and component
            await send_paced(server.inject, malformed_frames(seed=12, codec=codec))
            mav = codec.mav
            absurd = [
                mav.attitude_encode(10**6, NAN, NAN, NAN, INF, INF, NAN),
                mav.local_position_ned_encode(10**6, NAN, INF, -INF, NAN, NAN, NAN),
                mav.distance_sensor_encode(10**6, 0, 65535, 65535, 0, 0, 25, 0),  # 655 m
                mav.command_ack_encode(65535, 255, 255, 255, 0, 0),
                mav.heartbeat_encode(255, 255, 255, 0xFFFFFFFF, 255),
                mav.statustext_encode(255, bytes(range(200, 250)), 0, 0),
            ]
            rng = random.Random(5)
            for _ in range(20):
                server.inject(codec.pack(rng.choice(absurd)))
                await asyncio.sleep(0.01)
            await until(
                lambda: ap.malformed >= 20 and ap.malformed + ap.stray >= 100,
                "malformed frames and stray bytes counted",
            )  # 142 in one go
            # The absurd LOCAL_POSITION_NED above claims boot time 1000 s; a real sample after it
            # looks like a vehicle reboot and is taken. Wait for that real sample, or the old
            # samples below would be compared with the absurd one instead (a race, seen flaky).
            await until(
                lambda: ap._local is not None and ap._local.time_boot_ms < 10**6 - 1000,
                "a real position sample after the barrage",
            )
            for _ in range(3):  # a position sample from 0.3 s ago (reordered, or replayed)
                boot_ms = int((server.clock() - server.vehicle.boot_s) * 1000) - 300
                server.inject(
                    codec.pack(mav.local_position_ned_encode(boot_ms, 50, 50, -1, 9, 9, 0))
                )
            await until(lambda: ap.out_of_order >= 3, "old position samples dropped")
            await until(lambda: sum(daemon.stats.own_state_rejected.values()) >= 1,
                        "the absurd own states refused")  # fmt: skip
            resumed = daemon.stats.setpoints + 10
            await until(lambda: daemon.stats.setpoints >= resumed, "setpoints after the barrage")
            assert ap.link_ok and server.vehicle.armed and server.vehicle.mode == "GUIDED"
    stats = daemon._stats_dict()
    link = stats["autopilot_link"]  # what the daemon's stop record says of the barrage
    assert link["malformed"] >= 20 and link["malformed"] + link["stray"] >= 100, link
    assert no_exceptions(caplog) == []
    commands = [r.data for r in read_flightlog(tmp_path / "flight.mcap", {"/command"})]
    values = [c[k] for c in commands for k in ("vn_mps", "ve_mps", "yaw_rad")]
    assert len(commands) > 15 and all(math.isfinite(x) for x in values)
    own = [r.data for r in read_flightlog(tmp_path / "flight.mcap", {"/own_state"})]
    assert own and all(abs(o["north_m"]) < 10 for o in own)  # the old (50, 50) never got in
