"""The pymavlink backend: ArduPilot Copter (GUIDED) and PX4 (OFFBOARD), told apart by the heartbeat.

Identifies as an onboard computer (component 191, 1 Hz heartbeat), asks the vehicle for
ATTITUDE / LOCAL_POSITION_NED / GLOBAL_POSITION_INT / DISTANCE_SENSOR at `state_rate_hz` each
time the vehicle (re)appears, and turns them into `AutopilotState` samples. Setpoints are
SET_POSITION_TARGET_LOCAL_NED velocities in LOCAL_NED with the yaw held (type mask 2503),
re-sent at `setpoint_rate_hz`; a setpoint the caller has not refreshed for `setpoint_hold_s` is
replaced by one zero-velocity setpoint and the stream stops (never a stale command). On PX4,
`set_guided()` (and `takeoff()`, which ends in OFFBOARD) streams a hover at the current heading
until the caller's first setpoint, as PX4 needs setpoints before and while in OFFBOARD. The link
is down the moment the vehicle has been silent for `link_timeout_s` (checked at last-heard +
timeout) and comes back by itself; after a loss, the first fresh state says link_ok again.
With `signing` (a `MavlinkSigning`), everything sent is signed and what the vehicle sends is
checked: refused packets never count as hearing the vehicle (`link_stats()` counts them per
reason).
"""

from __future__ import annotations

import asyncio
import contextlib
import logging
import math
from collections.abc import Callable, Hashable
from typing import Any, Unpack

from companion.autopilot import modes
from companion.autopilot.base import Autopilot, LinkOptions
from companion.autopilot.codec import MavlinkCodec, mavlink2
from companion.autopilot.errors import (
    AutopilotError,
    AutopilotTimeout,
    CommandRejected,
    LinkLostError,
)
from companion.autopilot.signing import MavlinkSigning
from companion.autopilot.transport import MavlinkTransport

log = logging.getLogger(__name__)

TYPE_MASK_VELOCITY_YAW = 2503  #: vx, vy, vz and yaw used; position, acceleration, yaw rate ignored
MAV_COMP_ID_ONBOARD_COMPUTER = 191
_NOT_VEHICLES = {
    mavlink2.MAV_TYPE_GCS,
    mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
    mavlink2.MAV_TYPE_GIMBAL,
    mavlink2.MAV_TYPE_ADSB,
    mavlink2.MAV_TYPE_CAMERA,
}
_RESULTS = {
    v: k.removeprefix("MAV_RESULT_")
    for k, v in vars(mavlink2).items()
    if k.startswith("MAV_RESULT_") and isinstance(v, int)
}
_STREAMS = {  # message id -> rate multiplier of state_rate_hz
    mavlink2.MAVLINK_MSG_ID_ATTITUDE: 1.0,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 1.0,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 0.25,
    mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR: 1.0,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 0.25,  #: landed state (take-off finished?)
}
_LANDED = {
    mavlink2.MAV_LANDED_STATE_ON_GROUND: "on_ground",
    mavlink2.MAV_LANDED_STATE_IN_AIR: "in_air",
    mavlink2.MAV_LANDED_STATE_TAKEOFF: "takeoff",
    mavlink2.MAV_LANDED_STATE_LANDING: "landing",
}
#: requests a GCS addresses to the companion component (handed to `gcs_listener`)
_GCS_REQUESTS = {
    "PARAM_REQUEST_LIST",
    "PARAM_REQUEST_READ",
    "PARAM_SET",
    "COMMAND_LONG",
    "COMMAND_INT",
}


class MavlinkAutopilot(Autopilot):
    """Autopilot over pymavlink's MAVLink 2 codec and asyncio sockets (UDP, TCP, serial)."""

    def __init__(
        self,
        spec: str,
        *,
        source_system: int | None = None,
        target_system: int | None = None,
        command_timeout_s: float = 1.0,
        command_retries: int = 3,
        signing: MavlinkSigning | None = None,
        **link: Unpack[LinkOptions],
    ):
        super().__init__(spec, **link)
        self.command_timeout_s = command_timeout_s
        self.command_retries = command_retries
        self._adopt_system = source_system is None
        self._codec = MavlinkCodec(source_system or 1, MAV_COMP_ID_ONBOARD_COMPUTER, signing)
        self._transport = MavlinkTransport(
            self.endpoint, self._on_bytes, self._on_peer_lost, udp_peer_timeout_s=3.0
        )
        self._want_system = target_system
        self.target_system: int | None = None
        self.target_component: int | None = None
        self.flavour: modes.Flavour | None = None
        self._base_mode = 0
        self._custom_mode = 0
        self._yaw_rad: float | None = None
        self._yaw_rate_radps = 0.0  #: ATTITUDE.yawspeed (body z rate: the yaw rate when level)
        self._local: Any = None
        self._gpi: Any = None
        self._range_m: float | None = None
        self._range_t = -math.inf
        self._boot_ms = -1
        self._acks: dict[int, list[asyncio.Future[int]]] = {}
        self._setpoint: tuple[float, float, float] | None = None
        self._setpoint_t = -math.inf
        self._setpoint_sent_t = -math.inf  # when any setpoint last went out (ours or the caller's)
        self._setpoint_hold = False  # True: a hover the backend itself holds (never stale)
        self._tasks: list[asyncio.Task[None]] = []
        self._configure: asyncio.Task[None] | None = None
        self.setpoints_sent = 0
        self.out_of_order = 0  #: LOCAL_POSITION_NED samples older than the last one, dropped
        self.handler_errors = 0  #: messages whose handling raised (logged; should stay 0)
        #: HEARTBEAT system_status of the companion component: STANDBY until the daemon says
        #: otherwise (ACTIVE only while it commands the vehicle)
        self.system_status = mavlink2.MAV_STATE_STANDBY
        #: called with each request a GCS addresses to component 191 (params, commands)
        self.gcs_listener: Callable[[Any], None] | None = None
        #: called with the size in bytes of each heartbeat sent (a GCS traffic budget counts it)
        self.on_heartbeat: Callable[[int], None] | None = None
        self._landed = "unknown"

    # -- lifecycle --------------------------------------------------------------------------

    async def open(self) -> None:
        await self._transport.start()
        self._send_heartbeat()
        for coro in (self._heartbeat_loop(), self._link_watchdog(), self._setpoint_loop()):
            self._tasks.append(asyncio.create_task(coro))

    async def close(self) -> None:
        self._setpoint = None
        tasks = self._tasks + ([self._configure] if self._configure else [])
        for t in tasks:
            t.cancel()
        for t in tasks:
            with contextlib.suppress(asyncio.CancelledError):
                await t
        self._tasks.clear()
        for futs in self._acks.values():
            for f in futs:
                f.cancel()
        await self._transport.close()

    @property
    def malformed(self) -> int:
        """How many malformed MAVLink frames were received (and ignored)."""
        return self._codec.malformed

    @property
    def stray(self) -> int:
        """Runs of received bytes that were no MAVLink at all (console text, line noise)."""
        return self._codec.stray

    def link_stats(self) -> dict[str, object]:
        """Counters of the link: messages received, malformed frames, signature checks."""
        return {
            "received": self._codec.received,
            "malformed": self._codec.malformed,
            "stray": self._codec.stray,
            "signing": "required" if self._codec.signing and self._codec.signing.require
            else "accepting unsigned" if self._codec.signing else "off",
            "signature_checks": dict(self._codec.signing_stats),
            "out_of_order": self.out_of_order,
            "handler_errors": self.handler_errors,
            "links_lost": self.links_lost,
        }  # fmt: skip

    # -- the backend's part of the interface ----------------------------------------------

    def _no_vehicle_hint(self) -> str:
        refused = self._codec.refused
        if refused:
            return (
                f"{refused} packets were refused by the MAVLink signature check "
                f"({dict(self._codec.signing_stats)}): do both ends have the same key?"
            )
        return super()._no_vehicle_hint()

    async def _send_velocity(self, vn_mps: float, ve_mps: float, yaw_rad: float) -> None:
        self._setpoint = (vn_mps, ve_mps, yaw_rad)
        self._setpoint_t = self._clock()
        self._setpoint_hold = False
        self._send_setpoint()

    async def set_guided(self) -> None:
        flavour = self._need_flavour()
        target = modes.GUIDED_MODE[flavour]
        if flavour == "px4":
            # PX4 only enters OFFBOARD while setpoints are already streaming (> 2 Hz)
            self._hold_here()
            await asyncio.sleep(3.0 / self.setpoint_rate_hz)
        await self._set_mode(flavour, target)
        await self._wait_for(lambda: self.mode == target, 3.0, f"mode {target}")

    async def arm(self) -> None:
        await self._command(mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1, name="ARM")
        await self._wait_for(lambda: self.armed, 3.0, "the vehicle to report itself armed")

    async def disarm(self, force: bool = False) -> None:
        self._setpoint = None
        await self._command(
            mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 21196 if force else 0, name="DISARM"
        )
        await self._wait_for(lambda: not self.armed, 3.0, "the vehicle to report itself disarmed")

    async def _start_takeoff(self, height_m: float) -> None:
        flavour = self._need_flavour()
        nan = math.nan
        if flavour == "px4":
            gpi = await self._need_global()
            home_amsl_m = (gpi.alt - gpi.relative_alt) / 1000.0
            await self._command(
                mavlink2.MAV_CMD_NAV_TAKEOFF, -1, 0, 0, nan, nan, nan, home_amsl_m + height_m,
                name="NAV_TAKEOFF",
            )  # fmt: skip
        else:
            await self._command(
                mavlink2.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, nan, 0, 0, height_m, name="NAV_TAKEOFF"
            )

    async def _after_takeoff(self) -> None:
        if self.flavour == "px4":  # PX4 ends a take-off in AUTO.LOITER; ArduPilot stays GUIDED
            await self.set_guided()

    async def land(self) -> None:
        self._setpoint = None
        flavour = self._need_flavour()
        if flavour == "px4":
            nan = math.nan
            await self._command(mavlink2.MAV_CMD_NAV_LAND, 0, 0, 0, nan, nan, nan, nan, name="LAND")
        else:
            await self._set_mode(flavour, "LAND")

    async def hold(self) -> None:
        flavour = self._need_flavour()
        target = modes.HOLD_MODE[flavour]
        yaw = self._latest.own.yaw_rad if self._latest is not None else 0.0
        self._setpoint, self._setpoint_hold = (0.0, 0.0, yaw), True  # brake while switching
        try:
            await self._set_mode(flavour, target)
            await self._wait_for(lambda: self.mode == target, 3.0, f"mode {target}")
        finally:
            self._setpoint = None  # the stream stops: the vehicle is the pilot's again

    # -- status -----------------------------------------------------------------------------

    @property
    def armed(self) -> bool:
        return bool(self._base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED)

    @property
    def mode(self) -> str:
        return modes.mode_name(self.flavour, self._custom_mode)

    # -- receiving --------------------------------------------------------------------------

    def _on_bytes(self, peer: Hashable, data: bytes) -> None:
        for msg in self._codec.feed(peer, data):
            try:
                self._handle(msg)
            except Exception:  # a hostile message must never stop the link
                self.handler_errors += 1
                log.exception("autopilot %s: error handling %s", self.endpoint, msg.get_type())

    def _on_peer_lost(self, peer: Hashable) -> None:
        self._codec.drop_peer(peer)
        if self._link_ok:
            log.warning("autopilot %s closed the connection", self.endpoint)
            self._set_link(False)

    def _for_companion(self, msg: Any, kind: str) -> bool:
        """A GCS request addressed to this component (or a broadcast parameter list)."""
        system = getattr(msg, "target_system", None)
        component = getattr(msg, "target_component", None)
        if system not in (0, self._codec.system):
            return False
        return component == MAV_COMP_ID_ONBOARD_COMPUTER or (
            component == 0 and kind == "PARAM_REQUEST_LIST"
        )

    def _handle(self, msg: Any) -> None:
        kind = msg.get_type()
        src_sys, src_comp = msg.get_srcSystem(), msg.get_srcComponent()
        if kind in _GCS_REQUESTS and self.gcs_listener is not None:
            if self._for_companion(msg, kind):
                self.gcs_listener(msg)
                return
        if kind == "HEARTBEAT":
            if msg.autopilot == mavlink2.MAV_AUTOPILOT_INVALID or msg.type in _NOT_VEHICLES:
                return
            if self._want_system is not None and src_sys != self._want_system:
                return
            if self.target_system is None or (
                not self._link_ok and (src_sys, src_comp) != self._target()
            ):
                self._lock_on(src_sys, src_comp, msg.autopilot)
            if (src_sys, src_comp) != self._target():
                return
            was_guided = self._is_guided(self.mode)
            self._base_mode, self._custom_mode = msg.base_mode, msg.custom_mode
            if was_guided and not self._is_guided(self.mode) and self._setpoint is not None:
                # the pilot (GCS or RC) took the vehicle out of the guided mode: stop streaming
                # at once, never switch back (the daemon resumes only when it is guided again)
                log.warning("vehicle left the guided mode (now %s): stream stopped", self.mode)
                self._setpoint = None
            self._heard()
            self._refresh_status()
            return
        if (src_sys, src_comp) != self._target():
            return
        self._heard()
        if kind == "ATTITUDE":
            if msg.time_boot_ms + 1000 < self._boot_ms:
                log.warning("autopilot %s rebooted: asking for its streams again", self.endpoint)
                self._start_configure()
            self._boot_ms = msg.time_boot_ms
            self._yaw_rad = msg.yaw
            self._yaw_rate_radps = msg.yawspeed
        elif kind == "LOCAL_POSITION_NED":
            last = self._local
            if last is not None and last.time_boot_ms - 1000 < msg.time_boot_ms < last.time_boot_ms:
                self.out_of_order += 1  # older than the last sample (reordered or replayed)
                return
            self._local = msg
            self._publish()
        elif kind == "EXTENDED_SYS_STATE":
            self._landed = _LANDED.get(msg.landed_state, "unknown")
        elif kind == "GLOBAL_POSITION_INT":
            self._gpi = msg
        elif kind == "DISTANCE_SENSOR":
            if msg.orientation == mavlink2.MAV_SENSOR_ROTATION_PITCH_270:
                self._range_m = msg.current_distance / 100.0
                self._range_t = self._clock()
        elif kind == "STATUSTEXT":  # e.g. ArduPilot's reason for refusing to arm
            level = (
                logging.WARNING if msg.severity <= mavlink2.MAV_SEVERITY_WARNING else logging.INFO
            )
            log.log(level, "vehicle says: %s", msg.text)
        elif kind == "COMMAND_ACK" and msg.result != mavlink2.MAV_RESULT_IN_PROGRESS:
            # an ACK names only the command: it answers the oldest one still waiting (FIFO, as
            # autopilots answer in order), so several commands of one kind can be in flight
            for fut in self._acks.get(msg.command, []):
                if not fut.done():
                    fut.set_result(msg.result)
                    break

    def _target(self) -> tuple[int | None, int | None]:
        return self.target_system, self.target_component

    def _lock_on(self, system: int, component: int, autopilot: int) -> None:
        self.target_system, self.target_component = system, component
        self.flavour = modes.flavour_of(autopilot)
        if self._adopt_system:
            self._codec.system = system  # a companion shares its autopilot's system id
        log.info(
            "autopilot %s: system %d component %d (%s)",
            self.endpoint, system, component, self.flavour or f"autopilot type {autopilot}",
        )  # fmt: skip

    def _on_link_up(self) -> None:
        self._start_configure()

    def _on_link_down(self) -> None:
        self._setpoint = None  # nothing is re-sent to whatever answers next (a rebooted vehicle)
        self._local = None  # a new vehicle must report its own state before we trust it
        self._yaw_rad = None
        self._yaw_rate_radps = 0.0
        self._landed = "unknown"

    def _is_guided(self, mode: str) -> bool:
        return self.flavour is not None and mode == modes.GUIDED_MODE[self.flavour]

    def _publish(self) -> None:
        if self._yaw_rad is None or self._local is None:
            return
        lp = self._local
        self._publish_state(
            local_ned_m=(lp.x, lp.y, lp.z),
            vel_ne_mps=(lp.vx, lp.vy),
            yaw_rad=self._yaw_rad,
            range_m=self._range_m,
            range_t_s=self._range_t,
            flavour=self.flavour or "",
            landed=self._landed,
            yaw_rate_radps=self._yaw_rate_radps,
        )

    # -- sending ----------------------------------------------------------------------------

    def _send(self, msg: Any) -> int:
        data = self._codec.pack(msg)
        self._transport.send(data)
        return len(data)

    @property
    def mav(self) -> Any:
        """The MAVLink encoder of this link (`mav.statustext_encode(...)`)."""
        return self._codec.mav

    def send_message(self, msg: Any) -> int:
        """Send one message as component 191 (e.g. to a GCS); the bytes it took."""
        return self._send(msg)

    def send_heartbeat(self) -> None:
        """One companion HEARTBEAT now (besides the 1 Hz ones): a change a GCS should see."""
        self._send_heartbeat()

    def _send_heartbeat(self) -> None:
        mav = self._codec.mav
        n = self._send(
            mav.heartbeat_encode(
                mavlink2.MAV_TYPE_ONBOARD_CONTROLLER,
                mavlink2.MAV_AUTOPILOT_INVALID,
                0,
                0,
                self.system_status,
            )
        )
        if self.on_heartbeat is not None:
            self.on_heartbeat(n)

    def _send_setpoint(self) -> None:
        if self._setpoint is None or self.target_system is None:
            return
        vn, ve, yaw = self._setpoint
        ms = int(self._clock() * 1000) & 0xFFFFFFFF
        self._send(
            self._codec.mav.set_position_target_local_ned_encode(
                ms, self.target_system, self.target_component or 1,
                mavlink2.MAV_FRAME_LOCAL_NED, TYPE_MASK_VELOCITY_YAW,
                0, 0, 0, vn, ve, 0.0, 0, 0, 0, yaw, 0,
            )
        )  # fmt: skip
        self.setpoints_sent += 1
        self._setpoint_sent_t = self._clock()

    def _hold_here(self) -> None:
        """Stream a hover at the current heading (needed before PX4 accepts OFFBOARD)."""
        if self._setpoint is None or self._setpoint_hold:
            yaw = self._latest.own.yaw_rad if self._latest is not None else 0.0
            self._setpoint = (0.0, 0.0, yaw)
            self._setpoint_hold = True

    async def _set_mode(self, flavour: modes.Flavour, target: str) -> None:
        """MAV_CMD_DO_SET_MODE to a custom mode by name: ArduPilot takes its mode number
        (param2), PX4 its main and sub mode (param2, param3)."""
        if flavour == "px4":
            numbers: tuple[int, ...] = modes.PX4_MODES[target]
        else:
            numbers = (modes.custom_mode_of(flavour, target),)
        await self._command(
            mavlink2.MAV_CMD_DO_SET_MODE, mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, *numbers,
            name=f"DO_SET_MODE {target}",
        )  # fmt: skip

    async def _command(self, command: int, *params: float, name: str) -> None:
        if not self._link_ok or self.target_system is None:
            raise LinkLostError(f"autopilot link {self.endpoint} is down: {name} not sent")
        p = list(params) + [0.0] * (7 - len(params))
        fut: asyncio.Future[int] = asyncio.get_running_loop().create_future()
        self._acks.setdefault(command, []).append(fut)
        try:
            for attempt in range(self.command_retries):
                self._send(
                    self._codec.mav.command_long_encode(
                        self.target_system, self.target_component or 1, command, attempt, *p
                    )
                )
                with contextlib.suppress(TimeoutError):
                    result = await asyncio.wait_for(asyncio.shield(fut), self.command_timeout_s)
                    break
            else:
                raise AutopilotTimeout(
                    f"autopilot on {self.endpoint} did not acknowledge {name} "
                    f"({self.command_retries} tries, {self.command_timeout_s:g} s each)"
                )
        finally:
            self._acks[command].remove(fut)
        if result != mavlink2.MAV_RESULT_ACCEPTED:
            raise CommandRejected(name, _RESULTS.get(result, str(result)), self._hint(command))

    def _hint(self, command: int) -> str:
        if command == mavlink2.MAV_CMD_NAV_TAKEOFF:
            return f"take-off needs {modes.GUIDED_MODE.get(self.flavour or 'ardupilot')} and armed"
        if command == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            return "check the vehicle's pre-arm messages"
        return ""

    async def _need_global(self) -> Any:
        await self._wait_for(lambda: self._gpi is not None, 3.0, "GLOBAL_POSITION_INT")
        return self._gpi

    def _need_flavour(self) -> modes.Flavour:
        self._need_link()
        if self.flavour is None:
            raise AutopilotError(
                f"the vehicle on {self.endpoint} is neither ArduPilot nor PX4: cannot pick a mode"
            )
        return self.flavour

    def _start_configure(self) -> None:
        if self._configure is not None and not self._configure.done():
            self._configure.cancel()
        self._configure = asyncio.get_running_loop().create_task(self._configure_streams())

    async def _configure_streams(self) -> None:
        """Ask for the state messages at the rates this backend needs (once per vehicle).

        All requests go out at once, so a vehicle that never answers delays none of them.
        """

        async def ask(msg_id: int, factor: float) -> None:
            interval_us = 1e6 / (self.state_rate_hz * factor)
            try:
                await self._command(
                    mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL, msg_id, interval_us,
                    name=f"SET_MESSAGE_INTERVAL {msg_id}",
                )  # fmt: skip
            except (CommandRejected, AutopilotTimeout) as exc:
                level = logging.DEBUG if msg_id == mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR else 30
                log.log(level, "%s", exc)
            except LinkLostError:
                pass

        await asyncio.gather(*(ask(msg_id, factor) for msg_id, factor in _STREAMS.items()))

    # -- background loops -------------------------------------------------------------------

    async def _heartbeat_loop(self) -> None:
        while True:
            await asyncio.sleep(1.0)
            self._send_heartbeat()

    async def _setpoint_loop(self) -> None:
        """Keep the stream at `setpoint_rate_hz`: re-send only when nothing went out for a
        period (a caller sending at that rate itself is not doubled)."""
        period = 1.0 / self.setpoint_rate_hz
        while True:
            due_s = self._setpoint_sent_t + period - self._clock()
            await asyncio.sleep(due_s if due_s > 0 else period)
            if self._clock() - self._setpoint_sent_t < 0.95 * period:
                continue  # the caller sent one meanwhile
            if self._setpoint is None or not self._link_ok:
                continue
            if not self._setpoint_hold and self._clock() - self._setpoint_t > self.setpoint_hold_s:
                log.warning(
                    "no fresh setpoint for %.2f s: braking and handing the vehicle back",
                    self._clock() - self._setpoint_t,
                )
                self._setpoint = (0.0, 0.0, self._setpoint[2])
                self._send_setpoint()
                self._setpoint = None
                continue
            self._send_setpoint()
