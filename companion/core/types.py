"""Value types that cross the boundary of the core: own state, messages, receptions, commands.

Frames: the body frame is x forward, y right, z down; yaw is the heading from north, clockwise
seen from above (the NED convention the autopilot reports). The local frame is north-east.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass


class Rule(enum.IntEnum):
    """Which rule of the room task produced a command (paper sec. 5.1)."""

    NONE = 0  #: previous command kept at nominal speed
    M1 = 1  #: wall rule: close to a border and approaching it
    M2 = 2  #: collision-cone escape
    FALLBACK = 3  #: no escape velocity found: the documented fallback (stop)


@dataclass(frozen=True, slots=True)
class OwnState:
    """What one drone knows about itself at time `t_s` (from its autopilot)."""

    t_s: float
    vx_body_mps: float
    vy_body_mps: float
    yaw_rad: float
    height_m: float
    north_m: float = 0.0  #: local position, for the wall rule
    east_m: float = 0.0
    #: the autopilot's yaw rate (rad/s, positive clockwise seen from above as yaw is); the
    #: filter predicts with it under `BrainParams.yaw_rate_model` (0: a source without one)
    yaw_rate_radps: float = 0.0


@dataclass(frozen=True, slots=True)
class NeighbourMessage:
    """A decoded swarm message: what a neighbour says about itself."""

    sender_id: int
    seq: int
    vx_body_mps: float
    vy_body_mps: float
    yaw_rad: float
    height_m: float
    flags: int = 0


@dataclass(frozen=True, slots=True)
class Reception:
    """A message as heard by this drone: when, and how strong (RSSI) or how far (UWB range)."""

    message: NeighbourMessage
    rx_time_s: float
    rssi_dbm: float | None = None
    range_m: float | None = None


@dataclass(frozen=True, slots=True)
class VelocityCommand:
    """A horizontal velocity setpoint in the body frame, and the rule that chose it."""

    vx_body_mps: float
    vy_body_mps: float
    rule: Rule = Rule.NONE
