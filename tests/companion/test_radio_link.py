"""RadioLink alone: its back-off, its restarts and its bursts, with in-memory drivers and a
back-off wait that only records what it was asked to wait (no real time passes)."""

from __future__ import annotations

import asyncio

from companion.radio_link import MAX_FRAMES_PER_BATCH, RadioLink
from companion.stats import DaemonStats
from radio_drivers.base import Capabilities, Frame, RadioDriver
from radio_drivers.errors import RadioLinkError


class _Driver(RadioDriver):
    """A driver whose open fails when told; it records whether it was closed."""

    scheme = "test"

    def __init__(self, fails: bool) -> None:
        super().__init__()
        self.fails = fails
        self.closed = False

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(measures_rssi=False, measures_range=False, max_payload_bytes=64)

    @property
    def address(self) -> str:
        return "me"

    async def _open(self) -> None:
        if self.fails:
            raise RadioLinkError("unplugged")

    async def _close(self) -> None:
        pass

    async def _send(self, payload: bytes) -> None:
        pass

    async def close(self) -> None:
        self.closed = True
        await super().close()

    def queue(self, n: int, tag: str = "f") -> None:
        for k in range(n):
            self._deliver(Frame(f"{tag}{k}".encode(), "peer", 0.0))


class _Factory:
    """Drivers in order: the first opens, then `fails` that fail to open, then good ones."""

    def __init__(self, fails: int) -> None:
        self.plan = [False] + [True] * fails
        self.made: list[_Driver] = []

    def __call__(self) -> _Driver:
        fails = self.plan[len(self.made)] if len(self.made) < len(self.plan) else False
        self.made.append(_Driver(fails))
        return self.made[-1]


async def test_five_failed_reopens_back_off_then_one_restart_and_each_failed_driver_is_closed():
    factory = _Factory(fails=5)
    waits: list[float] = []

    async def sleep(s: float) -> None:
        waits.append(s)
        await asyncio.sleep(0)

    stats, events = DaemonStats(), []
    link = RadioLink(factory, "test:", stats=stats, event=lambda *a, **k: events.append(a),
                     sleep=sleep)  # fmt: skip
    first = await link.open()
    first.queue(300)
    bursts = link.bursts()
    sizes = [len(await anext(bursts)), len(await anext(bursts))]
    assert sizes == [MAX_FRAMES_PER_BATCH, 44] == [256, 44]
    first.fail(RuntimeError("gone"))
    next_burst = asyncio.ensure_future(anext(bursts))
    for _ in range(100):  # the link restarts the driver: the sixth reopen works
        await asyncio.sleep(0)
        if len(factory.made) == 7 and factory.made[-1].is_open:
            break
    assert waits == [0.2, 0.5, 1.0, 2.0, 5.0, 5.0]  # 13.7 s that a real clock would wait
    assert stats.radio_restarts == 1 and link.ok.is_set()
    second = factory.made[-1]
    assert link.radio is second
    assert first.closed and all(d.closed for d in factory.made[1:6])  # every failed one closed
    assert not second.closed
    second.queue(3, "g")
    assert [f.payload for f in await next_burst] == [b"g0", b"g1", b"g2"]
    # recovered: the next fault starts the back-off again from its first wait
    waits.clear()
    second.fail(RuntimeError("gone again"))
    next_burst = asyncio.ensure_future(anext(bursts))
    for _ in range(100):
        await asyncio.sleep(0)
        if len(factory.made) == 8 and factory.made[-1].is_open:
            break
    assert waits == [0.2] and stats.radio_restarts == 2 and second.closed
    factory.made[-1].queue(1)
    assert len(await next_burst) == 1
    await link.close()
    await bursts.aclose()
