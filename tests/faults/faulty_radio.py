"""`swarmlink fly` with a test-only radio whose failures a test injects by signal.

Run as `python -m tests.faults.faulty_radio --config FILE` (the `swarmlink fly` code path, with
the scheme `faulty-zenoh:` registered in the radio registry of this process only). The driver is
the real zenoh radio plus two faults a test triggers from outside:

- SIGUSR1: the driver raises (like a USB dongle unplugged) and every reopen fails for
  `UNPLUGGED_S` seconds, so the daemon's back-off retries and its neighbours age out meanwhile;
- SIGUSR2: the driver hangs (wedged firmware): `send` never returns, nothing is received.

Each fault hits the driver instance open at that moment; the one the daemon opens after it works.
"""

from __future__ import annotations

import asyncio
import signal
import sys
import time
from typing import ClassVar

from radio_drivers import registry
from radio_drivers.errors import RadioLinkError
from radio_drivers.zenoh import ZenohDriver

SCHEME = "faulty-zenoh"
UNPLUGGED_S = 1.6  #: reopening fails this long after SIGUSR1 (back-off 0.2, 0.5, 1.0 s: 3 tries)


class FaultyZenohDriver(ZenohDriver):
    """The zenoh radio with injectable raise (SIGUSR1) and hang (SIGUSR2) faults."""

    scheme = SCHEME
    unplugged_until_s: ClassVar[float] = 0.0  #: process-wide: the next drivers see it too

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._hung = False

    async def _open(self) -> None:
        if time.monotonic() < FaultyZenohDriver.unplugged_until_s:
            raise RadioLinkError("injected fault: the radio is unplugged")
        await super()._open()
        loop = asyncio.get_running_loop()
        loop.add_signal_handler(signal.SIGUSR1, self._inject_raise)
        loop.add_signal_handler(signal.SIGUSR2, self._inject_hang)

    async def _close(self) -> None:
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGUSR1, signal.SIGUSR2):
            loop.remove_signal_handler(sig)
        await super()._close()

    def _inject_raise(self) -> None:
        print("faulty radio: injected raise", flush=True)
        FaultyZenohDriver.unplugged_until_s = time.monotonic() + UNPLUGGED_S
        self.fail(RuntimeError("injected fault: the radio raised"))

    def _inject_hang(self) -> None:
        print("faulty radio: injected hang", flush=True)
        self._hung = True

    async def _send(self, payload: bytes) -> None:
        if self._hung:
            await asyncio.Event().wait()  # never returns: a wedged driver
        await super()._send(payload)

    def _deliver(self, frame) -> None:
        if not self._hung:
            super()._deliver(frame)


def register() -> None:
    """Add the `faulty-zenoh:` scheme to this process's radio registry (undo: `unregister`)."""
    registry.DRIVERS[SCHEME] = "tests.faults.faulty_radio:FaultyZenohDriver"


def unregister() -> None:
    registry.DRIVERS.pop(SCHEME, None)


def main(argv: list[str] | None = None) -> int:
    """Register the faulty scheme here, then run `swarmlink fly` with the given arguments."""
    register()
    from swarmlink.cli import main as swarmlink_main

    return swarmlink_main(["fly", *(sys.argv[1:] if argv is None else argv)])


if __name__ == "__main__":
    sys.exit(main())
