"""A GCS link's messages, read on a thread and kept: the vehicle's newest state, every status
text and parameter value of the companion (1:191), heartbeats of every component."""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from typing import Any


class Watch:
    """Reads `link` (pymavlink) until closed; the test sends on `link` from its own thread."""

    def __init__(self, link: Any) -> None:
        self.link = link
        self.local: Any = None  #: newest LOCAL_POSITION_NED
        self.heartbeat: Any = None  #: newest autopilot HEARTBEAT
        self.companion_status: list[tuple[float, int]] = []  #: (t, system_status) of 1:191
        self.texts: list[tuple[float, str]] = []  #: STATUSTEXTs of the companion
        self.params: dict[str, float] = {}  #: PARAM_VALUEs of the companion
        self.positions: list[tuple[float, float, float, float]] = []  #: (t, n, e, speed)
        self.components: set[tuple[int, int]] = set()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="gcs-watch")
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                msg = self.link.recv_match(blocking=True, timeout=0.2)
            except (OSError, ValueError):  # the link was closed under us
                return
            if msg is None:
                continue
            t, kind = time.monotonic(), msg.get_type()
            src = (msg.get_srcSystem(), msg.get_srcComponent())
            if kind == "HEARTBEAT":
                self.components.add(src)
                if src[1] == 191:
                    self.companion_status.append((t, int(msg.system_status)))
                elif msg.autopilot != 8:
                    self.heartbeat = msg
            elif kind == "LOCAL_POSITION_NED":
                self.local = msg
                self.positions.append((t, msg.x, msg.y, math.hypot(msg.vx, msg.vy)))
            elif kind == "STATUSTEXT" and src[1] == 191:
                self.texts.append((t, msg.text))
            elif kind == "PARAM_VALUE" and src[1] == 191:
                self.params[msg.param_id] = float(msg.param_value)

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)

    # -- questions ----------------------------------------------------------------------------

    @property
    def mode(self) -> int | None:
        return None if self.heartbeat is None else int(self.heartbeat.custom_mode)

    @property
    def armed(self) -> bool:
        return self.heartbeat is not None and bool(self.heartbeat.base_mode & 128)

    @property
    def height_m(self) -> float:
        return math.nan if self.local is None else -float(self.local.z)

    def saw_text(self, fragment: str, after_s: float = -math.inf) -> bool:
        return any(fragment in text and t > after_s for t, text in self.texts)

    def wait(self, cond: Callable[[], Any], timeout_s: float, what: str,
             check: Callable[[], Any] | None = None) -> float:  # fmt: skip
        deadline = time.monotonic() + timeout_s
        while not cond():
            if check is not None:
                check()
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout_s} s waiting for {what}; texts: "
                                     f"{[x for _, x in self.texts][-8:]}")  # fmt: skip
            time.sleep(0.05)
        return time.monotonic()
