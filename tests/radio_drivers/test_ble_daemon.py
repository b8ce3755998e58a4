"""Three companion daemons on BLE (bumble virtual controllers) hear each other's swarm messages.

Vehicles are the built-in simulator (processes); the daemons run in this process, each on its
own BleDriver; the controllers share one bumble LocalLink.
"""

from __future__ import annotations

import asyncio
import socket
import time

import pytest

pytest.importorskip("bumble")

from companion.config import drone_config  # noqa: E402
from companion.daemon import Daemon  # noqa: E402
from radio_drivers.ble import BleDriver  # noqa: E402
from tests.companion.test_daemon import Procs, procs  # noqa: E402, F401 - the fixture
from tests.conftest import free_port  # noqa: E402
from tests.support.ble_air import VirtualAir  # noqa: E402

HOMES = {1: "1,1", 2: "4,1", 3: "1,4"}


async def test_daemons_on_ble_hear_each_other(tmp_path, procs: Procs):  # noqa: F811
    air = VirtualAir()
    daemons = []
    for node, home in HOMES.items():
        port = free_port(socket.SOCK_DGRAM)
        procs.vehicle(port, node, home)
        cfg = drone_config(
            node,
            swarm="bletest",
            autopilot={"connection": f"udpout:127.0.0.1:{port}", "connect_timeout_s": 20.0},
            radio={"spec": f"ble:virtual-{node}?interval_ms=50"},
            log={"path": str(tmp_path / "d{node}.mcap"), "flush_interval_s": 0.5},
        )
        factory = lambda c: BleDriver.from_spec(  # noqa: E731
            c.radio_spec.removeprefix("ble:"), open_transport_fn=air.open_transport
        )
        daemons.append(Daemon(cfg, radio_factory=factory))
    runs = [asyncio.create_task(d.run()) for d in daemons]
    try:
        deadline = time.monotonic() + 60.0
        while min(d.stats.received for d in daemons) < 10:
            for r in runs:
                if r.done():
                    r.result()
            assert time.monotonic() < deadline, [d.stats for d in daemons]
            await asyncio.sleep(0.1)
    finally:
        for d in daemons:
            d.stop("test over")
        await asyncio.wait_for(asyncio.gather(*runs, return_exceptions=True), 60.0)
    for d in daemons:
        assert d.stats.transmitted > 0 and d.stats.own_echoes == 0
        assert sum(d.stats.rejected.values()) == 0, d.stats.rejected  # no repeats, no garbage
        assert isinstance(d.radio, BleDriver) and d.radio.stats.extra["controller_lost"] == 0
