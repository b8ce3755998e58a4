"""`swarmlink radio scan`: the neighbour table, fed by real drivers on the in-memory medium."""

from __future__ import annotations

import asyncio
import io

from companion import protocol
from companion.bringup.scan import NeighbourTable, scan
from companion.core.types import NeighbourMessage
from radio_drivers.base import Frame
from radio_drivers.memory import MemoryMedium

KEY = bytes(range(32))


def _msg(sender: int, seq: int) -> NeighbourMessage:
    return NeighbourMessage(sender, seq, 0.5, -0.25, 0.1, 1.5)


async def test_scan_table_counts_good_bad_and_unauthenticated_frames():
    medium = MemoryMedium.named("scan-test")
    medium.set_link("a", "me", rssi_dbm=-60.0)
    medium.set_link("b", "me", range_m=3.5)
    out = io.StringIO()
    task = asyncio.create_task(scan("mem:scan-test/me", count=60, refresh_s=0.05, out=out))
    async with medium.radio("a") as a, medium.radio("b") as b:
        seq = 0
        while not task.done():
            seq += 1
            await a.send(protocol.encode(_msg(5, seq)))
            await b.send(b"\x01garbage" if seq % 2 else protocol.encode(_msg(9, seq), KEY))
            await asyncio.sleep(0.005)
        table = await task
    row_a, row_b = table.rows["a"], table.rows["b"]
    assert row_a.sender_id == 5 and row_a.decode_failures == row_a.auth_failures == 0
    assert list(row_a.rssi_dbm) == [-60.0] * len(row_a.rssi_dbm) and not row_a.range_m
    assert row_b.sender_id is None and row_b.decode_failures > 0 and row_b.auth_failures > 0
    assert row_a.frames + row_b.frames == 60
    text = out.getvalue()
    assert "scanning mem:scan-test/me" in text and "60 frames" in text
    last_a = [line for line in text.splitlines() if line.startswith("a ")][-1]
    assert " 5 " in last_a and "-60.0" in last_a


def test_table_statistics_and_rate():
    table = NeighbourTable(window=3, rate_window_s=10.0)
    for i, rssi in enumerate([-50.0, -60.0, -70.0, -80.0]):
        table.add(Frame(b"", "x", rx_time_s=i * 0.5, rssi_dbm=rssi), sender_id=3)
    row = table.rows["x"]
    assert list(row.rssi_dbm) == [-60.0, -70.0, -80.0]  # the window keeps the last 3
    assert row.rate_hz(1.5) == 2.0
    text = table.render(1.5)
    assert "-80.0" in text and "-70.0" in text and "10.0" in text  # last, mean, SD
    assert "nothing heard" in NeighbourTable().render(0.0)
