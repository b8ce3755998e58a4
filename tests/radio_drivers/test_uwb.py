"""LinkTrack UWB driver against an emulated module on a pty: real NLink frames, real serial I/O."""

from __future__ import annotations

import asyncio
import random

import pytest

pytest.importorskip("serial")

from radio_drivers.errors import PayloadTooLargeError, RadioLinkError, RadioSpecError  # noqa: E402
from radio_drivers.nlink import (  # noqa: E402
    MAX_DATA_BYTES,
    NodeData,
    NodeFrame0,
    NodeFrame2,
    NodeFrame3,
    NodeRange,
    build_frame,
)
from radio_drivers.registry import open_radio  # noqa: E402
from radio_drivers.uwb_linktrack import LinkTrackDriver  # noqa: E402
from tests.support.linktrack_emulator import LinkTrackEmulator  # noqa: E402

WAIT_S = 20.0
OWN_ID = 7


@pytest.fixture
def emulator(tmp_path):
    emu = LinkTrackEmulator(tmp_path / "ttyLinkTrack")
    try:
        yield emu
    finally:
        emu.close()


def _epoch(rng: random.Random, k: int, nodes=(1, 2, 3)) -> tuple[list[bytes], list[tuple]]:
    """One ranging + data epoch, with the damage a real serial line can do.

    Returns the byte chunks to write and the (source, payload, range_m, rssi_dbm) expected.
    """
    ranges = tuple(
        NodeRange(
            n,
            round(rng.uniform(0.3, 30), 3),
            -rng.randint(140, 200) / 2,
            -rng.randint(120, 180) / 2,
        )
        for n in nodes
    )
    kind = NodeFrame2 if k % 2 else NodeFrame3
    ranging = build_frame(kind(OWN_ID, ranges, system_time_ms=k))
    data = {n: f"msg {k} from {n}".encode() for n in nodes}
    data_frame = build_frame(NodeFrame0(OWN_ID, tuple(NodeData(n, d) for n, d in data.items())))
    expect = [(str(r.node_id), data[r.node_id], r.range_m, r.rx_rssi_dbm) for r in ranges]
    chunks = [ranging]
    r = k % 5
    if r == 1:  # garbage between frames
        chunks.insert(0, bytes([0x55, 0x04, 0xFF, 0x00, 0x13, 0x55]) + rng.randbytes(20))
    elif r == 2:  # a torn data frame (the module reset mid-frame) before the good one
        chunks.append(data_frame[: rng.randrange(5, len(data_frame) - 1)])
    elif r == 3:  # a data frame with a bad checksum: its data must never come out
        bad = bytearray(build_frame(NodeFrame0(OWN_ID, (NodeData(1, b"corrupted!"),))))
        bad[-3] ^= 0x40
        chunks.append(bytes(bad))
    chunks.append(data_frame)
    return chunks, expect


async def _frames(radio, n: int) -> list:
    return [await radio.recv(timeout_s=WAIT_S) for _ in range(n)]


async def test_yields_exactly_the_good_frames_with_ranges(emulator):
    rng = random.Random(3)
    radio = open_radio(f"uwb-linktrack:{emulator.path},921600")
    async with radio:
        expected, n_bad = [], 0
        for k in range(30):
            chunks, expect = _epoch(rng, k)
            n_bad += k % 5 == 3
            blob = b"".join(chunks)
            i = 0
            while i < len(blob):  # arbitrary write boundaries, as a USB-serial bridge makes them
                j = i + rng.randint(1, 64)
                emulator.write(blob[i:j])
                i = j
            expected += expect
        got = await _frames(radio, len(expected))
        assert [(f.source, f.payload) for f in got] == [(e[0], e[1]) for e in expected]
        assert [f.range_m for f in got] == pytest.approx([e[2] for e in expected])
        assert [f.rssi_dbm for f in got] == pytest.approx([e[3] for e in expected])
        assert radio.stats.extra["bad_checksum"] >= n_bad
        assert radio.stats.extra["garbage_bytes"] > 0
        assert radio.address == str(OWN_ID)
        assert radio.peers == {"1", "2", "3"}
        assert emulator.nothing_sent(0.05)
        assert radio.pending() == 0


async def test_data_without_a_fresh_range_has_no_range(emulator):
    async with LinkTrackDriver(str(emulator.path)) as radio:
        emulator.write(build_frame(NodeFrame0(OWN_ID, (NodeData(4, b"alone"), NodeData(5, b"")))))
        (frame,) = await _frames(radio, 1)
        assert (frame.source, frame.payload, frame.range_m, frame.rssi_dbm) == (
            "4",
            b"alone",
            None,
            None,
        )
        assert radio.stats.extra["unranged"] == 1
        assert radio.pending() == 0


async def test_sent_payloads_reach_the_module_byte_for_byte(emulator):
    async with LinkTrackDriver(str(emulator.path)) as radio:
        payloads = [bytes(range(24)), b"\x55\x02\x00", bytes(MAX_DATA_BYTES)]
        for p in payloads:
            await radio.send(p)
            assert emulator.read_sent(len(p)) == p
        assert emulator.nothing_sent()
        with pytest.raises(PayloadTooLargeError):
            await radio.send(bytes(MAX_DATA_BYTES + 1))
        assert radio.stats.sent == 3


async def test_reopens_when_the_device_disappears_and_returns(emulator):
    radio = LinkTrackDriver(str(emulator.path), retry_min_s=0.05, retry_max_s=0.2)
    async with radio:
        ranging = build_frame(NodeFrame3(OWN_ID, (NodeRange(2, 4.5, -80, -75),)))
        emulator.write(ranging + build_frame(NodeFrame0(OWN_ID, (NodeData(2, b"before"),))))
        assert (await _frames(radio, 1))[0].payload == b"before"
        emulator.write(b"\x55\x05\x20")  # a torn frame, then the device is gone
        emulator.unplug()
        loop = asyncio.get_running_loop()
        deadline = loop.time() + WAIT_S
        while radio.device_up and loop.time() < deadline:
            await asyncio.sleep(0.01)
        assert not radio.device_up and radio.stats.extra["device_lost"] == 1
        await radio.send(b"into the void")  # no exception while the device is away
        assert radio.stats.extra["sent_while_down"] == 1
        await asyncio.sleep(0.3)  # several failed reopen attempts
        emulator.plug()
        await radio.wait_device(WAIT_S)
        assert radio.stats.extra["reopens"] == 1
        emulator.write(ranging + build_frame(NodeFrame0(OWN_ID, (NodeData(2, b"after"),))))
        (frame,) = await _frames(radio, 1)
        assert (frame.payload, frame.range_m) == (b"after", 4.5)
        await radio.send(b"hello again")
        assert emulator.read_sent(11) == b"hello again"


async def test_open_and_spec_errors(tmp_path):
    with pytest.raises(RadioLinkError, match="cannot open LinkTrack port"):
        await LinkTrackDriver(str(tmp_path / "absent")).open()
    assert LinkTrackDriver.from_spec("/dev/ttyUSB3,115200").baudrate == 115200
    for bad in ("", "/dev/ttyUSB0,fast", "/dev/ttyUSB0,-5"):
        with pytest.raises(RadioSpecError):
            LinkTrackDriver.from_spec(bad)


async def test_scan_cli_on_the_emulated_module(emulator):
    """`swarmlink radio scan uwb-linktrack:...` in its own process shows ranges and ids."""
    import sys

    from companion import protocol
    from companion.core.types import NeighbourMessage

    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "swarmlink", "radio", "scan", f"uwb-linktrack:{emulator.path}",
        "--count", "6", "--refresh-s", "0.2",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.STDOUT,
    )  # fmt: skip
    try:
        seq = 0
        while proc.returncode is None:
            seq += 1
            message = protocol.encode(NeighbourMessage(12, seq, 0.1, 0.0, 0.0, 1.0))
            ranging = NodeFrame3(OWN_ID, (NodeRange(3, 2.0 + 0.01 * (seq % 3), -80, -70),))
            data = build_frame(NodeFrame0(OWN_ID, (NodeData(3, message),)))
            emulator.offer(build_frame(ranging) + data)  # nobody may be reading yet
            try:
                await asyncio.wait_for(proc.wait(), 0.05)
            except TimeoutError:
                pass
        out = (await proc.stdout.read()).decode()
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()
    assert proc.returncode == 0, out
    row = [line for line in out.splitlines() if line.startswith("3 ")][-1]
    assert row.split()[1] == "12" and "2.0" in row  # swarm id 12 heard through UWB node 3
    assert "6 frames" in out
