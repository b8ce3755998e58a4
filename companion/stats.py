"""The counters a running daemon keeps, shared by its parts (radio link, admission, loops).

One plain dataclass: the daemon, `RadioLink` and `FrameAdmission` increment it; the daemon logs
it (as a dict) in its `stopping` event and on /reject records.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

#: how the daemon's parts report an event: `event(kind, message="", **detail)` (log + flight log)
EventSink = Callable[..., Any]


@dataclass
class DaemonStats:
    """Counters a running daemon keeps (also logged to the flight log on /reject and /event)."""

    states: int = 0
    transmitted: int = 0
    received: int = 0
    rejected: Counter[str] = field(default_factory=Counter)
    own_state_rejected: Counter[str] = field(default_factory=Counter)  #: per sanity reason
    own_echoes: int = 0
    brain_steps: int = 0
    setpoints: int = 0
    setpoints_withheld: Counter[str] = field(default_factory=Counter)
    brain_ignored: int = 0
    brain_no_slot: int = 0
    brain_gated: int = 0
    brain_resets: int = 0
    links_lost: int = 0
    radio_restarts: int = 0
    link_detection_delays_s: list[float] = field(default_factory=list)
