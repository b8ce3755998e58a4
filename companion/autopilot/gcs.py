"""The companion as a MAVLink component a stock ground station understands (component 191).

What a GCS (QGC, Mission Planner, MAVProxy) gets from it, through the autopilot's routing:

- HEARTBEAT (sent by the link, `MAV_TYPE_ONBOARD_CONTROLLER`) whose `system_status` is
  `GcsComponent.system_status`: STANDBY, ACTIVE or CRITICAL, set by the daemon;
- STATUSTEXT (`status_text`), rate-limited (a burst of 5, then one per 2 s; what is dropped is
  counted and said in the next text that goes out);
- per-neighbour estimates as NAMED_VALUE_FLOAT (`R<id>` range m, `B<id>` bearing deg,
  `RSD<id>`/`BSD<id>` their standard deviations), a plain message every stock GCS lists and
  graphs, and that no autopilot acts on. One neighbour's four values go out at a time, round
  robin, paced by a byte budget for all unsolicited traffic (`budget_bps`, 500 B/s by default):
  each neighbour at most `estimate_rate_hz` (1 Hz), less when there are many (measured with
  10 neighbours: 0.45 Hz each, 499 B/s in all; tests/companion/autopilot/test_gcs_budget.py);
- the parameter protocol (PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET -> PARAM_VALUE,
  REAL32) over a `ParamTable`: a refused value is answered with the current value (and a
  STATUSTEXT why), an unknown name gets no PARAM_VALUE (as autopilots do) but a STATUSTEXT;
- COMMAND_LONG to component 191, always answered with COMMAND_ACK: a handler returns a
  MAV_RESULT, or an awaitable of one (then IN_PROGRESS goes out at once, the result after);
  commands without a handler are UNSUPPORTED.

Sans clock of its own: times come in as arguments, bytes go out through `link.send_message`.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import math
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass
from typing import Any, Protocol

from companion.autopilot.codec import mavlink2
from companion.mavlink_schema import TEXT_PREFIX, estimate_name

log = logging.getLogger(__name__)

TEXT_BURST, TEXT_PERIOD_S = 5, 2.0  #: STATUSTEXT rate limit: a burst, then one per period
CommandResult = int | Awaitable[int]
CommandHandler = Callable[[Sequence[float]], CommandResult]


class GcsLink(Protocol):
    """What the component needs of the MAVLink link it shares with the autopilot backend."""

    @property
    def mav(self) -> Any:
        """The pymavlink encoder (`mav.<message>_encode`)."""

    def send_message(self, msg: Any) -> int:
        """Send one message from component 191; the bytes it took on the wire."""


class ParamTable(Protocol):
    """The parameters a GCS may list, read and set (names at most 16 characters)."""

    def names(self) -> list[str]: ...

    def get(self, name: str) -> float: ...

    def set(self, name: str, value: float, source: str) -> float:
        """Apply `value` and return the value now in force; ValueError (why) when refused,
        KeyError for an unknown name."""
        ...


@dataclass(frozen=True, slots=True)
class Estimate:
    """One neighbour's estimate as the GCS sees it (own body frame, bearing from the nose)."""

    sender_id: int
    range_m: float
    bearing_rad: float
    range_sd_m: float
    bearing_sd_rad: float


class GcsComponent:
    """The GCS-facing protocol of the companion component; feed it messages with `handle`."""

    def __init__(
        self,
        link: GcsLink,
        params: ParamTable,
        commands: dict[int, CommandHandler],
        *,
        budget_bps: float = 500.0,
        estimate_rate_hz: float = 1.0,
        now_s: float = 0.0,
    ) -> None:
        self.link = link
        self.params = params
        self.commands = commands
        self.budget_bps = budget_bps
        self.estimate_rate_hz = estimate_rate_hz
        self.system_status = mavlink2.MAV_STATE_STANDBY
        self._tokens = 0.0  # bytes that may go out now (refilled at budget_bps, never above it)
        self._round_bytes = 4 * 25  # what one neighbour's estimate took last time
        self._tokens_t = now_s
        self._text_tokens = float(TEXT_BURST)
        self._text_t = now_s
        self.texts_dropped = 0
        self._estimates: dict[int, Estimate] = {}
        self._sent_t: dict[int, float] = {}
        self._order: list[int] = []
        self.bytes_sent = 0  #: unsolicited bytes (heartbeat, texts, estimates)
        self.bytes_answered = 0  #: bytes of answers to a GCS's requests (params, acks)
        self._tasks: set[asyncio.Task[None]] = set()

    # -- unsolicited traffic ------------------------------------------------------------------

    def count_heartbeat(self, n_bytes: int) -> None:
        """The link sent our heartbeat: it counts against the budget."""
        self._tokens -= n_bytes
        self.bytes_sent += n_bytes

    def status_text(self, now_s: float, severity: int, text: str, reply: bool = False) -> bool:
        """Send a STATUSTEXT unless the rate limit says no (then it is counted); True if sent.

        A `reply` answers a ground station's own request (a refused or unknown parameter): it is
        never dropped by the limit, since the GCS asked for it and its rate is the GCS's.
        """
        self._text_tokens = min(
            TEXT_BURST, self._text_tokens + (now_s - self._text_t) / TEXT_PERIOD_S
        )
        self._text_t = now_s
        if self._text_tokens < 1.0 and not reply:
            self.texts_dropped += 1
            return False
        self._text_tokens = max(0.0, self._text_tokens - 1.0)
        if self.texts_dropped:
            text = f"{text} (+{self.texts_dropped} not shown)"
            self.texts_dropped = 0
        self._refill(now_s)
        data = (TEXT_PREFIX + text).encode("ascii", "replace")[:50]
        n = self.link.send_message(self.link.mav.statustext_encode(severity, data, 0, 0))
        self._tokens -= n
        self.bytes_sent += n
        return True

    def set_estimates(self, estimates: Sequence[Estimate]) -> None:
        """The neighbours tracked now (replaces the previous set)."""
        self._estimates = {e.sender_id: e for e in estimates}
        self._order = [s for s in self._order if s in self._estimates]
        self._order += [s for s in self._estimates if s not in self._order]

    def tick(self, now_s: float, time_boot_ms: int) -> None:
        """Send the estimates that are due and fit the byte budget (call a few times a second)."""
        self._refill(now_s)
        min_gap_s = 1.0 / self.estimate_rate_hz
        for _ in range(len(self._order)):
            sid = self._order[0]
            due = now_s - self._sent_t.get(sid, -math.inf) >= min_gap_s
            if not due or self._tokens < self._round_bytes:  # never borrow: the budget holds
                return
            self._order.append(self._order.pop(0))
            self._send_estimate(self._estimates[sid], time_boot_ms)
            self._sent_t[sid] = now_s

    def _send_estimate(self, e: Estimate, time_boot_ms: int) -> None:
        mav = self.link.mav
        start = self.bytes_sent
        for name, value in (
            (estimate_name("R", e.sender_id), e.range_m),
            (estimate_name("B", e.sender_id), math.degrees(e.bearing_rad)),
            (estimate_name("RSD", e.sender_id), e.range_sd_m),
            (estimate_name("BSD", e.sender_id), math.degrees(e.bearing_sd_rad)),
        ):
            n = self.link.send_message(
                mav.named_value_float_encode(time_boot_ms, name.encode(), float(value))
            )
            self._tokens -= n
            self.bytes_sent += n
        self._round_bytes = self.bytes_sent - start

    def _refill(self, now_s: float) -> None:
        # at most one second's budget saved up: a quiet spell does not buy a burst
        self._tokens = min(
            self.budget_bps, self._tokens + (now_s - self._tokens_t) * self.budget_bps
        )
        self._tokens_t = now_s

    # -- requests from a GCS ------------------------------------------------------------------

    def handle(self, msg: Any, now_s: float) -> None:
        """A message addressed to component 191 (or a broadcast parameter request)."""
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            for name in self.params.names():
                self._param_value(name)
        elif kind == "PARAM_REQUEST_READ":
            names = self.params.names()
            name = _param_id(msg.param_id)
            if msg.param_index >= 0:  # by index (a name is then ignored, as MAVLink says)
                name = names[msg.param_index] if msg.param_index < len(names) else ""
            if name in names:
                self._param_value(name)
            else:
                asked = name if msg.param_index < 0 else f"#{msg.param_index}"
                self.status_text(
                    now_s, mavlink2.MAV_SEVERITY_WARNING, f"no parameter {asked}", reply=True
                )
        elif kind == "PARAM_SET":
            self._param_set(msg, now_s)
        elif kind in ("COMMAND_LONG", "COMMAND_INT"):
            self._command(msg)

    def _param_set(self, msg: Any, now_s: float) -> None:
        name = _param_id(msg.param_id)
        source = f"{msg.get_srcSystem()}/{msg.get_srcComponent()}"
        try:
            self.params.set(name, float(msg.param_value), source)
        except KeyError:
            self.status_text(
                now_s, mavlink2.MAV_SEVERITY_WARNING, f"no parameter {name}", reply=True
            )
            return
        except ValueError as exc:
            self.status_text(
                now_s, mavlink2.MAV_SEVERITY_WARNING, f"{name} refused: {exc}", reply=True
            )
        self._param_value(name)  # the value in force: the new one, or the old if refused

    def _param_value(self, name: str) -> None:
        names = self.params.names()
        n = self.link.send_message(
            self.link.mav.param_value_encode(
                name.encode(), float(self.params.get(name)), mavlink2.MAV_PARAM_TYPE_REAL32,
                len(names), names.index(name),
            )
        )  # fmt: skip
        self.bytes_answered += n

    def _command(self, msg: Any) -> None:
        handler = self.commands.get(msg.command)
        names = ("param1", "param2", "param3", "param4", "param5", "param6", "param7")
        if msg.get_type() == "COMMAND_INT":
            names = ("param1", "param2", "param3", "param4", "x", "y", "z")
        params = [float(getattr(msg, n)) for n in names]
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        if handler is None:
            self._ack(msg.command, mavlink2.MAV_RESULT_UNSUPPORTED, src)
            return
        try:
            result = handler(params)
        except Exception:  # a handler bug must still answer the GCS
            log.exception("GCS command %d failed", msg.command)
            self._ack(msg.command, mavlink2.MAV_RESULT_FAILED, src)
            return
        if not inspect.isawaitable(result):
            self._ack(msg.command, int(result), src)
            return
        self._ack(msg.command, mavlink2.MAV_RESULT_IN_PROGRESS, src)
        task = asyncio.ensure_future(self._finish(msg.command, result, src))
        self._tasks.add(task)
        task.add_done_callback(self._tasks.discard)

    async def _finish(self, command: int, result: Awaitable[int], src: tuple[int, int]) -> None:
        try:
            code = int(await result)
        except Exception:
            log.exception("GCS command %d failed", command)
            code = mavlink2.MAV_RESULT_FAILED
        self._ack(command, code, src)

    def _ack(self, command: int, result: int, src: tuple[int, int]) -> None:
        n = self.link.send_message(
            self.link.mav.command_ack_encode(command, result, 0, 0, src[0], src[1])
        )
        self.bytes_answered += n

    async def close(self) -> None:
        """Wait for (cancel) commands still running."""
        for task in list(self._tasks):
            task.cancel()
        if self._tasks:
            await asyncio.gather(*self._tasks, return_exceptions=True)


def _param_id(raw: Any) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", "replace")
    return str(raw).split("\x00", 1)[0]
