"""Test helpers: the built-in vehicle with MAVLink faults a test injects, and a daemon flying it.

`FaultyVehicle` is the real `VehicleServer` (real UDP, real MAVLink) running in the test's
event loop, plus two faults: `corrupt` overrides fields of the telemetry it sends (NaN yaw,
absurd heights...), and `inject(bytes)` puts raw bytes on its link (garbage, broken frames).
`malformed_frames` builds a seeded mix of broken MAVLink: random bytes, truncated frames,
corrupted CRCs, flipped bits, MAVLink 1 garbage and oversize length fields.
"""

from __future__ import annotations

import asyncio
import contextlib
import random
import socket
from collections.abc import AsyncIterator, Callable
from pathlib import Path
from typing import Any

from companion.autopilot.codec import MavlinkCodec, mavlink2
from companion.autopilot.connection import parse_endpoint
from companion.autopilot.signing import MavlinkSigning
from companion.config import CompanionConfig, drone_config
from companion.daemon import Daemon
from sitl_harness.vehicle import VehicleServer
from sitl_harness.vehicle_model import VehicleConfig
from tests.conftest import free_port
from tests.conftest import until as shared_until


class FaultyVehicle(VehicleServer):
    """A VehicleServer whose telemetry fields can be overridden and whose link takes raw bytes."""

    def __init__(self, cfg: VehicleConfig) -> None:
        super().__init__(cfg)
        self.corrupt: dict[tuple[int, str], float] = {}  #: (message id, field) -> value sent

    def _message(self, msg_id: int, now: float) -> Any:
        msg = super()._message(msg_id, now)
        for (mid, name), value in self.corrupt.items():
            if msg is not None and mid == msg_id:
                setattr(msg, name, value)
        return msg

    def inject(self, data: bytes) -> None:
        """Send raw bytes to every peer of the vehicle's link (one UDP datagram)."""
        self.transport.send(data)


@contextlib.asynccontextmanager
async def running_vehicle(
    port: int,
    flavour: str = "ardupilot",
    cls: type[VehicleServer] = FaultyVehicle,
    signing: MavlinkSigning | None = None,
) -> AsyncIterator[Any]:
    """A vehicle on udpin:127.0.0.1:port in this event loop, stopped when the block ends."""
    cfg = VehicleConfig(
        flavour=flavour,  # type: ignore[arg-type]
        endpoint=parse_endpoint(f"udpin:127.0.0.1:{port}"),
        system_id=1,
        signing=signing,
    )
    server = cls(cfg)
    stop, ready = asyncio.Event(), asyncio.Event()
    task = asyncio.create_task(server.run(stop, ready))
    await asyncio.wait_for(ready.wait(), 20.0)
    try:
        yield server
    finally:
        stop.set()
        await asyncio.wait_for(task, 20.0)


def flying_config(tmp_path: Path, port: int, medium: str, **sections: Any) -> CompanionConfig:
    """A daemon config that takes off from the vehicle on `port` (mem radio `medium`)."""
    base: dict[str, Any] = {
        "autopilot": {"connection": f"udpout:127.0.0.1:{port}", "connect_timeout_s": 20.0},
        "radio": {"spec": f"mem:{medium}/1"},
        "flight": {"arm_and_takeoff": True, "takeoff_height_m": 1.0},
        "log": {"path": str(tmp_path / "flight.mcap"), "flush_interval_s": 0.25},
        "safety": {"shutdown_action": "handback"},
    }
    for key, value in sections.items():
        base[key] = {**base.get(key, {}), **value} if isinstance(value, dict) else value
    return drone_config(1, **base)


@contextlib.asynccontextmanager
async def flying(daemon: Daemon) -> AsyncIterator[Callable[..., Any]]:
    """Run the daemon until it streams setpoints; yields `until(cond, what)`; stops it after."""
    run = asyncio.create_task(daemon.run())

    def alive() -> bool:
        if run.done():
            run.result()  # the daemon died: show why
        return not run.done()

    async def until(cond: Callable[[], bool], what: str, timeout_s: float = 30.0) -> None:
        await shared_until(cond, timeout_s, what, alive=alive, detail=lambda: daemon.stats)

    try:
        await until(lambda: daemon.stats.setpoints >= 5, "the daemon to command the vehicle")
        yield until
        assert not run.done(), "the daemon stopped by itself"
    finally:
        daemon.stop("test over")
        await asyncio.wait_for(run, 30.0)


def good_frames(codec: MavlinkCodec) -> list[bytes]:
    """A few valid frames to mutate (heartbeat, attitude, position, a command)."""
    mav = codec.mav
    return [
        codec.pack(mav.heartbeat_encode(2, 3, 81, 4, 4)),
        codec.pack(mav.attitude_encode(1000, 0.01, -0.02, 1.0, 0.0, 0.0, 0.1)),
        codec.pack(mav.local_position_ned_encode(1000, 1.0, 2.0, -1.0, 0.1, 0.2, 0.0)),
        codec.pack(mav.command_long_encode(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)),
    ]


def malformed_frames(seed: int, codec: MavlinkCodec, n_each: int = 40) -> list[bytes]:
    """Seeded broken MAVLink, one datagram each (none of them is a valid frame)."""
    rng = random.Random(seed)
    good = good_frames(codec)
    out: list[bytes] = []
    for _ in range(n_each):
        out.append(rng.randbytes(rng.randint(1, 300)))  # noise
        out.append(b"\xfd" + rng.randbytes(rng.randint(1, 60)))  # a v2 start, then noise
        g = rng.choice(good)
        out.append(g[: rng.randint(1, len(g) - 1)])  # truncated
        crc = bytearray(rng.choice(good))
        crc[-1] ^= 0x5A  # CRC corrupted
        out.append(bytes(crc))
        flip = bytearray(rng.choice(good))
        i = rng.randrange(10, len(flip) - 2)  # a payload bit flipped: the CRC catches it
        flip[i] ^= 1 << rng.randrange(8)
        out.append(bytes(flip))
        out.append(b"\xfe" + bytes([rng.randint(0, 255)]) + rng.randbytes(20))  # MAVLink 1 noise
        out.append(b"\xfd\xff\x00\x00\x00\x01\x01" + rng.randbytes(5))  # says 255 bytes, has 5
    return out


async def send_paced(send: Callable[[bytes], Any], frames: list[bytes], burst: int = 10) -> None:
    """Send frames in small bursts, so the receiver's socket buffer never overflows."""
    for i, frame in enumerate(frames):
        send(frame)
        if i % burst == burst - 1:
            await asyncio.sleep(0.005)


def udp_socket() -> socket.socket:
    return socket.socket(socket.AF_INET, socket.SOCK_DGRAM)


__all__ = [
    "FaultyVehicle",
    "flying",
    "flying_config",
    "free_port",
    "good_frames",
    "malformed_frames",
    "mavlink2",
    "running_vehicle",
    "send_paced",
    "udp_socket",
]
