"""The companion's MAVLink schema: what a swarmlink companion says to a ground station, and what
the ground may ask of it. Written once here: the companion (companion/autopilot/gcs.py,
companion/operator.py) and the ground (ground/companion_link.py) both import it.

- the companion is component 191 (`MAV_COMP_ID_ONBOARD_COMPUTER`) of its vehicle's system, and
  heartbeats as `MAV_TYPE_ONBOARD_CONTROLLER`;
- its STATUSTEXTs start with `TEXT_PREFIX`;
- a neighbour's estimate goes out as four NAMED_VALUE_FLOATs named by `estimate_name` (prefix
  and the neighbour's swarm id): `R` range (m), `B` bearing from the nose (deg), `RSD` / `BSD`
  their standard deviations (m, deg);
- the ground's commands are COMMAND_LONG `MAV_CMD_USER_1..4` (common dialect: a stock GCS sends
  them without custom code), its parameters the `SWL_*` names of `PARAMS` (REAL32).
"""

from __future__ import annotations

COMPANION_COMPONENT = 191  #: MAV_COMP_ID_ONBOARD_COMPUTER
MAV_TYPE_ONBOARD_CONTROLLER = 18
TEXT_PREFIX = "SWL: "

#: ground command name -> the MAV_CMD the companion handles (MAV_CMD_USER_1..4)
COMMANDS = {"pause": 31010, "resume": 31011, "handback": 31012, "land": 31013}

#: the companion's GCS parameters (names as a GCS's parameter editor shows them) -> what they set
PARAMS = {
    "SWL_AVOID": "collision avoidance on (1) / off (0)",
    "SWL_SPEED": "nominal speed, m/s",
    "SWL_D_SAFE": "d_safe of the wall rule M1, m",
    "SWL_MAX_SPEED": "setpoint speed clamp, m/s",
    "SWL_SHUTDOWN": "shutdown action: 0 land, 1 hold, 2 handback",
    "SWL_HYPOTHESES": "EKFs per neighbour (1 = the paper)",
}

#: NAMED_VALUE_FLOAT name prefix of an estimate value -> (its SI field, sent in degrees)
ESTIMATE_VALUES = {
    "R": ("range_m", False),
    "B": ("bearing_rad", True),
    "RSD": ("range_sd_m", False),
    "BSD": ("bearing_sd_rad", True),
}


def estimate_name(prefix: str, neighbour_id: int) -> str:
    """The NAMED_VALUE_FLOAT name of one estimate value (`R9`, `BSD12`, ...)."""
    if prefix not in ESTIMATE_VALUES:
        raise ValueError(f"unknown estimate prefix {prefix!r}; known: {', '.join(ESTIMATE_VALUES)}")
    return f"{prefix}{neighbour_id}"
