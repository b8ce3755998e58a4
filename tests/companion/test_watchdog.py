"""The setpoint gate on its own: fresh states only, the pilot and the ground station win, and
the events say when commanding starts, stops and resumes (each change once)."""

from __future__ import annotations

from dataclasses import replace

from companion.autopilot import AutopilotState
from companion.core.types import OwnState
from companion.watchdog import Transition, Watchdog


def _state(t_s: float = 10.0, **kw) -> AutopilotState:
    own = OwnState(t_s, 0.1, 0.0, 0.3, 1.0, 2.0, 2.0)
    base = AutopilotState(t_s, own, 0.1, 0.0, True, "GUIDED", True, True, landed="in_air")
    return replace(base, **kw)


def test_only_a_fresh_state_over_a_live_link_is_commanded_from():
    dog = Watchdog(stale_state_s=0.5)
    s = _state(10.0)
    assert dog.fresh(s, 10.4) is s
    assert dog.fresh(s, 10.6) is None and dog.blind_reason(s) == "state_stale"
    down = replace(s, link_ok=False)
    assert dog.fresh(down, 10.0) is None and dog.blind_reason(down) == "link_down"
    assert dog.fresh(None, 10.0) is None and dog.blind_reason(None) == "link_down"


def test_the_pilot_and_the_ground_station_win():
    dog = Watchdog(stale_state_s=0.5)
    s = _state()
    assert dog.refusal(s, s, paused=False) == ""
    assert dog.refusal(s, s, paused=True) == "paused"
    assert dog.refusal(replace(s, armed=False), None, paused=False) == "disarmed"
    # the link's latest heartbeat says the pilot switched modes: that wins over the sample
    assert dog.refusal(s, replace(s, guided=False), paused=False) == "not_guided"
    assert dog.refusal(replace(s, landed="takeoff"), None, paused=False) == "not_airborne"


def test_transitions_are_reported_once_and_the_heading_is_held_while_commanding():
    dog = Watchdog(stale_state_s=0.5)
    assert dog.withhold("disarmed") == Transition("waiting", "disarmed")
    assert dog.withhold("disarmed") is None  # the same reason again: no new event
    assert not dog.commanding
    assert dog.release(0.3) == Transition("commanding_started", "after disarmed")
    assert dog.commanding and dog.held_yaw_rad == 0.3
    assert dog.release(1.2) is None and dog.held_yaw_rad == 0.3  # the heading stays held
    assert dog.withhold("paused") == Transition("commanding_stopped", "paused")
    assert dog.held_yaw_rad is None
    assert dog.release(1.2) == Transition("commanding_resumed", "after paused")
    assert dog.held_yaw_rad == 1.2
    dog.link_lost()
    assert dog.held_yaw_rad is None
