"""Boot stock ArduPilot SITL fast: simulated time sped up until its EKF has a position.

A cold ArduPilot Copter SITL needs about 42 s of simulated time before its EKF uses GPS
(LOCAL_POSITION_NED flows, GUIDED arming works). `SpeedupBoot` raises `SIM_SPEEDUP` (a
parameter of the SITL build, settable at run time) to `boot_speedup` as soon as the vehicle
answers, and sets it back to `run_speedup` once the EKF's position flows; `done` says when the
vehicle is booted and runs at the run's speed. It is fed MAVLink messages and asked what to send
(no I/O here), so the truth bridge and the tests drive it over their own links.
"""

from __future__ import annotations

import math
from typing import Any

SPEEDUP_PARAM = "SIM_SPEEDUP"
MAV_PARAM_TYPE_REAL32 = 9
#: a PARAM_SET not echoed within this long is sent again
RESEND_S = 0.5


class SpeedupBoot:
    """What to send to boot one SITL fast, from what it said (see the module docstring)."""

    def __init__(self, boot_speedup: float = 10.0, run_speedup: float = 1.0) -> None:
        if boot_speedup <= 0 or run_speedup <= 0:
            raise ValueError("speed-ups must be positive")
        self.boot_speedup, self.run_speedup = float(boot_speedup), float(run_speedup)
        self.speedup: float | None = None  #: SIM_SPEEDUP as the vehicle last echoed it
        self.position_seen = False  #: LOCAL_POSITION_NED arrived: the EKF uses GPS
        self._last_sent_s = -math.inf

    @property
    def wanted(self) -> float:
        """The speed-up the vehicle should run at now."""
        return self.run_speedup if self.position_seen else self.boot_speedup

    @property
    def done(self) -> bool:
        """Booted (a position flows) and back at the run's speed (or never sped up)."""
        if not self.position_seen:
            return False
        if self.boot_speedup == self.run_speedup and self.speedup is None:
            return True  # nothing was changed
        return self.speedup is not None and math.isclose(self.speedup, self.run_speedup)

    def feed(self, msg: Any) -> None:
        """One message of the vehicle's (any type)."""
        kind = msg.get_type()
        if kind == "LOCAL_POSITION_NED":
            self.position_seen = True
        elif kind == "PARAM_VALUE" and _param_id(msg.param_id) == SPEEDUP_PARAM:
            self.speedup = float(msg.param_value)

    def param_set_due(self, now_s: float) -> float | None:
        """The SIM_SPEEDUP value to PARAM_SET now (None: nothing to send)."""
        if self.boot_speedup == self.run_speedup and self.speedup is None:
            return None  # real-time boot: leave the parameter alone
        if self.speedup is not None and math.isclose(self.speedup, self.wanted):
            return None
        if now_s - self._last_sent_s < RESEND_S:
            return None
        self._last_sent_s = now_s
        return self.wanted


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00")
