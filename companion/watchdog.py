"""The daemon's setpoint gate, as a pure object: may a setpoint go out now, and if not why.

No setpoint goes out unless the autopilot link is up and its state fresh, the vehicle is armed
in its guided mode (the pilot's mode change wins at once) and airborne, and the ground station
has not paused it. The watchdog keeps what that decision remembers (why setpoints are withheld,
whether one ever went out, the heading held while commanding, when the last good state came);
it reads no clock and does no I/O: the daemon passes the times in and turns the transitions it
returns into events.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

from companion.autopilot import AutopilotState


class Transition(NamedTuple):
    """A change the daemon reports as an event: `kind` and its message."""

    kind: str
    message: str


@dataclass
class Watchdog:
    """The gate's memory and its rules (see the module docstring)."""

    stale_state_s: float  #: an own state older than this is not commanded from
    withheld: str = "starting"  #: why setpoints are withheld now ("" = commanding)
    commanded: bool = False  #: a setpoint went out at least once
    held_yaw_rad: float | None = None  #: the heading held while commanding (None: not yet)
    last_good_state_t_s: float | None = None  #: when the link last gave a good state

    @property
    def commanding(self) -> bool:
        """Setpoints are going out."""
        return self.commanded and not self.withheld

    def fresh(self, state: AutopilotState | None, now_s: float) -> AutopilotState | None:
        """`state` if the link is up and it is younger than `stale_state_s`, else None."""
        if state is None or not state.link_ok:
            return None
        if now_s - state.own.t_s > self.stale_state_s:
            return None
        return state

    def blind_reason(self, state: AutopilotState | None) -> str:
        """Why there is no fresh state to command from: the link, or the state's age."""
        return "link_down" if state is None or not state.link_ok else "state_stale"

    def refusal(
        self, state: AutopilotState, live: AutopilotState | None, paused: bool,
        stopping: bool = False,
    ) -> str:  # fmt: skip
        """Why no setpoint may go out from this fresh `state` ("" = it may): the daemon is
        stopping (its shutdown action has the vehicle), paused by the ground station, disarmed,
        not guided (the link's `live` heartbeat counts as well as the state sample), or not
        airborne yet (a pilot's take-off must finish first)."""
        if stopping:
            return "stopping"
        if paused:
            return "paused"
        if not state.armed:
            return "disarmed"
        if not state.guided or (live is not None and not live.guided):
            return "not_guided"
        if not state.airborne:
            return "not_airborne"
        return ""

    def withhold(self, reason: str) -> Transition | None:
        """Setpoints stop (or keep stopping) for `reason`; the event when the reason is new."""
        self.held_yaw_rad = None  # when commanding resumes, hold the heading of that moment
        if self.withheld == reason:
            return None
        self.withheld = reason
        # before the first command there is nothing to stop: the daemon is waiting
        return Transition("commanding_stopped" if self.commanded else "waiting", reason)

    def release(self, yaw_rad: float) -> Transition | None:
        """A setpoint goes out: the heading to hold is taken now if none is held; the event
        when commanding (re)starts."""
        if self.held_yaw_rad is None:
            self.held_yaw_rad = yaw_rad
        if not self.withheld:
            return None
        kind = "commanding_resumed" if self.commanded else "commanding_started"
        event = Transition(kind, f"after {self.withheld}")
        self.withheld = ""
        self.commanded = True
        return event

    def link_lost(self) -> None:
        """The autopilot went silent: the heading held is forgotten."""
        self.held_yaw_rad = None

    def state_seen(self, t_s: float) -> None:
        """A good state arrived over the link at `t_s`."""
        self.last_good_state_t_s = t_s
