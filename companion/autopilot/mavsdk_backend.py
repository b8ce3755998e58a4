"""The MAVSDK 4 backend (PX4): the same interface over `mavsdk.asyncio`, for PX4 users.

MAVSDK 4 is a ctypes binding (no mavsdk_server): `Mavsdk(Configuration(COMPANION_COMPUTER))`
connects, its Telemetry streams become `AutopilotState` samples, its Offboard plugin streams our
velocity setpoints at 20 Hz (LOCAL_NED velocity with the yaw held). MAVSDK's own link timeout is
about 3 s, so silence is detected here from the telemetry itself (`link_timeout_s`, 0.5 s). A
setpoint the caller stops refreshing for `setpoint_hold_s` becomes a zero velocity and offboard
is stopped (PX4 holds). Imported only when the "mavsdk" backend is asked for (the `px4` extra).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import AsyncIterator, Callable
from typing import Any, Unpack

from companion.autopilot.base import Autopilot, LinkOptions
from companion.autopilot.errors import AutopilotError, CommandRejected, LinkLostError

try:
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkError
    from mavsdk.asyncio.plugins.action import ActionAsync
    from mavsdk.asyncio.plugins.offboard import OffboardAsync
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
    from mavsdk.plugins.offboard import VelocityNedYaw
except ImportError as exc:  # pragma: no cover - depends on the installed extras
    raise AutopilotError(
        "the mavsdk backend needs MAVSDK 4 (pip install 'swarmlink[px4]'); "
        "or use the pymavlink backend"
    ) from exc

log = logging.getLogger(__name__)

#: MAVSDK FlightMode names -> the PX4 mode names the pymavlink backend reports
_MODES = {
    "READY": "AUTO.READY",
    "TAKEOFF": "AUTO.TAKEOFF",
    "HOLD": "AUTO.LOITER",
    "MISSION": "AUTO.MISSION",
    "RETURN_TO_LAUNCH": "AUTO.RTL",
    "LAND": "AUTO.LAND",
    "OFFBOARD": "OFFBOARD",
}


#: MAVSDK LandedState names -> AutopilotState.landed
_LANDED = {
    "ON_GROUND": "on_ground",
    "IN_AIR": "in_air",
    "TAKING_OFF": "takeoff",
    "LANDING": "landing",
}


class MavsdkAutopilot(Autopilot):
    """Autopilot over MAVSDK 4 (PX4 OFFBOARD); same behaviour as MavlinkAutopilot."""

    def __init__(self, spec: str, **link: Unpack[LinkOptions]):
        # MAVSDK's Offboard plugin streams the setpoint at its own fixed 20 Hz: the rate is
        # accepted (and checked) so both backends take the same options, but MAVSDK sets it.
        link.setdefault("setpoint_rate_hz", 20.0)
        super().__init__(spec, **link)
        self._mavsdk: Any = None
        self._system: Any = None
        self._telemetry: Any = None
        self._action: Any = None
        self._offboard: Any = None
        self._tasks: list[asyncio.Task[None]] = []
        self._rates: asyncio.Task[None] | None = None  # blocking MAVSDK calls: never cancelled
        self._pv: Any = None
        self._yaw_rad: float | None = None
        self._yaw_rate_radps = 0.0  #: AngularVelocityBody.yaw_rad_s (from ATTITUDE)
        self._armed = False
        self._mode = "UNKNOWN"
        self._range_m: float | None = None
        self._range_t = -math.inf
        self._setpoint_t = -math.inf
        self._commanding = False  # True while a caller's (not our hold) setpoint is streaming
        self._landed = "unknown"

    # -- lifecycle --------------------------------------------------------------------------

    async def open(self) -> None:
        config = Configuration.create_with_component_type(ComponentType.COMPANION_COMPUTER)
        self._mavsdk = Mavsdk(config)
        try:
            await self._mavsdk.add_any_connection(self.endpoint.mavsdk())
        except MavsdkError as exc:
            self._mavsdk.destroy()
            raise AutopilotError(f"MAVSDK cannot open {self.endpoint.mavsdk()}: {exc}") from exc
        self._tasks.append(asyncio.create_task(self._discover()))
        self._tasks.append(asyncio.create_task(self._link_watchdog()))
        self._tasks.append(asyncio.create_task(self._setpoint_hold_loop()))

    async def close(self) -> None:
        if self._rates is not None:  # a MAVSDK call in a thread: let it end before destroy()
            with contextlib.suppress(TimeoutError, MavsdkError):
                await asyncio.wait_for(asyncio.shield(self._rates), 10.0)
        tasks, self._tasks = self._tasks, []
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError, MavsdkError):
                await t
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None

    # -- the backend's part of the interface ----------------------------------------------

    @property
    def link_name(self) -> str:
        return self.endpoint.mavsdk()

    def _no_vehicle_hint(self) -> str:
        return "is PX4 running, and sending to this port?"

    @property
    def armed(self) -> bool:
        return self._armed

    @property
    def mode(self) -> str:
        return self._mode

    def _is_guided(self, mode: str) -> bool:
        return mode == "OFFBOARD"

    async def _send_velocity(self, vn_mps: float, ve_mps: float, yaw_rad: float) -> None:
        self._setpoint_t = self._clock()
        self._commanding = True
        await self._set_velocity(vn_mps, ve_mps, yaw_rad)

    async def set_guided(self) -> None:
        self._need_link()
        yaw = self._yaw_rad or 0.0
        await self._set_velocity(0.0, 0.0, yaw)  # PX4 wants setpoints before OFFBOARD
        self._commanding = False
        await self._call(self._offboard.start(), "offboard start")
        await self._wait_for(lambda: self._mode == "OFFBOARD", 3.0, "mode OFFBOARD")

    async def arm(self) -> None:
        self._need_link()
        await self._call(self._action.arm(), "arm")
        await self._wait_for(lambda: self._armed, 3.0, "the vehicle to report itself armed")

    async def disarm(self, force: bool = False) -> None:
        self._need_link()
        self._commanding = False
        await self._call(self._action.kill() if force else self._action.disarm(), "disarm")
        await self._wait_for(lambda: not self._armed, 3.0, "the vehicle to report disarmed")

    async def _start_takeoff(self, height_m: float) -> None:
        self._need_link()
        await self._call(self._action.set_takeoff_altitude(height_m), "set take-off altitude")
        await self._call(self._action.takeoff(), "take-off")

    async def land(self) -> None:
        self._need_link()
        self._commanding = False
        await self._call(self._action.land(), "land")

    async def hold(self) -> None:
        self._need_link()
        self._commanding = False
        # MAVSDK's hold is PX4's Hold (AUTO.LOITER); its Offboard plugin stops streaming
        # once the vehicle has left OFFBOARD
        await self._call(self._action.hold(), "hold")
        await self._wait_for(lambda: self._mode == "AUTO.LOITER", 3.0, "mode Hold (AUTO.LOITER)")

    # -- internals --------------------------------------------------------------------------

    def _need_link(self) -> None:
        if not self._link_ok or self._system is None:
            raise LinkLostError(f"autopilot link {self.link_name} is down")

    async def _set_velocity(self, vn: float, ve: float, yaw_rad: float) -> None:
        yaw_deg = math.degrees(yaw_rad)
        await self._call(
            self._offboard.set_velocity_ned(VelocityNedYaw(vn, ve, 0.0, yaw_deg)), "setpoint"
        )

    async def _call(self, awaitable: Any, what: str) -> Any:
        try:
            return await awaitable
        except MavsdkError as exc:
            result = getattr(getattr(exc, "result", None), "name", None) or str(exc)
            raise CommandRejected(what, result) from exc

    async def _discover(self) -> None:
        system = await self._mavsdk.first_autopilot(timeout_s=-1)
        if system is None:  # destroyed while waiting
            return
        self._system = system
        self._telemetry = TelemetryAsync(system)
        self._action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        tel = self._telemetry
        log.info("MAVSDK found an autopilot on %s", self.endpoint.mavsdk())
        for stream, handler in (
            (tel.subscribe_position_velocity_ned(), self._on_pv),
            (tel.subscribe_attitude_euler(), self._on_attitude),
            (tel.subscribe_attitude_angular_velocity_body(), self._on_rates),
            (tel.subscribe_armed(), self._on_armed),
            (tel.subscribe_flight_mode(), self._on_mode),
            (tel.subscribe_distance_sensor(), self._on_range),
            (tel.subscribe_landed_state(), self._on_landed),
        ):
            self._tasks.append(asyncio.create_task(self._consume(stream, handler)))

    async def _consume(self, stream: AsyncIterator[Any], handler: Callable[[Any], None]) -> None:
        try:
            async for item in stream:
                handler(item)
        finally:
            with contextlib.suppress(Exception):
                await stream.aclose()  # type: ignore[attr-defined]

    async def _set_rates(self) -> None:
        """Ask for the telemetry rates, once MAVSDK itself counts the vehicle as connected."""
        tel, system = self._telemetry, self._system
        for _ in range(100):
            if await system.is_connected():
                break
            await asyncio.sleep(0.05)
        for setter, factor in (
            (tel.set_rate_position_velocity_ned, 1.0),
            (tel.set_rate_attitude_euler, 1.0),
            (tel.set_rate_landed_state, 0.25),  # take-off finished? (EXTENDED_SYS_STATE)
        ):
            try:
                await setter(self.state_rate_hz * factor)
            except MavsdkError as exc:
                log.warning("MAVSDK could not set a telemetry rate: %s", exc)

    def _on_pv(self, pv: Any) -> None:
        self._heard()
        self._pv = pv
        self._publish()

    def _on_attitude(self, att: Any) -> None:
        self._heard()
        self._yaw_rad = math.radians(att.yaw_deg)

    def _on_rates(self, rates: Any) -> None:
        # from the vehicle's ATTITUDE; a NaN there is refused by the daemon's sanity check
        self._yaw_rate_radps = float(rates.yaw_rad_s)

    def _on_armed(self, armed: bool) -> None:
        self._armed = bool(armed)
        self._refresh_status()

    def _on_mode(self, mode: Any) -> None:
        name = getattr(mode, "name", str(mode))
        self._mode = _MODES.get(name, name)
        self._refresh_status()

    def _on_landed(self, state: Any) -> None:
        name = getattr(state, "name", str(state))
        self._landed = _LANDED.get(name, "unknown")

    def _on_range(self, ds: Any) -> None:
        if math.isfinite(ds.current_distance_m):
            self._range_m, self._range_t = float(ds.current_distance_m), self._clock()

    def _publish(self) -> None:
        pv, yaw = self._pv, self._yaw_rad
        if pv is None or yaw is None:
            return
        p, v = pv.position, pv.velocity
        self._publish_state(
            local_ned_m=(p.north_m, p.east_m, p.down_m),
            vel_ne_mps=(v.north_m_s, v.east_m_s),
            yaw_rad=yaw,
            range_m=self._range_m,
            range_t_s=self._range_t,
            flavour="px4",
            landed=self._landed,
            yaw_rate_radps=self._yaw_rate_radps,
        )

    def _on_link_up(self) -> None:
        if self._rates is None or self._rates.done():
            self._rates = asyncio.get_running_loop().create_task(self._set_rates())

    def _on_link_down(self) -> None:
        self._pv = None
        self._yaw_rad = None
        self._yaw_rate_radps = 0.0
        self._landed = "unknown"

    async def _setpoint_hold_loop(self) -> None:
        """A setpoint the caller stopped refreshing for setpoint_hold_s: brake, offboard off."""
        period = min(0.05, self.setpoint_hold_s / 5)
        while True:
            await asyncio.sleep(period)
            now = self._clock()
            if self._commanding and now - self._setpoint_t > self.setpoint_hold_s:
                self._commanding = False
                log.warning(
                    "no fresh setpoint for %.2f s: braking, offboard off", now - self._setpoint_t
                )
                with contextlib.suppress(CommandRejected):
                    await self._set_velocity(0.0, 0.0, self._yaw_rad or 0.0)
                    if self._link_ok:
                        await self._call(self._offboard.stop(), "offboard stop")
