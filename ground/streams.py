"""Which telemetry streams the ground station asks each vehicle for, and when to ask again.

ArduPilot sends a MAVLink port only the streams requested on that port (SET_MESSAGE_INTERVAL,
REQUEST_DATA_STREAM, or the port's SRn_ parameters), as QGC and MAVProxy know: a ground station
that never asks sees heartbeats and nothing else. `StreamRequests` decides, from what the view
holds (no I/O here): ask when a vehicle is found or comes back, and again every `retry_s` while
its position or attitude is missing or stale (a request sent before the autopilot was ready is
dropped; a rebooted autopilot forgets every request).
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, field

#: message id -> the rate (Hz) the ground asks for
DEFAULT_RATES_HZ: Mapping[int, float] = {
    32: 10.0,  # LOCAL_POSITION_NED
    33: 10.0,  # GLOBAL_POSITION_INT
    30: 10.0,  # ATTITUDE (yaw: the bearing of the companion's estimates is in its body frame)
    1: 1.0,  # SYS_STATUS (battery)
}
#: a position or attitude older than this counts as missing
STALE_S = 3.0
#: asked again at most this often while something is missing
RETRY_S = 5.0


@dataclass
class StreamRequests:
    """Per system: when streams were last asked for (see the module docstring)."""

    rates_hz: Mapping[int, float] = field(default_factory=lambda: dict(DEFAULT_RATES_HZ))
    stale_s: float = STALE_S
    retry_s: float = RETRY_S
    _asked_s: dict[int, float] = field(default_factory=dict)
    requests_sent: int = 0

    def due(
        self, sysid: int, now_s: float, position_t_s: float, attitude_t_s: float, back: bool
    ) -> bool:
        """Should the ground ask `sysid` for its streams now? (`back`: it was lost until now)"""
        last = self._asked_s.get(sysid)
        if last is None or back:
            return self._ask(sysid, now_s)
        fresh = all(
            math.isfinite(t) and now_s - t <= self.stale_s for t in (position_t_s, attitude_t_s)
        )
        if fresh or now_s - last < self.retry_s:
            return False
        return self._ask(sysid, now_s)

    def intervals_us(self) -> list[tuple[int, float]]:
        """(message id, interval in microseconds) for SET_MESSAGE_INTERVAL, one per stream."""
        return [(msg_id, 1e6 / rate) for msg_id, rate in self.rates_hz.items()]

    def _ask(self, sysid: int, now_s: float) -> bool:
        self._asked_s[sysid] = now_s
        self.requests_sent += 1
        return True
