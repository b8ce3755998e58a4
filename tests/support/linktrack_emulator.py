"""Test helper: plays a LinkTrack module at the other end of a pty, behind a stable symlink.

The driver opens `path` (a symlink, like /dev/serial/by-id/...); `write` puts bytes on the wire
towards the driver, `read_sent` returns what the driver wrote to the module. `unplug` makes the
device disappear (the pty is closed, the symlink removed); `plug` brings a fresh pty back.
"""

from __future__ import annotations

import os
import select
import time
import tty
from pathlib import Path


class LinkTrackEmulator:
    def __init__(self, path: Path) -> None:
        self.path = path
        self.master: int | None = None
        self._slave: int | None = None
        self.plug()

    def plug(self) -> None:
        self.master, self._slave = os.openpty()
        tty.setraw(self._slave)
        tty.setraw(self.master)
        tmp = self.path.with_suffix(".new")
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(os.ttyname(self._slave))
        tmp.replace(self.path)

    def unplug(self) -> None:
        self.path.unlink(missing_ok=True)
        for fd in (self.master, self._slave):
            if fd is not None:
                os.close(fd)
        self.master = self._slave = None

    def close(self) -> None:
        if self.master is not None:
            self.unplug()

    def write(self, data: bytes) -> None:
        assert self.master is not None, "unplugged"
        view = memoryview(data)
        while view:
            n = os.write(self.master, view)
            view = view[n:]

    def offer(self, data: bytes) -> bool:
        """Write `data` only if the line can take all of it now (a module drops what nobody
        reads); False if it was dropped."""
        assert self.master is not None, "unplugged"
        os.set_blocking(self.master, False)
        try:
            return os.write(self.master, data) == len(data)  # a short write tears a frame
        except BlockingIOError:
            return False
        finally:
            os.set_blocking(self.master, True)

    def read_sent(self, n: int, timeout_s: float = 20.0) -> bytes:
        """Exactly `n` bytes the driver wrote (AssertionError if they do not come in time)."""
        assert self.master is not None, "unplugged"
        out = bytearray()
        deadline = time.monotonic() + timeout_s
        while len(out) < n:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"driver wrote {bytes(out)!r}, expected {n} bytes")
            ready, _, _ = select.select([self.master], [], [], remaining)
            if ready:
                out += os.read(self.master, n - len(out))
        return bytes(out)

    def nothing_sent(self, wait_s: float = 0.2) -> bool:
        """True if the driver wrote nothing more within `wait_s`."""
        assert self.master is not None, "unplugged"
        ready, _, _ = select.select([self.master], [], [], wait_s)
        return not ready
