"""The ground's reading of what a swarmlink companion says on MAVLink, and what it may ask of it.

The schema itself (component, text prefix, estimate names, commands, parameters) is
`companion.mavlink_schema`, which the companion's side (companion/autopilot/gcs.py,
companion/operator.py) imports too. The ground reads:

- HEARTBEAT from component 191, type `MAV_TYPE_ONBOARD_CONTROLLER`: `system_status` STANDBY
  (not commanding), ACTIVE (commanding), CRITICAL (own state stale, autopilot link or radio
  down); `COMPANION_STATES` names them;
- STATUSTEXT from component 191, text prefixed `SWL: `;
- NAMED_VALUE_FLOAT from component 191, one neighbour's estimate as four values named by the
  neighbour's swarm id N: `RN` range (m), `BN` bearing (deg, in the companion's body frame: 0
  ahead, positive to the right), `RSDN` / `BSDN` their standard deviations (m, deg). The four go
  out together; `time_boot_ms` is the companion's. The neighbour's swarm id is its MAVLink system
  id (a swarm flies with system id = swarm id, as `swarmlink sim` does).

The ground sends, to component 191 of one system or of every companion:

- COMMAND_LONG `MAV_CMD_USER_1` (31010) pause avoidance (stop commanding), `MAV_CMD_USER_2`
  (31011) resume, `USER_3` (31012) hand back, `USER_4` (31013) land; answered by COMMAND_ACK;
- PARAM_SET of a `SWL_*` parameter (REAL32), answered by PARAM_VALUE with the value now in
  force (the old one when refused), PARAM_REQUEST_LIST / PARAM_REQUEST_READ.
"""

from __future__ import annotations

import functools
import math
import re
from dataclasses import dataclass
from typing import Any

from companion.mavlink_schema import (  # noqa: F401 - the schema, re-exported for the ground
    COMMANDS,
    COMPANION_COMPONENT,
    ESTIMATE_VALUES,
    MAV_TYPE_ONBOARD_CONTROLLER,
    PARAMS,
    TEXT_PREFIX,
)

AUTOPILOT_COMPONENT = 1  #: MAV_COMP_ID_AUTOPILOT1
MAV_TYPE_GCS = 6

#: HEARTBEAT system_status -> what the companion is doing
COMPANION_STATES = {
    0: "uninit",
    1: "booting",
    2: "calibrating",
    3: "standby",
    4: "active",
    5: "critical",
    6: "emergency",
    7: "poweroff",
    8: "terminating",
}

_PREFIXES = "|".join(sorted(ESTIMATE_VALUES, key=len, reverse=True))  # RSD before R
_ESTIMATE_NAME = re.compile(rf"^({_PREFIXES})(\d{{1,3}})$")


@dataclass(frozen=True, slots=True)
class EstimateValue:
    """One NAMED_VALUE_FLOAT of an estimate: which neighbour, which field, its SI value."""

    neighbour_id: int
    field: str  #: "range_m", "bearing_rad", "range_sd_m" or "bearing_sd_rad"
    value: float
    time_boot_ms: int


@functools.lru_cache(maxsize=4096)
def _estimate_name(name: str | bytes) -> tuple[int, str, bool] | None:
    """(neighbour id, field, in degrees) of a value name, or None; cached: a swarm of N uses
    only 4 (N - 1) names, and the ground reads thousands of them a second."""
    if isinstance(name, bytes):
        name = name.decode("ascii", "replace")
    m = _ESTIMATE_NAME.match(name.rstrip("\x00").strip())
    if m is None:
        return None
    field, degrees = ESTIMATE_VALUES[m[1]]
    return int(m[2]), field, degrees


def decode_estimate(name: str | bytes, value: float, time_boot_ms: int) -> EstimateValue | None:
    """A NAMED_VALUE_FLOAT's fields as an estimate value (degrees turned to radians); None if
    the name is not one of the companion's or the value not a finite number."""
    parsed = _estimate_name(name)
    if parsed is None or not math.isfinite(float(value)):
        return None
    neighbour_id, field, degrees = parsed
    v = math.radians(float(value)) if degrees else float(value)
    return EstimateValue(neighbour_id, field, v, int(time_boot_ms))


def decode_estimate_value(msg: Any) -> EstimateValue | None:
    """`decode_estimate` of a NAMED_VALUE_FLOAT message."""
    return decode_estimate(msg.name, msg.value, msg.time_boot_ms)


def companion_text(text: str) -> str:
    """A STATUSTEXT's text without the companion's prefix."""
    text = text.rstrip("\x00")
    return text[len(TEXT_PREFIX) :] if text.startswith(TEXT_PREFIX) else text


def param_name(raw: Any) -> str:
    """A PARAM_VALUE / PARAM_SET param_id as text (16 bytes, NUL-padded)."""
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).rstrip("\x00")


def command_id(name: str) -> int:
    """The MAV_CMD of a ground command by name (`pause`, `resume`, ...); ValueError if none."""
    try:
        return COMMANDS[name]
    except KeyError:
        raise ValueError(f"unknown command {name!r}; known: {', '.join(COMMANDS)}") from None
