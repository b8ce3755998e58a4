"""BLE driver on bumble virtual controllers in one process (a LocalLink), no hardware needed."""

from __future__ import annotations

import asyncio
import contextlib

import pytest

pytest.importorskip("bumble")

from radio_drivers.ble import (  # noqa: E402
    LEGACY_AD_BYTES,
    MAX_PAYLOAD_BYTES,
    BleDriver,
    advertising_data,
    manufacturer_payload,
)
from radio_drivers.errors import PayloadTooLargeError, RadioLinkError, RadioSpecError  # noqa: E402
from tests.support.ble_air import VirtualAir  # noqa: E402

WAIT_S = 20.0  # generous: the machine is shared


async def heard(radio: BleDriver, want: set[bytes], timeout_s: float = WAIT_S) -> list:
    """Receive until every payload in `want` arrived; returns all frames seen meanwhile."""
    frames, missing = [], set(want)
    loop = asyncio.get_running_loop()
    deadline = loop.time() + timeout_s
    while missing:
        remaining = deadline - loop.time()
        if remaining <= 0:
            raise AssertionError(f"{radio.address} never heard {missing}; got {frames}")
        frame = await radio.recv(timeout_s=remaining)
        frames.append(frame)
        missing.discard(frame.payload)
    return frames


@contextlib.asynccontextmanager
async def radios(air: VirtualAir, n: int, **options):
    drivers = [
        BleDriver(f"virtual-{i}", open_transport_fn=air.open_transport, interval_ms=20, **options)
        for i in range(n)
    ]
    try:
        for d in drivers:
            await d.open()
        yield drivers
    finally:
        for d in drivers:
            await d.close()


async def test_three_radios_exchange_and_update_their_messages():
    air = VirtualAir()
    async with radios(air, 3) as ble:
        for i, radio in enumerate(ble):
            await radio.send(bytes([i]) * MAX_PAYLOAD_BYTES)
        for i, radio in enumerate(ble):
            others = {bytes([j]) * MAX_PAYLOAD_BYTES for j in range(3) if j != i}
            frames = await heard(radio, others)
            assert all(f.source != radio.address for f in frames)
            assert {f.source for f in frames} <= {r.address for r in ble}
            assert all(f.rssi_dbm == -50.0 and f.range_m is None for f in frames)
            assert all(len(f.raw) <= LEGACY_AD_BYTES for f in frames)
        # every new payload replaces the advertised one, and each is delivered once
        for seq in range(3):
            await ble[0].send(b"seq" + bytes([seq]))
            frames = await heard(ble[1], {b"seq" + bytes([seq])})
            assert [f.payload for f in frames].count(b"seq" + bytes([seq])) == 1
        assert ble[1].stats.extra["duplicates"] > 0
        params = ble[0]._device.legacy_advertising_set.advertising_parameters
        props = params.advertising_event_properties
        assert props.is_legacy and not props.is_connectable and not props.is_scannable
        assert params.primary_advertising_interval_min == 20.0
        assert ble[0].address in ble[1].peers


async def test_other_company_ids_are_ignored():
    air = VirtualAir()
    async with radios(air, 1) as ours, radios(air, 1, company_id=0x1234) as theirs:
        await theirs[0].send(b"not for you")
        await ours[0].send(b"mine")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + WAIT_S
        radios_ = (ours[0], theirs[0])
        while min(r.stats.extra["foreign"] for r in radios_) < 3 and loop.time() < deadline:
            await asyncio.sleep(0.05)
        assert all(r.stats.extra["foreign"] >= 3 for r in radios_)
        assert ours[0].pending() == 0 and theirs[0].pending() == 0


async def test_controller_unplugged_and_back():
    air = VirtualAir()
    async with radios(air, 2) as (a, b):
        await a.send(b"one")
        await heard(b, {b"one"})
        air.unplug("virtual-0")
        loop = asyncio.get_running_loop()
        deadline = loop.time() + WAIT_S
        while a.controller_up and loop.time() < deadline:
            await asyncio.sleep(0.01)
        assert not a.controller_up
        await a.send(b"two")  # no exception while the controller is away
        assert a.stats.extra["controller_lost"] == 1
        assert a.stats.extra["sent_while_down"] >= 1
        await asyncio.sleep(0.3)  # a few failed reopen attempts
        air.plug("virtual-0")
        await a.wait_controller(WAIT_S)
        assert a.stats.extra["reconnects"] == 1
        await heard(b, {b"two"})  # the newest payload is advertised again after the reconnect
        await b.send(b"back")
        await heard(a, {b"back"})


async def test_payload_and_spec_limits():
    assert len(advertising_data(bytes(MAX_PAYLOAD_BYTES))) == LEGACY_AD_BYTES
    ad = advertising_data(b"xyz", 0xABCD)
    assert manufacturer_payload(ad, 0xABCD) == b"xyz"
    assert manufacturer_payload(ad, 0xFFFF) is None
    assert manufacturer_payload(b"\x09\xff\xff", 0xFFFF) is None  # truncated structure
    air = VirtualAir()
    async with radios(air, 1) as (a,):
        with pytest.raises(PayloadTooLargeError):
            await a.send(bytes(MAX_PAYLOAD_BYTES + 1))
    d = BleDriver.from_spec("tcp-client:127.0.0.1:9?company=0x1234&interval_ms=100")
    assert (d.transport_name, d.company_id, d.interval_ms) == (
        "tcp-client:127.0.0.1:9",
        0x1234,
        100,
    )
    assert BleDriver.from_spec("hci1").transport_name == "hci-socket:1"
    for bad in ("", "usb:0?colour=red", "usb:0?company=zz", "usb:0?interval_ms=5"):
        with pytest.raises(RadioSpecError):
            BleDriver.from_spec(bad)


async def test_open_fails_clearly_without_controller():
    air = VirtualAir()
    air.unplugged.add("absent")
    d = BleDriver("absent", open_transport_fn=air.open_transport)
    with pytest.raises(RadioLinkError, match="cannot open BLE controller 'absent'"):
        await d.open()
