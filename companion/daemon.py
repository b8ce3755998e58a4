"""The companion daemon: the asyncio shell that wires autopilot, radio and the core Brain together.

Start-up in order, torn down in reverse (aiohttp cleanup-context style): flight log, autopilot
link (fail fast if no vehicle), radio (`companion.radio_link`), Brain, and only then, with
everything that can fail at start checked, the optional take-off; then the loops. Loops:

- state: every own-state sample from the autopilot (logged; link loss/return noticed here);
- transmit: own state on the radio at `rates.radio_hz` (never a stale state);
- receive: each burst of frames goes through `companion.admission` (decode, authenticate,
  replay-check, own echoes, physically absurd messages: rejects counted per reason), then the
  Brain steps at once with what arrived and the resulting setpoint streams (low latency);
- sanity: an own-state sample with NaN, infinite or physically absurd values, or older than the
  last, never reaches the Brain (`companion.core.sanity`; counted in `own_state_rejected`);
- control: step the Brain at `rates.control_hz` and stream the setpoint (the task rule runs on
  even without receptions); the watchdog lives here: no setpoint goes out unless the link is up,
  the vehicle is armed in its guided mode (the pilot's mode change wins at once) and airborne
  with its take-off finished, the ground station has not paused it, and the state it was
  computed from is fresh;
- flush: the flight log reaches the disk at least every `log.flush_interval_s`;
- operator (pymavlink backend): the GCS side of component 191 (`companion.operator`): heartbeat
  status, status texts from events, estimates, SWL_* parameters applied live, pause / resume /
  hand back / land commands (their handlers: `companion.ground_control`).

SIGINT/SIGTERM stop the loops, then the configured shutdown action (land / hold / handback)
runs while the autopilot link is still open. A radio failure restarts the driver with back-off;
the daemon never exits for it. What cannot be had at start raises `DaemonStartError` (exit code
EXIT_CANNOT_START). Imports stay light (no matplotlib/scipy/filterpy).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import logging
import math
import signal
import time
from collections.abc import AsyncIterator, Callable, Sequence
from pathlib import Path
from typing import Any, Protocol

from companion import protocol
from companion.admission import FrameAdmission
from companion.autopilot import Autopilot, AutopilotState, open_autopilot
from companion.autopilot.errors import (
    AutopilotError,
    AutopilotTimeout,
    CommandRejected,
    LinkLostError,
)
from companion.config import CompanionConfig
from companion.core.brain import BrainDiagnostics, BrainParams
from companion.core.sanity import own_state_problem
from companion.core.types import NeighbourMessage, OwnState, Reception, VelocityCommand
from companion.errors import CompanionError, DaemonError, DaemonStartError, VehicleNotFoundError
from companion.flightlog import (
    FlightLog,
    FlightLogError,
    RejectRecorder,
    command_record,
    estimate_record,
    own_state_record,
    own_state_reject_record,
    reception_record,
)
from companion.ground_control import GroundControl
from companion.keys import swarm_codec
from companion.radio_link import RadioLink
from companion.stats import DaemonStats
from companion.warmup import warm_up
from companion.watchdog import Transition, Watchdog
from radio_drivers import open_radio
from radio_drivers.base import RadioDriver
from radio_drivers.errors import RadioError

log = logging.getLogger(__name__)

EXIT_OK = 0
EXIT_FAILED = 1
EXIT_CANNOT_START = 3  #: `swarmlink fly` could not start (no vehicle, no radio, no log)

__all__ = ["EXIT_CANNOT_START", "EXIT_FAILED", "EXIT_OK", "Daemon", "DaemonStats", "main"]


class DroneBrain(Protocol):
    """What the daemon needs of its Brain (`companion.core.brain.Brain`)."""

    #: setting it reconfigures the Brain, in force from its next step (a new filter bank, its
    #: neighbours re-learned, when the bank's shape changes)
    params: BrainParams

    def step(
        self, t_s: float, own: OwnState, receptions: Sequence[Reception]
    ) -> tuple[VelocityCommand, BrainDiagnostics]:
        """The command to fly now, from the receptions since the last step."""
        ...


class Daemon:
    """One drone's companion daemon. `await Daemon(cfg).run()`; `stop()` ends it cleanly.

    `autopilot_factory`, `radio_factory` and `brain_factory` replace how each part is built
    (tests and the simulator use them; the defaults build what the config names).
    """

    def __init__(
        self,
        cfg: CompanionConfig,
        *,
        log_path: str | None = None,
        autopilot_factory: Callable[[CompanionConfig], Autopilot] | None = None,
        radio_factory: Callable[[CompanionConfig], RadioDriver] | None = None,
        brain_factory: Callable[[CompanionConfig], DroneBrain] | None = None,
        clock: Callable[[], float] = time.monotonic,
        config_path: str | Path | None = None,
        save_params: bool = False,
    ) -> None:
        self.cfg = cfg
        self.clock = clock
        self.stats = DaemonStats()
        utc = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        self.log_path = log_path if log_path is not None else str(cfg.log_path(utc))
        self._autopilot_factory = autopilot_factory or _default_autopilot
        self._radio_factory = radio_factory or (lambda c: open_radio(c.radio_spec))
        self._brain_factory = brain_factory or _default_brain
        self.ready = asyncio.Event()  #: set once every loop runs
        self._stop = asyncio.Event()
        self.stop_reason = ""
        self.flightlog: FlightLog | None = None
        self.rejects: RejectRecorder | None = None  #: rate-limits /reject records (floods)
        self.autopilot: Autopilot | None = None
        self.radio_link = RadioLink(
            lambda: self._radio_factory(cfg), cfg.radio_spec, stats=self.stats, event=self._event
        )
        self.admission: FrameAdmission | None = None  #: built once the flight log is open
        self.brain: DroneBrain | None = None
        self.codec = swarm_codec(
            cfg.key_file, node_id=cfg.node_id, allowed_senders=cfg.allowed_senders,
            max_message_age_s=cfg.max_message_age_s,
        )  # fmt: skip
        self._seq = protocol.sequence_start(time.time())
        self._state: AutopilotState | None = None
        self.watchdog = Watchdog(cfg.safety.stale_state_s)
        self.sanity_limits = cfg.sanity.limits()  #: what own states and messages may plausibly say
        self._last_sane_own_t_s: float | None = None
        self._last_logged_own_t_s = -math.inf
        #: the ground station's side: params, pause/resume/handback/land (`save_params`: a
        #: parameter set from the ground is written back to `config_path`)
        self.ground = self._ground_control(config_path, save_params)
        self._pending: list[Reception] = []
        self._last_step_s = -math.inf

    @property
    def paused(self) -> bool:
        """The ground station paused commanding (MAV_CMD_USER_1; resumed by USER_2)."""
        return self.ground.paused

    @property
    def radio(self) -> RadioDriver | None:
        """The radio driver in use right now (a new one after each restart)."""
        return self.radio_link.radio

    # -- public -----------------------------------------------------------------------------

    def stop(self, reason: str = "stop requested") -> None:
        """Ask the daemon to stop: loops end, the shutdown action runs, `run()` returns."""
        if not self._stop.is_set():
            self.stop_reason = reason
            log.info("stopping: %s", reason)
            self._stop.set()

    async def run(self, duration_s: float | None = None) -> None:
        """Start everything in order, run until `stop()` (or `duration_s`), tear down in reverse.

        Raises DaemonStartError (VehicleNotFoundError for the autopilot) when it cannot start,
        always before it arms or commands the vehicle; DaemonError when a loop fails later.
        """
        async with contextlib.AsyncExitStack() as stack:
            warm = warm_up()  # compile or load the core's kernels before anything flies
            log.info("warm-up: %s core ready in %.2f s", warm.backend, warm.seconds)
            t0 = self.clock()
            self.flightlog = self._open_log(t0)
            stack.callback(self._close_log)
            self.admission = FrameAdmission(
                self.codec, self.cfg.node_id, self.sanity_limits, stats=self.stats,
                flightlog=self.flightlog, rejects=self.rejects,
            )  # fmt: skip
            self.autopilot = autopilot = await self._start_autopilot(stack)
            tasks: list[asyncio.Task[None]] = []
            stack.push_async_callback(self._cancel, tasks)
            tasks.append(asyncio.create_task(self._state_loop(), name="state"))
            # everything else that can fail at start, before the vehicle is touched
            stack.push_async_callback(self.radio_link.close)
            await self._open_radio()
            self.brain = self._start_brain()
            self.ground.start(autopilot)
            stack.push_async_callback(self.ground.close)
            # from here on, however the run ends (a failed take-off too), the vehicle is left
            # with the configured shutdown action
            stack.push_async_callback(self._shutdown_action)
            await self._maybe_take_off()
            self._event("started", f"node {self.cfg.node_id} flying", config=self._summary())
            for name, coro in (
                ("transmit", self._transmit_loop()),
                ("receive", self._receive_loop()),
                ("control", self._control_loop()),
                ("flush", self._flush_loop()),
            ):
                tasks.append(asyncio.create_task(coro, name=name))
            stack.push_async_callback(self._cancel, tasks[1:])  # loops stop first
            self.ready.set()
            stopper = asyncio.create_task(self._stop.wait(), name="stop")
            try:
                done, _ = await asyncio.wait(
                    [stopper, *tasks], timeout=duration_s, return_when=asyncio.FIRST_COMPLETED
                )
                if not done:
                    self.stop(f"duration {duration_s:g} s elapsed")
                for task in done:
                    if task is not stopper and task.exception() is not None:
                        exc = task.exception()
                        self._event("loop_failed", f"{task.get_name()}: {exc!r}")
                        raise DaemonError(f"daemon loop {task.get_name()} failed: {exc}") from exc
            finally:
                stopper.cancel()
                if self.watchdog.commanding:  # its heartbeat says so from here on
                    self._report(self.watchdog.withhold("stopping"))
                self._event("stopping", self.stop_reason or "error", stats=self._stats_dict())

    @staticmethod
    async def _cancel(tasks: list[asyncio.Task[None]]) -> None:
        """Cancel and await `tasks`; a cancellation lost in a race (Python 3.11's wait_for
        swallows one that coincides with its result) is repeated, so stopping never hangs."""
        pending = {t for t in tasks if not t.done()}
        while pending:
            for task in pending:
                task.cancel()
            _, pending = await asyncio.wait(pending, timeout=0.5)
        await asyncio.gather(*tasks, return_exceptions=True)  # retrieve their outcomes

    # -- start-up and teardown --------------------------------------------------------------

    def _open_log(self, t_s: float) -> FlightLog:
        meta = {"node_id": str(self.cfg.node_id), "swarm": self.cfg.swarm,
                "config": self.cfg.model_dump_json()}  # fmt: skip
        try:
            flog = FlightLog(
                self.log_path,
                flush_interval_s=self.cfg.log.flush_interval_s,
                metadata=meta,
                clock_t_s=t_s,
            )
        except FlightLogError as exc:
            raise DaemonStartError(f"cannot start: {exc}") from exc
        self.rejects = RejectRecorder(flog, per_s=self.cfg.log.max_rejects_per_s)
        return flog

    def _close_log(self) -> None:
        if self.flightlog is not None:
            if self.rejects is not None:
                self.rejects.close(self.clock())  # the last summaries: no count lost
            self.flightlog.close()
            log.info("flight log %s closed", self.log_path)

    async def _start_autopilot(self, stack: contextlib.AsyncExitStack) -> Autopilot:
        ap_cfg = self.cfg.autopilot
        ap = self._autopilot_factory(self.cfg)
        await stack.enter_async_context(ap)
        try:  # "it answers" (heartbeat) and "it has a position" are separate waits
            state = await ap.wait_ready(
                ap_cfg.connect_timeout_s, state_timeout_s=ap_cfg.position_timeout_s
            )
        except AutopilotTimeout as exc:
            self._event("no_position" if ap.link_ok else "no_vehicle", str(exc))
            raise VehicleNotFoundError(f"cannot start: {exc}") from exc
        self._event("link_up", f"vehicle on {ap_cfg.connection}", flavour=state.flavour,
                    mode=state.mode, armed=state.armed)  # fmt: skip
        self._state = state
        self.watchdog.state_seen(state.t_s)
        return ap

    async def _maybe_take_off(self) -> None:
        flight = self.cfg.flight
        if not flight.arm_and_takeoff:
            return
        ap = self.autopilot
        assert ap is not None
        try:
            await ap.set_guided()
            self._event("guided", "mode set")
            await ap.arm()
            self._event("armed", "")
            await ap.takeoff(flight.takeoff_height_m, flight.takeoff_timeout_s)
        except AutopilotError as exc:
            self._event("takeoff_failed", str(exc))
            raise DaemonStartError(f"cannot start: take-off failed: {exc}") from exc
        self._event("airborne", f"at {flight.takeoff_height_m:g} m")

    async def _open_radio(self) -> None:
        try:
            await self.radio_link.open()
        except RadioError as exc:
            self._event("radio_error", str(exc))
            raise DaemonStartError(f"cannot start: radio {self.cfg.radio_spec}: {exc}") from exc

    def _start_brain(self) -> DroneBrain:
        """Build (and so warm up: compiled kernels, slot arrays) the Brain, before any arming."""
        try:
            return self._brain_factory(self.cfg)
        except (CompanionError, ValueError, ImportError, OSError) as exc:
            self._event("brain_error", str(exc))
            raise DaemonStartError(f"cannot start: the Brain: {exc}") from exc

    async def _shutdown_action(self) -> None:
        """Land, hold or hand back as configured; the link may be gone (the vehicle then
        falls back on its own setpoint timeout).

        Only a vehicle in the guided mode (ours) is touched: one the pilot took over (another
        mode) is left alone, whatever the action. handback: switch it to its position hold
        (ArduPilot LOITER, PX4 Hold) and stop streaming; if it refuses, brake to zero velocity
        in the guided mode instead (it then holds there).
        """
        ap = self.autopilot
        action = self.cfg.safety.shutdown_action
        if ap is None:
            return
        state = ap.latest
        held = self.watchdog.held_yaw_rad
        yaw = held if held is not None else (state.own.yaw_rad if state is not None else 0.0)
        if state is None or not state.guided:  # the pilot's (or nobody's): never touched
            mode = state.mode if state is not None else ""
            self._event("shutdown_action", f"{action} skipped: the vehicle is in {mode or '?'}",
                        mode=mode)  # fmt: skip
            return
        try:
            if action == "land":
                await ap.land()
            elif action == "hold":
                await ap.send_velocity_ne(0.0, 0.0, yaw)
            else:  # handback of a vehicle we command
                try:
                    await ap.hold()
                except (AutopilotTimeout, CommandRejected) as exc:
                    await ap.send_velocity_ne(0.0, 0.0, yaw)
                    why = f"handback: {exc}; braked to zero in the guided mode instead"
                    self._event("shutdown_action_failed", why)
                    return
            mode = ap.latest.mode if ap.latest is not None else ""
            self._event("shutdown_action", action, mode=mode)
        except (TimeoutError, AutopilotError) as exc:
            self._event("shutdown_action_failed", f"{action}: {exc}")
            log.error("shutdown action %s failed: %s", action, exc)

    # -- loops ------------------------------------------------------------------------------

    async def _state_loop(self) -> None:
        ap = self.autopilot
        assert ap is not None and self.flightlog is not None
        async for state in ap.states():
            self._on_state(state)

    def _on_state(self, state: AutopilotState) -> None:
        if state.link_ok and not self._own_state_sane(state):
            return  # as if the sample never came: the state goes stale, commanding stops
        prev = self._state
        self._state = state
        flog = self.flightlog
        assert flog is not None
        if prev is not None and prev.link_ok and not state.link_ok:
            self.stats.links_lost += 1
            last = self.watchdog.last_good_state_t_s
            # by the daemon's own clock: from the last state it got to the moment it knows
            delay = self.clock() - last if last is not None else math.nan
            self.stats.link_detection_delays_s.append(delay)
            self._event("link_lost", "autopilot silent: stopped commanding",
                        detection_delay_s=delay, last_state_t_s=last,
                        link_timeout_s=self.cfg.autopilot.link_timeout_s)  # fmt: skip
            self.watchdog.link_lost()
            return
        if not state.link_ok:
            return
        if prev is not None and not prev.link_ok:
            self._event("link_restored", "autopilot back", flavour=state.flavour,
                        state_t_s=state.own.t_s, mode=state.mode, armed=state.armed)  # fmt: skip
        self.watchdog.state_seen(state.t_s)
        if state.own.t_s <= self._last_logged_own_t_s:
            return  # a link-status sample repeating an old state: nothing new to log
        self._last_logged_own_t_s = state.own.t_s
        self.stats.states += 1
        flog.write("/own_state", state.t_s, own_state_record(state.own, state.armed, state.mode))

    def _own_state_sane(self, state: AutopilotState) -> bool:
        """Refuse (count, log) an own state that is not finite, absurd or older than the last."""
        problem = own_state_problem(state.own, self._last_sane_own_t_s, self.sanity_limits)
        if problem is None:
            self._last_sane_own_t_s = state.own.t_s
            return True
        counts = self.stats.own_state_rejected
        counts[problem] += 1
        if sum(counts.values()) == 1:
            self._event("own_state_rejected", f"autopilot state refused: {problem}")
        assert self.rejects is not None
        if not self.rejects.admit(state.t_s, "own_state", problem, counts[problem]):
            return False  # a flood: counted in the next summary record
        record = own_state_reject_record(state.own, problem, counts[problem])
        self.flightlog.write("/reject", state.t_s, record)  # type: ignore[union-attr]
        return False

    def _fresh_state(self, now_s: float) -> AutopilotState | None:
        """The latest state if the link is up and it is younger than safety.stale_state_s."""
        return self.watchdog.fresh(self._state, now_s)

    async def _ticks(self, period_s: float) -> AsyncIterator[float]:
        """The daemon's clock every `period_s`, on a fixed schedule (no drift from the work
        done between ticks); after falling behind (a suspended process) it restarts from now
        instead of bursting the ticks it missed."""
        next_t = self.clock()
        while True:
            next_t += period_s
            await asyncio.sleep(max(0.0, next_t - self.clock()))
            if next_t < self.clock() - period_s:
                next_t = self.clock()
            yield self.clock()

    async def _transmit_loop(self) -> None:
        async for now in self._ticks(1.0 / self.cfg.rates.radio_hz):
            state = self._fresh_state(now)
            if state is None or not self.radio_link.ok.is_set():
                continue
            own = state.own
            flags = protocol.MessageFlags.ESTIMATE_OK
            if state.armed:
                flags |= protocol.MessageFlags.ARMED
            if state.armed and own.height_m > 0.2:
                flags |= protocol.MessageFlags.AIRBORNE
            msg = NeighbourMessage(
                sender_id=self.cfg.node_id,
                seq=self._seq,
                vx_body_mps=own.vx_body_mps,
                vy_body_mps=own.vy_body_mps,
                yaw_rad=own.yaw_rad,
                height_m=own.height_m,
                flags=int(flags),
            )
            self._seq = protocol.next_sequence(self._seq, time.time())  # follows the wall clock
            try:
                payload = self.codec.encode(msg)
            except CompanionError as exc:  # a state the wire cannot carry (absurd values)
                self._event("tx_refused", str(exc))
                continue
            if await self.radio_link.send(payload):
                self.stats.transmitted += 1

    async def _receive_loop(self) -> None:
        """Each burst the radio link delivers: admitted, then fused (a restart happens inside)."""
        admission = self.admission
        assert admission is not None
        async for frames in self.radio_link.bursts():
            await self._on_receptions(admission.admit(frames))
            await asyncio.sleep(0)  # a flood of frames must not starve the control loop

    async def _on_receptions(self, receptions: list[Reception]) -> None:
        flog = self.flightlog
        assert flog is not None
        if not receptions:
            return
        try:
            if self.cfg.rates.step_on_reception:
                await self._step(self.clock(), receptions, trigger="reception")
            else:
                self._keep_pending(self.clock(), receptions)  # fused at the next control tick
        finally:  # logged after the setpoint went out: the log is not in the latency
            for r in receptions:
                flog.write("/reception", r.rx_time_s, reception_record(r))

    async def _control_loop(self) -> None:
        period = 1.0 / self.cfg.rates.control_hz
        async for now in self._ticks(period):
            if now - self._last_step_s < 0.5 * period:
                continue  # a reception just stepped the Brain and streamed a setpoint
            await self._step(now, [], trigger="timer")

    async def _flush_loop(self) -> None:
        flog, rejects = self.flightlog, self.rejects
        assert flog is not None and rejects is not None
        flush_every_s = self.cfg.log.flush_interval_s / 2
        period = min(flush_every_s, rejects.window_s / 2)
        next_flush_s = self.clock() + flush_every_s
        while True:
            await asyncio.sleep(period)
            now = self.clock()
            rejects.flush(now)  # summaries of floods that are over
            if now >= next_flush_s:
                flog.flush(now)
                next_flush_s = now + flush_every_s

    # -- the Brain and the watchdog ---------------------------------------------------------

    def _withhold(self, now_s: float, reason: str) -> None:
        self.stats.setpoints_withheld[reason] += 1
        self._report(self.watchdog.withhold(reason))

    def _report(self, change: Transition | None) -> None:
        if change is not None:
            self._event(change.kind, change.message)

    def _keep_pending(self, now_s: float, receptions: list[Reception]) -> None:
        """Hold receptions for the next Brain step; during an outage only the recent ones."""
        pending = self._pending + receptions if self._pending else receptions
        oldest_s = now_s - self.cfg.ekf.neighbour_timeout_s
        limit = 4 * self.cfg.ekf.max_neighbours
        if len(pending) > limit or (pending and pending[0].rx_time_s < oldest_s):
            pending = [r for r in pending[-limit:] if r.rx_time_s >= oldest_s]
        self._pending = pending

    async def _step(self, now_s: float, receptions: list[Reception], trigger: str) -> None:
        """Step the Brain and stream its setpoint, unless the watchdog says no."""
        state = self._fresh_state(now_s)
        if state is None:
            # No own state to fuse them with: keep them (bounded) for when the state is back.
            self._keep_pending(now_s, receptions)
            self._withhold(now_s, self.watchdog.blind_reason(self._state))
            return
        receptions = self._pending + receptions if self._pending else receptions
        self._pending = []
        self._last_step_s = now_s
        assert self.brain is not None
        command, diag = self.brain.step(now_s, state.own, receptions)
        self.stats.brain_steps += 1
        try:
            live = self.autopilot.latest if self.autopilot is not None else None
            why = self.watchdog.refusal(state, live, self.ground.paused, self._stop.is_set())
            if why:
                self._withhold(now_s, why)
            else:
                await self._send_command(now_s, state, command, receptions, trigger)
        finally:  # the setpoint first, the log after
            self._log_estimates(now_s, diag, {r.message.sender_id for r in receptions})

    async def _send_command(
        self,
        now_s: float,
        state: AutopilotState,
        command: VelocityCommand,
        receptions: list[Reception],
        trigger: str,
    ) -> None:
        """Clamp, turn to the local frame, send; then log the /command record."""
        ap = self.autopilot
        assert ap is not None
        self._report(self.watchdog.release(state.own.yaw_rad))
        held_yaw = self.watchdog.held_yaw_rad
        assert held_yaw is not None
        vx, vy, clamped = _clamp(command, self.cfg.safety.max_speed_mps)
        # `frames.body_to_ne` of one vector, in floats (numpy's per-call cost would dominate)
        c, s = math.cos(state.own.yaw_rad), math.sin(state.own.yaw_rad)
        vn, ve = c * vx - s * vy, s * vx + c * vy
        try:
            await ap.send_velocity_ne(vn, ve, held_yaw)
        except LinkLostError:
            self._withhold(now_s, "link_down")
            return
        sent_s = self.clock()
        self.stats.setpoints += 1
        latency = sent_s - min(r.rx_time_s for r in receptions) if receptions else None
        record = command_record(
            (vx, vy), (vn, ve), held_yaw, _rule_name(command.rule), now_s - state.own.t_s,
            clamped, trigger, sent_s - now_s, latency, len(receptions),
        )  # fmt: skip
        self.flightlog.write("/command", sent_s, record)  # type: ignore[union-attr]

    def _log_estimates(self, t_s: float, diag: BrainDiagnostics, heard: set[int]) -> None:
        """One /estimate record per neighbour updated in this step (state + covariance)."""
        st = self.stats
        st.brain_ignored += diag.n_ignored
        st.brain_no_slot += diag.n_no_slot
        st.brain_gated += diag.n_gated
        st.brain_resets += diag.n_reset
        # freed first: a neighbour heard again after its timeout is freed and re-created in the
        # same step, and the log must end with it being tracked
        for sid in diag.freed:
            self._event("neighbour_lost", f"neighbour {sid} silent: forgotten", sender_id=sid)
        for sid in diag.created:
            self._event("neighbour_new", f"neighbour {sid} heard", sender_id=sid)
        self.ground.set_neighbours(diag.neighbours)
        if diag.n_reset:
            self._event("filter_reset", f"{diag.n_reset} filter(s) reset by the health check")
        if not heard:
            return
        flog = self.flightlog
        assert flog is not None
        for n in diag.neighbours:
            if n.sender_id in heard:
                flog.write("/estimate", t_s, estimate_record(n))

    # -- the ground station (companion.ground_control) -------------------------------------

    def _ground_control(self, config_path: str | Path | None, save: bool) -> GroundControl:
        """The daemon's side of its ground station (params, pause/resume/handback/land)."""
        return GroundControl(
            get_cfg=lambda: self.cfg,
            reconfigure=self._reconfigure,
            # blind (no fresh own state) or deaf (radio down): the heartbeat says CRITICAL
            healthy=lambda: (self._fresh_state(self.clock()) is not None
                             and self.radio_link.ok.is_set()),
            commanding=lambda: self.watchdog.commanding,
            rejected=lambda: sum(self.stats.rejected.values()),
            event=self._event, clock=self.clock, config_path=config_path, save_params=save,
        )  # fmt: skip

    def _reconfigure(self, new_cfg: CompanionConfig, field: str) -> None:
        """A validated configuration from the ground (`field` changed): in force from the next
        step; a new filter bank when its shape changes (neighbours are then re-learned)."""
        self.cfg = new_cfg
        self.watchdog.stale_state_s = new_cfg.safety.stale_state_s
        if self.brain is not None:
            self.brain.params = new_cfg.brain_params()
        if field == "max_speed_mps" and self.autopilot is not None:
            self.autopilot.max_speed_mps = new_cfg.safety.max_speed_mps + 1e-6

    # -- helpers ----------------------------------------------------------------------------

    def _event(self, kind: str, message: str = "", **detail: Any) -> None:
        log.log(logging.WARNING if "lost" in kind or "error" in kind or "fail" in kind
                else logging.INFO, "%s: %s", kind, message)  # fmt: skip
        if self.flightlog is not None:
            self.flightlog.event(self.clock(), kind, message, **detail)
        self.ground.on_event(kind, message)

    def _summary(self) -> dict[str, Any]:
        c = self.cfg
        return {"node_id": c.node_id, "swarm": c.swarm, "radio": c.radio_spec,
                "autopilot": c.autopilot.connection, "keyed": c.key_file is not None}  # fmt: skip

    def _stats_dict(self) -> dict[str, Any]:
        d = dataclasses.asdict(self.stats)
        d["rejected"] = dict(self.stats.rejected)
        d["auth"] = self.codec.stats.as_dict()  # per-reason counts (companion.protocol)
        d["setpoints_withheld"] = dict(self.stats.setpoints_withheld)
        d["own_state_rejected"] = dict(self.stats.own_state_rejected)
        link_stats = getattr(self.autopilot, "link_stats", None)  # malformed, signature checks
        if link_stats is not None:
            d["autopilot_link"] = link_stats()
        return d


def _clamp(command: VelocityCommand, max_speed_mps: float) -> tuple[float, float, bool]:
    vx, vy = float(command.vx_body_mps), float(command.vy_body_mps)
    if not (math.isfinite(vx) and math.isfinite(vy)):
        return 0.0, 0.0, True
    speed = math.hypot(vx, vy)
    if speed > max_speed_mps:
        scale = max_speed_mps / speed
        return vx * scale, vy * scale, True
    return vx, vy, False


def _rule_name(rule: Any) -> str:
    return getattr(rule, "name", str(rule))


def _default_autopilot(cfg: CompanionConfig) -> Autopilot:
    return open_autopilot(
        cfg.autopilot.connection,
        cfg.autopilot.backend,
        link_timeout_s=cfg.autopilot.link_timeout_s,
        setpoint_rate_hz=max(cfg.rates.control_hz, 5.0),
        # the backend repeats our last setpoint only this long, then brakes and stops streaming
        setpoint_hold_s=min(cfg.safety.stale_state_s, 3.0 / cfg.rates.control_hz),
        max_speed_mps=cfg.safety.max_speed_mps + 1e-6,
        origin_ne_m=(cfg.arena.origin_north_m, cfg.arena.origin_east_m),
        **({"signing": cfg.autopilot.signing()} if cfg.autopilot.signing_key_file else {}),
    )


def _default_brain(cfg: CompanionConfig) -> DroneBrain:
    from companion.core.brain import Brain

    return Brain(cfg.brain_params(), cfg.node_id)


def main(
    cfg: CompanionConfig,
    *,
    duration_s: float | None = None,
    log_level: str | None = None,
    config_path: Path | None = None,
    save_params: bool = False,
) -> int:
    """Run the daemon in this process until SIGINT/SIGTERM; returns the exit code."""
    logging.basicConfig(
        level=(log_level or cfg.log.level).upper(),
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
    )

    async def _amain() -> int:
        daemon = Daemon(cfg, config_path=config_path, save_params=save_params)
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            loop.add_signal_handler(sig, daemon.stop, f"signal {signal.Signals(sig).name}")
        try:
            await daemon.run(duration_s)
        except DaemonStartError as exc:
            log.error("%s", exc)
            return EXIT_CANNOT_START
        except DaemonError as exc:
            log.error("%s", exc)
            return EXIT_FAILED
        finally:
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.remove_signal_handler(sig)
        log.info("stopped cleanly (%s); flight log %s", daemon.stop_reason, daemon.log_path)
        return EXIT_OK

    return asyncio.run(_amain())
