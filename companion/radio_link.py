"""The daemon's radio: one driver's lifecycle (open, send with a timeout, restart with back-off).

The daemon never exits for a radio fault: a driver that fails (its reader gets a RadioError) is
closed and a new one is opened from the same factory, with back-off, until one opens; a send
that hangs longer than `send_timeout_s` fails the driver, so the receiving side restarts it.
Meanwhile `ok` is clear and nothing is sent (neighbours age out in the Brain).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
from collections.abc import AsyncIterator, Awaitable, Callable

from companion.stats import DaemonStats, EventSink
from radio_drivers.base import Frame, RadioDriver
from radio_drivers.errors import RadioError

log = logging.getLogger(__name__)

BACKOFF_S = (0.2, 0.5, 1.0, 2.0, 5.0)  #: waits before the 1st, 2nd, ... reopen (last repeats)
MAX_FRAMES_PER_BATCH = 256
SEND_TIMEOUT_S = 1.0  #: a send taking longer means a hung driver


class RadioLink:
    """Owns the current radio driver: `await open()`, `send()`, `async for batch in bursts()`."""

    def __init__(
        self,
        factory: Callable[[], RadioDriver],
        spec: str,
        *,
        stats: DaemonStats,
        event: EventSink,
        send_timeout_s: float = SEND_TIMEOUT_S,
        sleep: Callable[[float], Awaitable[None]] = asyncio.sleep,
    ) -> None:
        self._factory = factory
        self._sleep = sleep  #: the back-off's wait (a test passes one that only records it)
        self.spec = spec
        self._stats = stats
        self._event = event
        self.send_timeout_s = send_timeout_s
        self.radio: RadioDriver | None = None
        self.ok = asyncio.Event()  #: set while a driver is open and not known to have failed

    async def open(self) -> RadioDriver:
        """Build and open the first driver; RadioError when it cannot (the daemon cannot start)."""
        radio = self._factory()
        await radio.open()
        self.radio = radio
        self.ok.set()
        caps = radio.capabilities
        self._event("radio_up", self.spec, measures_rssi=caps.measures_rssi,
                    measures_range=caps.measures_range)  # fmt: skip
        return radio

    async def close(self) -> None:
        """Close the current driver (idempotent; a failing close is not an error here)."""
        self.ok.clear()
        if self.radio is not None:
            with contextlib.suppress(RadioError):
                await self.radio.close()

    async def send(self, payload: bytes) -> bool:
        """Transmit one payload; False when it could not go out (no driver, a fault, a hang)."""
        radio = self.radio
        if radio is None or not self.ok.is_set():
            return False
        try:
            async with asyncio.timeout(self.send_timeout_s):  # never swallows a cancel
                await radio.send(payload)
        except RadioError as exc:
            log.warning("radio send failed: %s", exc)  # the receiving side restarts it
            return False
        except TimeoutError:  # a hung driver: fail it, so the receiving side restarts it
            why = f"send hung for {self.send_timeout_s:g} s"
            self._event("radio_error", why)
            radio.fail(TimeoutError(why))
            return False
        return True

    async def bursts(self) -> AsyncIterator[list[Frame]]:
        """Received frames, a burst at a time (what waited in the queue, up to 256); forever.

        A driver fault is logged, the driver closed and reopened with back-off, then the
        stream goes on with the new driver.
        """
        attempt = 0
        while True:
            radio = self.radio
            assert radio is not None, "open() the radio link first"
            try:
                while True:
                    frames = [await radio.recv()]
                    while radio.pending() and len(frames) < MAX_FRAMES_PER_BATCH:
                        frames.append(await radio.recv())  # a burst: decoded together
                    yield frames
                    attempt = 0
            except RadioError as exc:
                self.ok.clear()
                self._event("radio_error", f"{exc}; restarting the radio driver")
                log.warning("radio failed (%s): restarting", exc)
                await self.close()
            attempt = await self._reopen(attempt)

    async def _reopen(self, attempt: int) -> int:
        """Open a new driver, retrying with back-off until one opens; the attempts made."""
        while True:
            await self._sleep(BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)])
            attempt += 1
            radio = self._factory()
            try:
                await radio.open()
            except RadioError as exc:
                self._event("radio_error", f"reopen failed: {exc}")
                with contextlib.suppress(RadioError):  # what it acquired before failing
                    await radio.close()
                continue
            self.radio = radio  # only a driver that opened: close() closes what is in use
            self._stats.radio_restarts += 1
            self.ok.set()
            self._event("radio_up", f"{self.spec} (restart {attempt})")
            return attempt
