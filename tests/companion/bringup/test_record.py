"""`swarmlink radio record`: samples from a real radio driver, distances from zenoh truth poses."""

from __future__ import annotations

import asyncio
import contextlib
import math
import time

import pytest
import zenoh

from companion import protocol
from companion.bringup import calibrate
from companion.bringup.record import ZenohTruth, distance_and_bearing, record
from companion.core.types import NeighbourMessage
from companion.truth import TruthPose, truth_key
from radio_drivers.memory import MemoryMedium
from radio_drivers.zenoh import session_config
from tests.conftest import free_port


def _msg(sender: int, seq: int) -> bytes:
    return protocol.encode(NeighbourMessage(sender, seq, 0.0, 0.0, 0.0, 1.0))


@contextlib.asynccontextmanager
async def chatter(medium: MemoryMedium, sender_id: int):
    """A radio that keeps sending messages from `sender_id` until the block ends."""
    async with medium.radio(f"tx{sender_id}") as radio:

        async def loop():
            seq = 0
            while True:
                seq += 1
                await radio.send(_msg(sender_id, seq))
                await asyncio.sleep(0.005)

        task = asyncio.create_task(loop())
        try:
            yield
        finally:
            task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await task


async def test_record_with_zenoh_truth(tmp_path):
    port = free_port()
    world = zenoh.open(session_config("peer", listen=[f"tcp/127.0.0.1:{port}"]))
    poses = [TruthPose("1", 0.0, 0.0, 0.0, 1.0, 0.0), TruthPose("5", 0.0, 3.0, 4.0, 1.0, 0.0)]
    stop = asyncio.Event()

    async def publish():
        while not stop.is_set():
            for p in poses:
                world.put(truth_key("rec", p.node), p.encode())
            world.put(truth_key("rec", "9"), b"not json")
            await asyncio.sleep(0.02)

    truth = ZenohTruth(f"zenoh:rec?connect=tcp/127.0.0.1:{port}", clock=time.monotonic)
    truth.open()
    medium = MemoryMedium.named("rec-test")
    medium.set_link("tx5", "me", rssi_dbm=-71.0)
    out = tmp_path / "walk.csv"
    publisher = asyncio.create_task(publish())
    try:
        async with chatter(medium, 5):
            stats = await asyncio.wait_for(
                record("mem:rec-test/me", out, truth=truth, node="1", count=20), 60
            )
    finally:
        stop.set()
        await publisher
        truth.close()
        world.close()
    assert stats.rows == 20 and truth.bad_messages > 0
    samples = calibrate.load_samples(out)
    assert samples.distance_m == pytest.approx([5.0] * 20)
    assert samples.bearing_rad == pytest.approx([math.atan2(4, 3)] * 20)
    assert samples.rssi_dbm == pytest.approx([-71.0] * 20)


async def test_record_fixed_distance_appends_runs(tmp_path):
    medium = MemoryMedium.named("rec-fixed")
    medium.set_link("tx3", "me", rssi_dbm=-60.0)
    out = tmp_path / "tape.csv"
    async with chatter(medium, 3):
        await record("mem:rec-fixed/me", out, distance_m=1.0, count=5)
        medium.set_link("tx3", "me", rssi_dbm=-66.0)
        await record("mem:rec-fixed/me", out, distance_m=2.0, bearing_rad=0.5, count=5)
    lines = out.read_text().splitlines()
    assert lines[0].startswith("t_s,source,sender_id") and len(lines) == 11
    s = calibrate.load_samples(out)
    assert sorted(set(s.distance_m)) == [1.0, 2.0] and not s.has_bearing
    fit = calibrate.fit_rssi_model(s.distance_m, s.rssi_dbm)
    assert fit.pn_dbm == pytest.approx(-60.0) and fit.gamma == pytest.approx(
        6 / (10 * math.log10(2))
    )


async def test_record_refuses_ambiguous_arguments(tmp_path):
    with pytest.raises(ValueError, match="either"):
        await record("mem:x/y", tmp_path / "a.csv")
    with pytest.raises(ValueError, match="> 0"):
        await record("mem:x/y", tmp_path / "a.csv", distance_m=-1.0)


def _pose(north_m: float, east_m: float, height_m: float, yaw_rad: float) -> TruthPose:
    return TruthPose("0", 0.0, north_m, east_m, height_m, yaw_rad)


def test_geometry():
    d, b = distance_and_bearing(_pose(0, 0, 1, math.pi / 2), _pose(0, 2, 1, 0))
    assert (d, b) == (pytest.approx(2.0), pytest.approx(0.0))  # facing east, neighbour ahead
    d, b = distance_and_bearing(_pose(0, 0, 0, 0), _pose(0, 2, 0, 0))
    assert b == pytest.approx(math.pi / 2)  # facing north, neighbour to the right (east)
