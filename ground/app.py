"""The ground tool's main loop: endpoints in, view, table, Foxglove, record; commands out.

`Ground` owns the endpoint threads (ground/endpoints.py), which put every message on one queue;
`step()` drains it into the `SwarmView`, the recorder and the event log, and marks silent
systems lost. `run()` steps until a duration is up (or Ctrl-C), redrawing the table every
`refresh_s` and publishing to Foxglove. `command()` and `set_param()` address companions
(component 191 of one system, or all) through the endpoint each was last heard on and wait for
their answers (COMMAND_ACK, PARAM_VALUE) while stepping, so nothing is missed meanwhile.
"""

from __future__ import annotations

import logging
import math
import queue
import sys
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TextIO

from ground import companion_link as cl
from ground.endpoints import Endpoint, EndpointLink
from ground.record import GroundRecorder
from ground.streams import StreamRequests
from ground.table import render
from ground.view import LOST_AFTER_S, Event, SwarmView, is_autopilot_heartbeat

log = logging.getLogger(__name__)

ANSWER_TIMEOUT_S = 3.0  #: wait for a COMMAND_ACK / PARAM_VALUE before resending
ATTEMPTS = 3
MAV_RESULT = {0: "accepted", 1: "temporarily rejected", 2: "denied", 3: "unsupported",
              4: "failed", 5: "in progress", 6: "cancelled"}  # fmt: skip


@dataclass(frozen=True)
class Answer:
    """What one companion answered: `ok`, a short text, and the raw value or result."""

    system_id: int
    ok: bool
    text: str
    value: float | None = None


class _LiveTable:
    """The table redrawn in place on a terminal (rich's `Live`, imported only here)."""

    def __init__(self, out: TextIO) -> None:
        from rich.console import Console
        from rich.live import Live

        console = Console(file=out, force_terminal=True, highlight=False)
        self._live = Live(console=console, auto_refresh=False, redirect_stdout=False,
                          redirect_stderr=False)  # fmt: skip
        self._live.start()

    def show(self, text: str) -> None:
        from rich.text import Text

        self._live.update(Text(text), refresh=True)

    def message(self, line: str) -> None:
        self._live.console.print(line, markup=False, highlight=False, soft_wrap=True)

    def close(self) -> None:
        self._live.stop()


class Ground:
    """Endpoints, the swarm view and the outputs; see the module docstring."""

    def __init__(
        self,
        endpoints: Sequence[Endpoint],
        *,
        recorder: GroundRecorder | None = None,
        foxglove: Any = None,
        origin: tuple[float, float] | None = None,
        out: TextIO | None = None,
        clock: Callable[[], float] = time.monotonic,
        lost_after_s: float = LOST_AFTER_S,
        signing_keys: Mapping[str, bytes] | None = None,
    ) -> None:
        self.view = SwarmView(origin, lost_after_s)
        self.recorder = recorder
        self.foxglove = foxglove
        self.out = out or sys.stdout
        self._screen: _LiveTable | None = None  #: the redrawn table while `run` draws one
        self.clock = clock
        self._queue: queue.Queue[tuple[str, Any, float]] = queue.Queue()
        keys = signing_keys or {}  #: endpoint spec -> MAVLink 2 signing key of that link
        self.links = [
            EndpointLink(ep, self._on_message, self._on_state, signing_key=keys.get(ep.spec))
            for ep in endpoints
        ]
        self._by_name = {link.name: link for link in self.links}
        self._watchers: list[Callable[[Any, int], None]] = []
        self.streams = StreamRequests()  #: asks each vehicle for its telemetry (ArduPilot)

    # -- life cycle ---------------------------------------------------------------------------

    def start(self) -> Ground:
        for link in self.links:
            link.start()
        return self

    def close(self) -> None:
        for link in self.links:
            link.close()
        self.step()  # what arrived meanwhile still reaches the record

    def __enter__(self) -> Ground:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- threads -> main loop -----------------------------------------------------------------

    def _on_message(self, link: EndpointLink, msg: Any, t_s: float) -> None:
        self._queue.put((link.name, msg, t_s))

    def _on_state(self, link: EndpointLink, up: bool, why: str) -> None:
        self._queue.put((link.name, ("link", up, why), self.clock()))

    def step(self, timeout_s: float = 0.0) -> int:
        """Handle everything queued (waiting up to `timeout_s` for the first); how many."""
        n = 0
        deadline = self.clock() + timeout_s
        while True:
            try:
                wait = max(0.0, deadline - self.clock()) if n == 0 else 0.0
                name, msg, t_s = self._queue.get(timeout=wait) if wait else self._queue.get_nowait()
            except queue.Empty:
                break
            n += 1
            if isinstance(msg, tuple):
                _, up, why = msg
                text = f"endpoint {name}: {'up' if up else 'down'} ({why})"
                self._say(Event(t_s, 0, "endpoint_up" if up else "endpoint_down", text))
                continue
            before = self.view.vehicles.get(msg.get_srcSystem())
            back = before is not None and before.lost
            self.view.handle(msg, name, t_s)
            if msg.get_type() == "HEARTBEAT" and is_autopilot_heartbeat(msg):
                self._request_streams(msg, name, t_s, back)
            if self.recorder is not None:
                self.recorder.message(msg, name, t_s)
            for watch in list(self._watchers):
                watch(msg, msg.get_srcSystem())
        self.view.tick(self.clock())
        for event in self.view.events():
            self._say(event)
        return n

    def _request_streams(self, heartbeat: Any, link_name: str, t_s: float, back: bool) -> None:
        """Ask a vehicle for its streams on the link it was heard on, when they are due."""
        sysid, compid = heartbeat.get_srcSystem(), heartbeat.get_srcComponent()
        v = self.view.vehicles.get(sysid)
        link = self._by_name.get(link_name)
        if v is None or link is None:
            return
        if not self.streams.due(sysid, t_s, v.position_t_s, v.attitude_t_s, back):
            return
        for msg_id, interval_us in self.streams.intervals_us():
            link.send(
                lambda mav, m=msg_id, i=interval_us: mav.command_long_encode(
                    sysid, compid, 511, 0, m, i, 0, 0, 0, 0, 0
                )  # MAV_CMD_SET_MESSAGE_INTERVAL
            )

    def _say(self, event: Event) -> None:
        who = f"system {event.system_id}: " if event.system_id and event.kind == "text" else ""
        line = f"[ground] {who}{event.text}"
        if self._screen is not None:
            self._screen.message(line)  # above the redrawn table
        else:
            self.out.write(line + "\n")
            self.out.flush()
        if self.recorder is not None:
            self.recorder.write(
                "/ground/event",
                {
                    "t_s": event.t_s,
                    "sysid": event.system_id,
                    "kind": event.kind,
                    "text": event.text,
                    "severity": event.severity,
                },
            )

    # -- the live loop ------------------------------------------------------------------------

    def run(
        self,
        duration_s: float = 0.0,
        refresh_s: float = 1.0,
        live: bool | None = None,
        publish_s: float = 0.2,
    ) -> None:
        """Step until `duration_s` (0: until Ctrl-C), redrawing and publishing as it goes."""
        live = self.out.isatty() if live is None else live
        end = self.clock() + duration_s if duration_s > 0 else math.inf
        next_draw = next_pub = self.clock()
        screen = self._screen = _LiveTable(self.out) if live and refresh_s > 0 else None
        try:
            while self.clock() < end:
                self.step(timeout_s=0.05)
                now = self.clock()
                if self.foxglove is not None and now >= next_pub:
                    self.foxglove.publish(self.view, now)
                    next_pub = now + publish_s
                if refresh_s > 0 and now >= next_draw:
                    text = render(self.view, now)
                    if screen is not None:
                        screen.show(text)
                    else:
                        self.out.write(text + "\n\n")
                        self.out.flush()
                    next_draw = now + refresh_s
        finally:
            self._screen = None
            if screen is not None:
                screen.close()

    def wait_for_companions(self, targets: Iterable[int] | None, timeout_s: float) -> list[int]:
        """Step until the companions in `targets` (None: any, then a second more) are heard."""
        want = None if targets is None else set(targets)
        end = self.clock() + timeout_s
        first_seen = math.inf
        while self.clock() < end:
            self.step(timeout_s=0.05)
            seen = set(self.view.companions())
            if want is not None and want <= seen:
                break
            if want is None and seen:
                first_seen = min(first_seen, self.clock())
                if self.clock() - first_seen > 1.0:  # give the others a moment to show up
                    break
        seen = set(self.view.companions())
        return sorted(seen if want is None else want & seen)

    # -- commands to companions ---------------------------------------------------------------

    def _send(self, sysid: int, build: Callable[[Any], Any]) -> bool:
        v = self.view.vehicles.get(sysid)
        link = self._by_name.get(v.endpoint) if v is not None else None
        sent = link.send(build) if link is not None else False
        if self.recorder is not None:
            self.recorder.write("/ground/sent", {"t_s": self.clock(), "sysid": sysid, "sent": sent})
        return sent

    def _ask(
        self, sysids: Sequence[int], build: Callable[[int, Any], Any], answer: Callable[..., Any]
    ) -> dict[int, Answer]:
        """Send to each system, resend until each answered or ATTEMPTS ran out."""
        answers: dict[int, Answer] = {}

        def watch(msg: Any, sysid: int) -> None:
            if sysid in sysids and sysid not in answers:
                got = answer(msg, sysid)
                if got is not None:
                    answers[sysid] = got

        self._watchers.append(watch)
        try:
            for _ in range(ATTEMPTS):
                for s in sysids:
                    if s not in answers:
                        self._send(s, lambda mav, s=s: build(s, mav))
                end = self.clock() + ANSWER_TIMEOUT_S
                while self.clock() < end and len(answers) < len(sysids):
                    self.step(timeout_s=0.05)
                if len(answers) == len(sysids):
                    break
        finally:
            self._watchers.remove(watch)
        for s in sysids:
            answers.setdefault(s, Answer(s, False, "no answer"))
        if self.recorder is not None:
            for a in answers.values():
                self.recorder.write(
                    "/ground/sent",
                    {"t_s": self.clock(), "sysid": a.system_id, "ok": a.ok, "answer": a.text},
                )
        return answers

    def command(self, name: str, sysids: Sequence[int]) -> dict[int, Answer]:
        """Send a companion command (`pause`, `resume`, `handback`, `land`) to each system."""
        cmd = cl.command_id(name)

        def build(sysid: int, mav: Any) -> Any:
            return mav.command_long_encode(
                sysid, cl.COMPANION_COMPONENT, cmd, 0, 0, 0, 0, 0, 0, 0, 0
            )

        def answer(msg: Any, sysid: int) -> Answer | None:
            if msg.get_type() != "COMMAND_ACK" or msg.command != cmd:
                return None
            if msg.get_srcComponent() != cl.COMPANION_COMPONENT or msg.result == 5:
                return None  # IN_PROGRESS: the final answer follows
            result = MAV_RESULT.get(msg.result, str(msg.result))
            return Answer(sysid, msg.result == 0, f"{name}: {result}", float(msg.result))

        return self._ask(sysids, build, answer)

    def set_param(self, name: str, value: float, sysids: Sequence[int]) -> dict[int, Answer]:
        """PARAM_SET on each companion; ok when its PARAM_VALUE echoes the value."""
        pid = name.encode()

        def build(sysid: int, mav: Any) -> Any:
            return mav.param_set_encode(sysid, cl.COMPANION_COMPONENT, pid, float(value), 9)

        def answer(msg: Any, sysid: int) -> Answer | None:
            if msg.get_type() != "PARAM_VALUE" or msg.get_srcComponent() != cl.COMPANION_COMPONENT:
                return None
            if cl.param_name(msg.param_id) != name:
                return None
            now = float(msg.param_value)
            ok = math.isclose(now, float(value), rel_tol=1e-6, abs_tol=1e-6)
            text = f"{name} = {now:g}" + ("" if ok else f" (refused {value:g})")
            return Answer(sysid, ok, text, now)

        return self._ask(sysids, build, answer)
