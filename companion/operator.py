"""The daemon's side of the ground station: what a stock GCS sees of it and may change.

`OperatorLink` connects a running daemon to `companion.autopilot.gcs.GcsComponent` on the
autopilot link (pymavlink backend; the MAVSDK backend has no GCS side):

- status: HEARTBEAT system_status STANDBY (not commanding), ACTIVE (commanding), CRITICAL (own
  state stale, autopilot link or radio down);
- events -> STATUSTEXT (`TEXTS`: commanding started/stopped and why, neighbour found/lost,
  radio down/up, refused messages rising, parameter changes);
- estimates -> NAMED_VALUE_FLOAT (range, bearing and their standard deviations, from each
  filter's covariance);
- parameters (`PARAMS`): applied live by validating a new configuration (the same range checks
  as the config file, cross-field ones too), logged as `param_set` / `param_refused` events,
  optionally written back to the config file;
- commands: MAV_CMD_USER_1 pause, USER_2 resume, USER_3 hand back, USER_4 land (their ids and
  the parameters' names are the schema's, `companion.mavlink_schema`).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from companion.autopilot.codec import mavlink2
from companion.autopilot.gcs import Estimate, GcsComponent
from companion.config import CompanionConfig
from companion.core.brain import NeighbourDiagnostics
from companion.core.state import X, Y
from companion.mavlink_schema import COMMANDS
from companion.mavlink_schema import PARAMS as PARAM_DOCS

log = logging.getLogger(__name__)

SEV = mavlink2  # MAV_SEVERITY_* live there
TICK_S = 0.25  #: how often estimates and status are refreshed
REJECT_TEXT_EVERY = 10  #: a STATUSTEXT each time the refused-message count grows by this

MAV_CMD_PAUSE = COMMANDS["pause"]  #: MAV_CMD_USER_1: stop commanding (holds in guided)
MAV_CMD_RESUME = COMMANDS["resume"]  #: MAV_CMD_USER_2: command again (guided, armed, airborne)
MAV_CMD_HANDBACK = COMMANDS["handback"]  #: MAV_CMD_USER_3: position hold (LOITER / Hold), paused
MAV_CMD_LAND = COMMANDS["land"]  #: MAV_CMD_USER_4: land where it is, paused

_SHUTDOWN = ("land", "hold", "handback")


@dataclass(frozen=True)
class Param:
    """One GCS parameter: its MAVLink name, the config field, its encoding as a float."""

    name: str
    section: str
    field: str
    kind: str  #: "float", "bool", "int" or "shutdown" (0 land, 1 hold, 2 handback)
    doc: str

    def to_float(self, cfg: CompanionConfig) -> float:
        value = cfg.in_force(self.section, self.field)  # a method's value where it sets one
        if self.kind == "shutdown":
            return float(_SHUTDOWN.index(value))
        return float(value)

    def from_float(self, value: float) -> Any:
        if not math.isfinite(value):
            raise ValueError(f"{value} is not a number")
        if self.kind == "float":  # a GCS sends REAL32: 0.8 arrives as 0.800000011920929
            return float(str(np.float32(value)))
        if value != round(value):
            raise ValueError(f"{value:g} is not a whole number")
        n = int(round(value))
        if self.kind == "bool":
            if n not in (0, 1):
                raise ValueError(f"{n} is not 0 (off) or 1 (on)")
            return bool(n)
        if self.kind == "shutdown":
            if not 0 <= n < len(_SHUTDOWN):
                raise ValueError(f"{n} is not 0 (land), 1 (hold) or 2 (handback)")
            return _SHUTDOWN[n]
        return n


#: each GCS parameter of the schema -> (config section, field, encoding)
_BINDINGS = {
    "SWL_AVOID": ("task", "avoidance", "bool"),
    "SWL_SPEED": ("task", "nominal_speed_mps", "float"),
    "SWL_D_SAFE": ("task", "safe_distance_m", "float"),
    "SWL_MAX_SPEED": ("safety", "max_speed_mps", "float"),
    "SWL_SHUTDOWN": ("safety", "shutdown_action", "shutdown"),
    "SWL_HYPOTHESES": ("ekf", "hypotheses", "int"),
}
PARAMS: tuple[Param, ...] = tuple(Param(n, *_BINDINGS[n], doc) for n, doc in PARAM_DOCS.items())


class DaemonParams:
    """The `ParamTable` of a daemon: reads its config, applies a set through `apply`."""

    def __init__(
        self,
        get_cfg: Callable[[], CompanionConfig],
        apply: Callable[[CompanionConfig, Param, Any, Any, str], None],
        refused: Callable[[Param, float, str, str], None] | None = None,
    ) -> None:
        self._get_cfg = get_cfg
        self._apply = apply
        self._refused = refused
        self._by_name = {p.name: p for p in PARAMS}

    def names(self) -> list[str]:
        return [p.name for p in PARAMS]

    def get(self, name: str) -> float:
        return self._by_name[name].to_float(self._get_cfg())

    def set(self, name: str, value: float, source: str) -> float:
        param = self._by_name[name]  # KeyError: unknown
        try:
            new_cfg, old_value, new_value = self._validated(param, value)
        except ValueError as exc:
            if self._refused is not None:
                self._refused(param, value, str(exc), source)
            raise
        self._apply(new_cfg, param, old_value, new_value, source)
        return param.to_float(new_cfg)

    def _validated(self, param: Param, value: float) -> tuple[CompanionConfig, Any, Any]:
        """The configuration with `param` set to `value`; ValueError (why) if it is refused."""
        cfg = self._get_cfg()
        new_value = param.from_float(value)
        old_value = cfg.in_force(param.section, param.field)
        # only what was set: keys left unset keep taking task.method's values (companion.config)
        data = cfg.model_dump(exclude_unset=True)
        data.setdefault(param.section, {})[param.field] = new_value
        try:
            new_cfg = CompanionConfig.model_validate(data)
        except ValueError as exc:  # pydantic's ValidationError is a ValueError
            errors = getattr(exc, "errors", None)
            why = "; ".join(e["msg"] for e in errors()) if callable(errors) else str(exc)
            raise ValueError(why) from exc
        return new_cfg, old_value, new_value


def estimate_of(n: NeighbourDiagnostics) -> Estimate:
    """Range, bearing and their 1-sigma from the filter's position covariance (linearised).

    Plain floats: the daemon calls this for every neighbour at every step (numpy's per-call cost
    was the daemon's largest item outside the Brain).
    """
    x, y = float(n.x[X]), float(n.x[Y])
    P = n.P
    pxx, pxy, pyy = float(P[X, X]), 0.5 * (float(P[X, Y]) + float(P[Y, X])), float(P[Y, Y])
    r2 = max(x * x + y * y, 1e-9)
    var_r = (x * x * pxx + 2.0 * x * y * pxy + y * y * pyy) / r2  # J_r = (x, y) / r
    var_b = (y * y * pxx - 2.0 * x * y * pxy + x * x * pyy) / (r2 * r2)  # J_b = (-y, x) / r^2
    return Estimate(
        sender_id=n.sender_id,
        range_m=float(n.range_m),
        bearing_rad=float(n.bearing_rad),
        range_sd_m=math.sqrt(max(var_r, 0.0)),
        bearing_sd_rad=math.sqrt(max(var_b, 0.0)),
    )


#: daemon event -> (severity, text); `{m}` is the event's message
TEXTS: dict[str, tuple[int, str]] = {
    "commanding_started": (SEV.MAV_SEVERITY_NOTICE, "commanding"),
    "commanding_resumed": (SEV.MAV_SEVERITY_NOTICE, "commanding again ({m})"),
    "commanding_stopped": (SEV.MAV_SEVERITY_WARNING, "stopped commanding: {m}"),
    "neighbour_new": (SEV.MAV_SEVERITY_INFO, "{m}"),
    "neighbour_lost": (SEV.MAV_SEVERITY_INFO, "{m}"),
    "radio_error": (SEV.MAV_SEVERITY_ERROR, "radio down: {m}"),
    "radio_up": (SEV.MAV_SEVERITY_NOTICE, "radio up"),
    "link_restored": (SEV.MAV_SEVERITY_NOTICE, "autopilot link back"),
    "param_set": (SEV.MAV_SEVERITY_NOTICE, "{m}"),
    "paused": (SEV.MAV_SEVERITY_NOTICE, "{m}"),
    "own_state_rejected": (SEV.MAV_SEVERITY_WARNING, "{m}"),
    "filter_reset": (SEV.MAV_SEVERITY_WARNING, "{m}"),
    "started": (SEV.MAV_SEVERITY_INFO, "started"),
    "stopping": (SEV.MAV_SEVERITY_NOTICE, "stopping: {m}"),
}


class OperatorLink:
    """Wires a daemon to the GCS: texts from events, status, estimates, params, commands."""

    def __init__(
        self,
        autopilot: Any,
        params: DaemonParams,
        commands: dict[int, Callable[[Sequence[float]], Any]],
        *,
        clock: Callable[[], float],
        status: Callable[[], int],
        rejected: Callable[[], int],
    ) -> None:
        self.autopilot = autopilot
        self.clock = clock
        self._status = status
        self._rejected = rejected
        self._next_reject_text = REJECT_TEXT_EVERY
        self._t0 = clock()
        self.gcs = GcsComponent(autopilot, params, commands, now_s=clock())
        autopilot.gcs_listener = lambda msg: self.gcs.handle(msg, self.clock())
        autopilot.on_heartbeat = self.gcs.count_heartbeat
        self._task: asyncio.Task[None] | None = None

    @staticmethod
    def supported(autopilot: Any) -> bool:
        """True when the autopilot link can carry a GCS side (the pymavlink backend)."""
        return hasattr(autopilot, "gcs_listener") and hasattr(autopilot, "send_message")

    def start(self) -> None:
        self._task = asyncio.get_running_loop().create_task(self._loop(), name="operator")

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._task
        # the last word: whatever it did, the companion no longer commands the vehicle
        self.autopilot.system_status = self._status()
        self.autopilot.send_heartbeat()
        await self.gcs.close()
        self.autopilot.gcs_listener = None
        self.autopilot.on_heartbeat = None

    def on_event(self, kind: str, message: str) -> None:
        """A daemon event: a STATUSTEXT if an operator should know."""
        entry = TEXTS.get(kind)
        if entry is not None:
            severity, template = entry
            self.gcs.status_text(self.clock(), severity, template.format(m=message))

    def set_neighbours(self, neighbours: Sequence[NeighbourDiagnostics]) -> None:
        self.gcs.set_estimates([estimate_of(n) for n in neighbours])

    async def _loop(self) -> None:
        while True:
            await asyncio.sleep(TICK_S)
            now = self.clock()
            self.autopilot.system_status = self._status()
            rejected = self._rejected()
            if rejected >= self._next_reject_text:
                self.gcs.status_text(
                    now, SEV.MAV_SEVERITY_WARNING, f"{rejected} radio messages refused"
                )
                while self._next_reject_text <= rejected:
                    self._next_reject_text *= 2  # 10, 20, 40, ...: rising, never a flood
            self.gcs.tick(now, int((now - self._t0) * 1000) & 0xFFFFFFFF)
