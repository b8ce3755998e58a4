"""The autopilot interface the daemon uses, and the link state every backend shares.

    async with open_autopilot("udpout:127.0.0.1:14550") as ap:   # opens the link, never blocks
        await ap.wait_ready(10.0)            # a vehicle is there and reports its state
        await ap.set_guided(); await ap.arm(); await ap.takeoff(2.0)
        async for s in ap.states():          # own state, and a sample at once when the link drops
            if not s.link_ok: ...             # stop commanding; the link comes back by itself
            await ap.send_velocity_ne(0.5, 0.0, s.own.yaw_rad)

Samples are timestamped with the receiver's monotonic clock (`t_s`). The link is healthy while
the vehicle has been heard within `link_timeout_s` (0.5 s by default).

`Autopilot` is a concrete base in the way `radio_drivers.base.RadioDriver` is: it owns the link
state (`link_ok`, `latest`, `states`, `wait_link`, `wait_ready`, the silence watchdog, the
link-down sample), checks setpoints and take-off heights, and leaves to a backend only how it
talks to the vehicle: `open`/`close`, `_send_velocity`, `_start_takeoff`, the mode commands and
the `armed`/`mode` it last heard. A backend calls `_heard()` whenever the vehicle spoke,
`_publish_state(...)` with each new position sample and `_refresh_status()` when the armed state
or mode changed; `_on_link_up`/`_on_link_down` say what else happens on link changes.
So link-loss behaviour is written once and cannot drift between backends.
"""

from __future__ import annotations

import abc
import asyncio
import logging
import math
import time
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, replace
from types import TracebackType
from typing import TypedDict

import numpy as np

from companion.autopilot.connection import parse_endpoint
from companion.autopilot.errors import (
    AutopilotError,
    AutopilotTimeout,
    LinkLostError,
    SetpointError,
)
from companion.core.frames import ne_to_body
from companion.core.types import OwnState

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class AutopilotState:
    """One own-state sample: what the daemon needs, plus the link's and the vehicle's status.

    `own` is what the core uses (body-frame velocity, NED yaw, height above ground, local
    north/east); `vn_mps`/`ve_mps` the same velocity in the local frame. The height comes from
    a downward rangefinder while it reports (fresh within 0.5 s), else from the local -z.
    `guided` is True when the vehicle is in the mode that follows our setpoints (GUIDED /
    OFFBOARD).
    """

    t_s: float
    own: OwnState
    vn_mps: float
    ve_mps: float
    armed: bool
    mode: str
    guided: bool
    link_ok: bool
    flavour: str = ""
    height_source: str = "local"  #: "rangefinder" (fresh DISTANCE_SENSOR) or "local" (-z)
    #: what the vehicle says of itself: on_ground, takeoff, in_air, landing or unknown
    landed: str = "unknown"

    @property
    def airborne(self) -> bool:
        """Flying and done taking off: the vehicle's landed state says in_air or, when it does
        not report one, the height is above AIRBORNE_HEIGHT_M."""
        if self.landed != "unknown":
            return self.landed == "in_air"
        return self.own.height_m > AIRBORNE_HEIGHT_M


#: a downward rangefinder's height is used while its last reading is this fresh
RANGEFINDER_FRESH_S = 0.5
#: airborne, for a vehicle that reports no landed state (EXTENDED_SYS_STATE)
AIRBORNE_HEIGHT_M = 0.3
#: before its first state sample, the link is lost only after this much silence: a booting
#: autopilot sends nothing but 1 Hz heartbeats until its streams start (three missed ones)
BOOT_LINK_TIMEOUT_S = 3.0


def state_sample(
    *,
    t_s: float,
    local_ned_m: tuple[float, float, float],
    vel_ne_mps: tuple[float, float],
    yaw_rad: float,
    range_m: float | None,
    range_t_s: float,
    origin_ne_m: tuple[float, float],
    yaw_rate_radps: float = 0.0,
    armed: bool,
    mode: str,
    guided: bool,
    link_ok: bool,
    flavour: str,
    landed: str = "unknown",
) -> AutopilotState:
    """One AutopilotState from what a backend heard: local NED position and NE velocity, yaw,
    the latest rangefinder reading; body-frame velocity and height above ground derived here."""
    north, east, down = local_ned_m
    height, source = -down, "local"
    if range_m is not None and t_s - range_t_s < RANGEFINDER_FRESH_S:
        height, source = range_m, "rangefinder"
    with np.errstate(invalid="ignore", over="ignore"):  # absurd values: the daemon refuses
        vx_b, vy_b = ne_to_body(vel_ne_mps, yaw_rad)
    own = OwnState(
        t_s=t_s,
        vx_body_mps=float(vx_b),
        vy_body_mps=float(vy_b),
        yaw_rad=yaw_rad,
        height_m=height,
        north_m=north + origin_ne_m[0],
        east_m=east + origin_ne_m[1],
        yaw_rate_radps=yaw_rate_radps,
    )
    return AutopilotState(
        t_s=t_s,
        own=own,
        vn_mps=vel_ne_mps[0],
        ve_mps=vel_ne_mps[1],
        armed=armed,
        mode=mode,
        guided=guided,
        link_ok=link_ok,
        flavour=flavour,
        height_source=source,
        landed=landed,
    )


async def poll_until(
    condition: Callable[[], bool], timeout_s: float, what: str, clock: Callable[[], float]
) -> None:
    """Poll `condition` every 20 ms; AutopilotTimeout naming `what` after `timeout_s`."""
    deadline = clock() + timeout_s
    while not condition():
        if clock() > deadline:
            raise AutopilotTimeout(f"timed out after {timeout_s:g} s waiting for {what}")
        await asyncio.sleep(0.02)


class StateFanout:
    """Hands every state sample to every `states()` iterator; a slow reader loses old samples."""

    def __init__(self, maxsize: int = 64):
        self._queues: set[asyncio.Queue[AutopilotState]] = set()
        self._maxsize = maxsize

    def publish(self, state: AutopilotState) -> None:
        for q in self._queues:
            if q.full():
                q.get_nowait()
            q.put_nowait(state)

    async def stream(self) -> AsyncIterator[AutopilotState]:
        q: asyncio.Queue[AutopilotState] = asyncio.Queue(self._maxsize)
        self._queues.add(q)
        try:
            while True:
                yield await q.get()
        finally:
            self._queues.discard(q)


class LinkOptions(TypedDict, total=False):
    """The options every backend takes, with their defaults in `Autopilot.__init__`."""

    link_timeout_s: float  #: silence that counts as link loss
    state_rate_hz: float  #: the rate asked for the state streams
    setpoint_rate_hz: float  #: the rate setpoints are re-sent at (above 2 Hz, for PX4)
    setpoint_hold_s: float  #: a setpoint not refreshed this long becomes a stop
    max_speed_mps: float  #: faster setpoints are refused (SetpointError)
    origin_ne_m: tuple[float, float]  #: the local frame's origin in the arena frame
    clock: Callable[[], float]  #: monotonic seconds


class Autopilot(abc.ABC):
    """An autopilot link: an async context manager with a state stream and a few commands.

    The base owns the link state; see the module docstring for what a backend implements.
    """

    def __init__(
        self,
        spec: str,
        *,
        link_timeout_s: float = 0.5,
        state_rate_hz: float = 20.0,
        setpoint_rate_hz: float = 10.0,
        setpoint_hold_s: float = 0.5,
        max_speed_mps: float = 10.0,
        origin_ne_m: tuple[float, float] = (0.0, 0.0),
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        """Check and keep the options every backend takes (one place for all constructors:
        a backend takes its own options and passes these on as `**LinkOptions`)."""
        if not (link_timeout_s > 0 and state_rate_hz > 0 and setpoint_rate_hz > 2.0):
            raise AutopilotError(
                "link_timeout_s and state_rate_hz must be positive, setpoint_rate_hz above 2 Hz "
                "(PX4 leaves OFFBOARD below that)"
            )
        self.endpoint = parse_endpoint(spec)
        self.link_timeout_s = link_timeout_s
        self.state_rate_hz = state_rate_hz
        self.setpoint_rate_hz = setpoint_rate_hz
        self.setpoint_hold_s = setpoint_hold_s
        self.max_speed_mps = max_speed_mps
        self.origin_ne_m = (float(origin_ne_m[0]), float(origin_ne_m[1]))
        self._clock = clock
        self._link_ok = False
        self._up = asyncio.Event()
        self._down = asyncio.Event()
        self._down.set()
        self._last_heard = -math.inf
        self._fanout = StateFanout()
        self._latest: AutopilotState | None = None
        self._streaming = False  # a state sample came since the link (re)came up
        self.links_lost = 0

    # -- what a backend implements --------------------------------------------------------------

    @abc.abstractmethod
    async def open(self) -> None:
        """Open the link (bind/connect) and start the background tasks; does not wait."""

    @abc.abstractmethod
    async def close(self) -> None:
        """Stop streaming setpoints, close the link; idempotent."""

    @property
    @abc.abstractmethod
    def armed(self) -> bool:
        """The armed state the vehicle last reported."""

    @property
    @abc.abstractmethod
    def mode(self) -> str:
        """The flight mode the vehicle last reported (e.g. GUIDED, OFFBOARD, AUTO.LOITER)."""

    @abc.abstractmethod
    async def _send_velocity(self, vn_mps: float, ve_mps: float, yaw_rad: float) -> None:
        """Send one checked setpoint (finite, within max speed, link up) and keep streaming it."""

    @abc.abstractmethod
    async def _start_takeoff(self, height_m: float) -> None:
        """Ask the vehicle to climb to `height_m` (checked positive); do not wait for it."""

    async def _after_takeoff(self) -> None:
        """What ends a take-off once the height is reached (default: switch to guided)."""
        await self.set_guided()

    @abc.abstractmethod
    async def set_guided(self) -> None:
        """Switch to the mode that follows setpoints (ArduPilot GUIDED, PX4 OFFBOARD)."""

    @abc.abstractmethod
    async def arm(self) -> None:
        """Arm the motors and wait until the vehicle reports itself armed."""

    @abc.abstractmethod
    async def disarm(self, force: bool = False) -> None:
        """Disarm the motors (force: even in the air)."""

    @abc.abstractmethod
    async def land(self) -> None:
        """Stop commanding and land where the vehicle is."""

    @abc.abstractmethod
    async def hold(self) -> None:
        """Hand the vehicle back: stop commanding, switch to its position hold (ArduPilot
        LOITER, PX4 Hold) and wait until it reports that mode; CommandRejected if it refuses."""

    @abc.abstractmethod
    def _on_link_up(self) -> None:
        """The vehicle is heard again (e.g. ask for its streams)."""

    @abc.abstractmethod
    def _on_link_down(self) -> None:
        """The link went down: forget partial state a new vehicle must report afresh."""

    @property
    def link_name(self) -> str:
        """The endpoint as this backend spells it in messages."""
        return str(self.endpoint)

    def _no_vehicle_hint(self) -> str:
        """Why no heartbeat may have come (the end of wait_ready's timeout message)."""
        if self.endpoint.listens:
            return "is the vehicle sending to this port?"
        return "is the vehicle running and listening there?"

    # -- the interface (shared) -----------------------------------------------------------------

    async def __aenter__(self) -> Autopilot:
        await self.open()
        return self

    async def __aexit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        await self.close()

    @property
    def link_ok(self) -> bool:
        """True while the vehicle has been heard within `link_timeout_s`."""
        return self._link_ok

    @property
    def latest(self) -> AutopilotState | None:
        """The newest state sample, or None before the first one."""
        return self._latest

    async def wait_link(self, ok: bool = True, timeout_s: float | None = None) -> None:
        """Wait until the link is up (ok=True) or down (ok=False); AutopilotTimeout on timeout."""
        event = self._up if ok else self._down
        try:
            await asyncio.wait_for(event.wait(), timeout_s)
        except TimeoutError:
            what = "come up" if ok else "go down"
            raise AutopilotTimeout(
                f"autopilot link {self.link_name} did not {what} in {timeout_s:g} s"
            ) from None

    async def wait_ready(
        self, timeout_s: float = 10.0, state_timeout_s: float | None = None
    ) -> AutopilotState:
        """Wait for a vehicle (its heartbeat within `timeout_s`), then for its first complete
        state (within `state_timeout_s` more; default: what is left of `timeout_s`).

        AutopilotTimeout names the endpoint and which of the two never came.
        """
        t0_s = self._clock()
        try:
            await self.wait_link(True, timeout_s)
        except AutopilotTimeout:
            raise AutopilotTimeout(
                f"no autopilot heartbeat on {self.link_name} within {timeout_s:g} s: "
                f"{self._no_vehicle_hint()}"
            ) from None
        if state_timeout_s is None:
            state_timeout_s = max(0.0, t0_s + timeout_s - self._clock())
        deadline = self._clock() + state_timeout_s
        while self._latest is None or not self._latest.link_ok:
            if self._clock() > deadline:
                raise AutopilotTimeout(
                    f"autopilot on {self.link_name} answers (heartbeats) but reported no "
                    f"position (ATTITUDE and LOCAL_POSITION_NED) within {state_timeout_s:g} s: "
                    "no position estimate yet? (a cold ArduPilot needs about 40 s)"
                )
            await asyncio.sleep(0.02)
        return self._latest

    def states(self) -> AsyncIterator[AutopilotState]:
        """Every new own-state sample, plus one (link_ok=False) the moment the link goes down.

        After a loss, the first fresh state sample says link_ok=True again (never an old one).
        """
        return self._fanout.stream()

    async def send_velocity_ne(self, vn_mps: float, ve_mps: float, yaw_rad: float) -> None:
        """Command a horizontal velocity in the local NED frame with the heading held at yaw_rad.

        SetpointError for a non-finite or too fast setpoint; LinkLostError while the link is
        down (nothing is sent then).
        """
        if not all(math.isfinite(v) for v in (vn_mps, ve_mps, yaw_rad)):
            raise SetpointError(f"non-finite setpoint vn={vn_mps} ve={ve_mps} yaw={yaw_rad}")
        speed = math.hypot(vn_mps, ve_mps)
        if speed > self.max_speed_mps:
            raise SetpointError(
                f"setpoint speed {speed:.2f} m/s is above max_speed_mps={self.max_speed_mps:g}"
            )
        if not self._link_ok:
            raise LinkLostError(f"autopilot link {self.link_name} is down: setpoint not sent")
        await self._send_velocity(float(vn_mps), float(ve_mps), float(yaw_rad))

    async def takeoff(self, height_m: float, timeout_s: float = 30.0) -> None:
        """Climb to `height_m` above ground and hover there, ending in the guided mode."""
        if not (math.isfinite(height_m) and height_m > 0):
            raise SetpointError(f"take-off height must be positive, got {height_m}")
        self._need_link()
        await self._start_takeoff(float(height_m))
        await self._wait_for(
            lambda: self._latest is not None and self._latest.own.height_m >= 0.95 * height_m,
            timeout_s,
            f"the vehicle to climb to {height_m:g} m",
        )
        await self._after_takeoff()

    # -- for backends ---------------------------------------------------------------------------

    def _need_link(self) -> None:
        """LinkLostError unless the link is up."""
        if not self._link_ok:
            raise LinkLostError(f"autopilot link {self.link_name} is down")

    async def _wait_for(self, condition: Callable[[], bool], timeout_s: float, what: str) -> None:
        await poll_until(condition, timeout_s, what, self._clock)

    def _is_guided(self, mode: str) -> bool:
        """True for the mode that follows setpoints (backends know their flavour)."""
        return mode in ("GUIDED", "OFFBOARD")

    def _heard(self) -> None:
        """The vehicle spoke: note when, and bring the link up if it was down."""
        self._last_heard = self._clock()
        if not self._link_ok:
            self._set_link(True)

    def _set_link(self, ok: bool) -> None:
        """Bring the link up or down: events, counters, log, hooks, the link-down sample."""
        self._link_ok = ok
        if ok:
            self._down.clear()
            self._up.set()
            log.info("autopilot link %s up", self.link_name)
            self._on_link_up()
            return
        self.links_lost += 1
        self._streaming = False
        self._up.clear()
        self._down.set()
        self._on_link_down()
        log.warning(
            "autopilot link %s lost (silent for %.2f s)",
            self.link_name, self._clock() - self._last_heard,
        )  # fmt: skip
        if self._latest is not None:
            # the link-down sample repeats the last own state, marked by link_ok=False; there is
            # no link-up sample: the first fresh state after it carries link_ok=True, so an old
            # state (mode, armed, position) never comes back looking fresh
            self._latest = replace(self._latest, t_s=self._clock(), link_ok=False)
            self._fanout.publish(self._latest)

    def _refresh_status(self) -> None:
        """Keep `latest` truthful about armed/mode between two position samples."""
        if self._latest is not None:
            mode = self.mode
            self._latest = replace(
                self._latest, armed=self.armed, mode=mode, guided=self._is_guided(mode)
            )

    def _publish_state(
        self,
        *,
        local_ned_m: tuple[float, float, float],
        vel_ne_mps: tuple[float, float],
        yaw_rad: float,
        range_m: float | None,
        range_t_s: float,
        flavour: str,
        landed: str = "unknown",
        yaw_rate_radps: float = 0.0,
    ) -> None:
        """A new own-state sample: becomes `latest` and goes to every `states()` reader."""
        self._streaming = True
        mode = self.mode
        self._latest = state_sample(
            t_s=self._clock(),
            local_ned_m=local_ned_m,
            vel_ne_mps=vel_ne_mps,
            yaw_rad=yaw_rad,
            range_m=range_m,
            range_t_s=range_t_s,
            origin_ne_m=self.origin_ne_m,
            yaw_rate_radps=yaw_rate_radps,
            armed=self.armed,
            mode=mode,
            guided=self._is_guided(mode),
            link_ok=self._link_ok,
            flavour=flavour,
            landed=landed,
        )
        self._fanout.publish(self._latest)

    @property
    def _silence_limit_s(self) -> float:
        """link_timeout_s once the vehicle streams its state; more while it only boots."""
        if self._streaming:
            return self.link_timeout_s
        return max(self.link_timeout_s, BOOT_LINK_TIMEOUT_S)

    async def _link_watchdog(self) -> None:
        """Declare the link lost at last-heard + link_timeout_s (not a polling period later).

        Before the first state sample (an autopilot that boots sends only 1 Hz heartbeats),
        the limit is BOOT_LINK_TIMEOUT_S, so a booting vehicle does not flap the link.
        """
        while True:
            if not self._link_ok:
                await self._up.wait()
                continue
            limit_s = self._silence_limit_s
            silent_s = self._clock() - self._last_heard
            if silent_s >= limit_s:
                self._set_link(False)
                continue
            # wake at the earliest moment the limit could be crossed (it only shrinks when the
            # first sample comes: then at most link_timeout_s later than exact)
            await asyncio.sleep(min(limit_s - silent_s, self.link_timeout_s))
