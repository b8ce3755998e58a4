"""What the daemon does for its ground station: parameters set live, pause / resume / hand back /
land, and the status its heartbeat shows.

The protocol side (STATUSTEXT, NAMED_VALUE_FLOAT estimates, PARAM_*, COMMAND_LONG answered with
COMMAND_ACK) is `companion.operator.OperatorLink` over `companion.autopilot.gcs`; this module is
the daemon's half of it: the handlers a command or a parameter set runs, and the `paused` switch
the daemon's watchdog reads. It holds no loop state of the daemon: it asks the daemon through
the callables it is built with (its configuration, whether it is healthy and commanding) and
hands a validated new configuration back through `reconfigure`.

A backend without a GCS side (MAVSDK) still has a `GroundControl`: nothing can pause it then,
and events and estimates go nowhere.
"""

from __future__ import annotations

import logging
from collections.abc import Awaitable, Callable, Sequence
from pathlib import Path
from typing import Any

from companion.autopilot import Autopilot
from companion.autopilot.codec import mavlink2
from companion.autopilot.errors import AutopilotError
from companion.config import CompanionConfig, write_config
from companion.core.brain import NeighbourDiagnostics
from companion.operator import (
    MAV_CMD_HANDBACK,
    MAV_CMD_LAND,
    MAV_CMD_PAUSE,
    MAV_CMD_RESUME,
    DaemonParams,
    OperatorLink,
    Param,
)
from companion.stats import EventSink

log = logging.getLogger(__name__)

__all__ = ["GroundControl"]


class GroundControl:
    """The daemon's answers to its ground station, and whether the ground station paused it.

    `get_cfg` is the daemon's configuration now; `reconfigure(new_cfg, field)` makes a validated
    configuration (with `field` changed) the daemon's; `healthy()` says the daemon sees (a fresh
    own state) and hears (the radio is up); `commanding()` that a setpoint streams now;
    `rejected()` counts the radio messages refused so far. With `save_params`, a parameter set
    from the ground is also written to `config_path`.
    """

    def __init__(
        self,
        *,
        get_cfg: Callable[[], CompanionConfig],
        reconfigure: Callable[[CompanionConfig, str], None],
        healthy: Callable[[], bool],
        commanding: Callable[[], bool],
        rejected: Callable[[], int],
        event: EventSink,
        clock: Callable[[], float],
        config_path: str | Path | None = None,
        save_params: bool = False,
    ) -> None:
        self._get_cfg = get_cfg
        self._reconfigure = reconfigure
        self._healthy = healthy
        self._commanding = commanding
        self._rejected = rejected
        self._event = event
        self._clock = clock
        self.config_path = config_path
        self.save_params = save_params
        self.autopilot: Autopilot | None = None
        self.paused = False  #: the ground station paused commanding (MAV_CMD_USER_1)
        self.operator: OperatorLink | None = None  #: the GCS side, when the backend has one

    # -- lifecycle ------------------------------------------------------------------------------

    def start(self, autopilot: Autopilot) -> None:
        """Serve the ground station on `autopilot`'s link (if its backend can carry a GCS side)."""
        self.autopilot = autopilot
        if not OperatorLink.supported(autopilot):
            log.info("no GCS side on the %s backend", self._get_cfg().autopilot.backend)
            return
        self.operator = OperatorLink(
            autopilot, self.params(), self.commands(), clock=self._clock, status=self.status,
            rejected=self._rejected,
        )  # fmt: skip
        self.operator.start()

    def params(self) -> DaemonParams:
        """The SWL_* parameters a GCS may list, read and set (`companion.operator.PARAMS`)."""
        return DaemonParams(self._get_cfg, self._apply_param, self._param_refused)

    def commands(self) -> dict[int, Callable[[Sequence[float]], Any]]:
        """COMMAND_LONG id -> its handler (a MAV_RESULT, or an awaitable of one)."""
        return {
            MAV_CMD_PAUSE: self._cmd_pause,
            MAV_CMD_RESUME: self._cmd_resume,
            MAV_CMD_HANDBACK: self._cmd_handback,
            MAV_CMD_LAND: self._cmd_land,
        }

    async def close(self) -> None:
        if self.operator is not None:
            await self.operator.close()
            self.operator = None

    # -- what the daemon tells the ground station -----------------------------------------------

    def on_event(self, kind: str, message: str) -> None:
        """A daemon event: a STATUSTEXT if an operator should know (`companion.operator.TEXTS`)."""
        if self.operator is not None:
            self.operator.on_event(kind, message)

    def set_neighbours(self, neighbours: Sequence[NeighbourDiagnostics]) -> None:
        """The neighbours tracked now (their estimates go out as NAMED_VALUE_FLOAT)."""
        if self.operator is not None:
            self.operator.set_neighbours(neighbours)

    def status(self) -> int:
        """HEARTBEAT system_status: CRITICAL when blind or deaf, ACTIVE while commanding."""
        if not self._healthy():
            return mavlink2.MAV_STATE_CRITICAL
        if self._commanding():
            return mavlink2.MAV_STATE_ACTIVE
        return mavlink2.MAV_STATE_STANDBY

    # -- parameters -----------------------------------------------------------------------------

    def _apply_param(
        self, new_cfg: CompanionConfig, param: Param, old: Any, new: Any, source: str
    ) -> None:
        """A parameter set from the ground, already validated: in force from the next step."""
        self._reconfigure(new_cfg, param.field)
        self._event("param_set", f"{param.name} {old} -> {new}", name=param.name,
                    old=old, new=new, source=source)  # fmt: skip
        if self.save_params and self.config_path is not None:
            try:
                write_config(new_cfg, Path(self.config_path))
            except OSError as exc:
                self._event("param_save_failed", f"{self.config_path}: {exc}")

    def _param_refused(self, param: Param, value: float, why: str, source: str) -> None:
        self._event("param_refused", f"{param.name} = {value:g}: {why}", name=param.name,
                    value=value, source=source)  # fmt: skip

    # -- commands -------------------------------------------------------------------------------

    def _set_paused(self, paused: bool, why: str) -> None:
        if self.paused != paused:
            self.paused = paused
            self._event("paused" if paused else "unpaused", why)

    def _cmd_pause(self, params: Sequence[float]) -> int:
        self._set_paused(True, "paused by the ground station")
        return mavlink2.MAV_RESULT_ACCEPTED

    def _cmd_resume(self, params: Sequence[float]) -> int:
        self._set_paused(False, "resumed by the ground station")
        return mavlink2.MAV_RESULT_ACCEPTED

    async def _cmd_handback(self, params: Sequence[float]) -> int:
        self._set_paused(True, "handed back by the ground station")
        return await self._ground_action("handback", lambda ap: ap.hold())

    async def _cmd_land(self, params: Sequence[float]) -> int:
        self._set_paused(True, "landing for the ground station")
        return await self._ground_action("land", lambda ap: ap.land())

    async def _ground_action(
        self, name: str, action: Callable[[Autopilot], Awaitable[None]]
    ) -> int:
        ap = self.autopilot
        if ap is None:
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
        try:
            await action(ap)
        except AutopilotError as exc:
            self._event("ground_command_failed", f"{name}: {exc}")
            return mavlink2.MAV_RESULT_FAILED
        self._event("ground_command", name, mode=ap.mode if hasattr(ap, "mode") else "")
        return mavlink2.MAV_RESULT_ACCEPTED
