"""Live terminal status of a full-stack run: per drone mode, companion, estimated vs true.

`status_lines` is a pure function from a snapshot to text lines (tested on its own). `LiveView`
redraws a table of the same rows in place on a TTY (rich's `Live`, imported only then) and
degrades to one plain line every `plain_interval_s` when the output is a pipe or a file (CI logs
stay readable), and at once when the phase changes (so "all drones airborne" never follows a
line from the ground).

What the drones say comes from the run's ground station (`ground.app.Ground` on each vehicle's
GCS port, as a field team sees it): the vehicle's mode, the companion's state (its HEARTBEAT)
and its estimates of each neighbour (NAMED_VALUE_FLOAT, about 1 Hz); `ground_status` turns the
ground's `SwarmView` into the status mapping `drone_views` takes. Heights, speeds and the true
range/bearing come from the truth poses (bearing in the observer's body frame: 0 ahead, positive
to the right). What the ground has not heard yet shows as `?`.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, TextIO

from ground.view import SwarmView
from sitl_harness.truth import TruthPose

if TYPE_CHECKING:
    from rich.live import Live


@dataclass(frozen=True)
class NeighbourView:
    """What one drone believes about a neighbour, next to the truth."""

    node: str
    true_range_m: float
    true_bearing_rad: float
    est_range_m: float | None = None
    est_bearing_rad: float | None = None


@dataclass(frozen=True)
class DroneView:
    """One row of the live view."""

    node: str
    mode: str
    height_m: float | None
    speed_mps: float | None
    companion: str | None  #: the companion's state as the ground hears it (standby, active, ...)
    neighbours: tuple[NeighbourView, ...] = field(default=())


def true_relative(observer: TruthPose, target: TruthPose) -> tuple[float, float]:
    """True horizontal range and body-frame bearing of `target` seen from `observer`."""
    dn, de = target.north_m - observer.north_m, target.east_m - observer.east_m
    bearing = math.atan2(de, dn) - observer.yaw_rad
    return math.hypot(dn, de), (bearing + math.pi) % (2 * math.pi) - math.pi


def drone_views(
    nodes: Sequence[str],
    truth: Mapping[str, TruthPose],
    status: Mapping[str, Mapping[str, object]] | None = None,
) -> list[DroneView]:
    """Build the rows from the latest truth per node and the daemons' latest status (if any).

    A status is a mapping with optional `mode`, `companion` and `estimates`
    ({neighbour node: {"range_m": .., "bearing_rad": ..}}), as `ground_status` makes it.
    """
    status = status or {}
    views = []
    for node in nodes:
        pose = truth.get(node)
        st = status.get(node, {})
        estimates = st.get("estimates", {}) if isinstance(st, Mapping) else {}
        neighbours = []
        for other in nodes:
            if other == node or pose is None or other not in truth:
                continue
            rng, brg = true_relative(pose, truth[other])
            est = estimates.get(other, {}) if isinstance(estimates, Mapping) else {}
            neighbours.append(
                NeighbourView(
                    other, rng, brg, _num(est.get("range_m")), _num(est.get("bearing_rad"))
                )
            )
        mode = str(st.get("mode")) if st.get("mode") else None
        if mode is None:
            mode = "no truth" if pose is None else ("armed" if pose.armed else "disarmed")
        views.append(
            DroneView(
                node=node,
                mode=mode,
                height_m=None if pose is None else pose.height_m,
                speed_mps=None if pose is None else math.hypot(pose.vn_mps, pose.ve_mps),
                companion=str(st["companion"]) if st.get("companion") is not None else None,
                neighbours=tuple(neighbours),
            )
        )
    return views


def ground_status(view: SwarmView, nodes: Sequence[str]) -> dict[str, dict[str, object]]:
    """What the ground heard of each drone (node name = MAVLink system id), for `drone_views`."""
    status: dict[str, dict[str, object]] = {}
    for node in nodes:
        v = view.vehicles.get(int(node))
        if v is None:
            continue
        st: dict[str, object] = {"mode": v.mode if v.mode != "-" else None}
        if v.companion is not None:
            st["companion"] = "LOST" if v.companion.lost else v.companion.state
            st["estimates"] = {
                str(nid): {"range_m": e.range_m, "bearing_rad": e.bearing_rad}
                for nid, e in v.companion.estimates.items()
                if e.complete
            }
        status[node] = st
    return status


def _num(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def _fmt(value: float | None, fmt: str) -> str:
    """`value` formatted (never as -0.0), or a `?` padded to the same width when unknown."""
    if value is None:
        return "?".rjust(len(format(0.0, fmt)))
    text = format(value, fmt)
    return format(0.0, fmt) if float(text) == 0.0 else text


def _deg(value_rad: float | None) -> float | None:
    return None if value_rad is None else math.degrees(value_rad)


def header(t_s: float, duration_s: float, collisions: int, phase: str = "flying") -> str:
    """The live view's first line: the run's clock (or its phase) and the collisions so far."""
    clock = f"t={t_s:6.1f}/{duration_s:.0f} s" if phase == "flying" else f"{phase} ({t_s:.0f} s)"
    return f"swarmlink sim  {clock}  collisions so far: {collisions}"


def status_lines(
    t_s: float,
    duration_s: float,
    views: Sequence[DroneView],
    collisions: int,
    wide: bool = True,
    phase: str = "flying",
) -> list[str]:
    """The live view as text lines: a header, one line per drone, neighbours indented.

    `phase` "flying" shows `t_s` of `duration_s`; any other phase (e.g. "taking off") shows
    itself and the time spent in it.
    """
    lines = [header(t_s, duration_s, collisions, phase)]
    for v in views:
        lines.append(
            f"  drone {v.node:>3}  {v.mode:<10} h={_fmt(v.height_m, '4.2f')} m"
            f"  v={_fmt(v.speed_mps, '4.2f')} m/s  companion={v.companion or '?'}"
        )
        if wide:
            for n in v.neighbours:
                lines.append(
                    f"      -> {n.node:>3}  range est {_fmt(n.est_range_m, '5.2f')}"
                    f" / true {n.true_range_m:5.2f} m   bearing est "
                    f"{_fmt(_deg(n.est_bearing_rad), '5.0f')}"
                    f" / true {math.degrees(n.true_bearing_rad):5.0f} deg"
                )
    return lines


def plain_line(
    t_s: float, views: Sequence[DroneView], collisions: int, phase: str = "flying"
) -> str:
    """A one-line summary for logs (no cursor control)."""
    parts = [
        f"{v.node}:{v.mode}/{_fmt(v.height_m, '.1f').strip()}m/{v.companion or '?'}" for v in views
    ]
    clock = f"t={t_s:6.1f}s" if phase == "flying" else f"{phase} {t_s:.0f}s"
    return f"[sim {clock}] " + " ".join(parts) + f" collisions={collisions}"


def status_table(head: str, views: Sequence[DroneView], wide: bool = True) -> Any:
    """The live view as a rich `Table`: `head` (see `header`) as its title, one row per drone
    and, when `wide`, one per neighbour under it (estimate / truth)."""
    from rich.table import Table
    from rich.text import Text

    table = Table(title=Text(head), title_justify="left", box=None, pad_edge=False)
    for name in ("drone", "mode", "h m", "v m/s", "companion", "range est / true m",
                 "bearing est / true deg"):  # fmt: skip
        table.add_column(name, justify="left" if name in ("mode", "companion") else "right")
    for v in views:
        comp = v.companion or "?"
        style = "bold red" if comp == "LOST" else None
        table.add_row(
            Text(v.node), Text(v.mode), _fmt(v.height_m, "4.2f"), _fmt(v.speed_mps, "4.2f"),
            Text(comp), "", "", style=style,
        )  # fmt: skip
        if wide:
            for n in v.neighbours:
                table.add_row(
                    Text(f"-> {n.node}"), "", "", "", "",
                    f"{_fmt(n.est_range_m, '5.2f')} / {n.true_range_m:5.2f}",
                    f"{_fmt(_deg(n.est_bearing_rad), '5.0f')} / "
                    f"{math.degrees(n.true_bearing_rad):5.0f}",
                    style="dim",
                )  # fmt: skip
    return table


class LiveView:
    """Draws the status table in place on a TTY, or prints plain lines now and then."""

    def __init__(
        self,
        stream: TextIO | None = None,
        mode: str = "auto",
        plain_interval_s: float = 5.0,
        max_lines: int = 60,
    ):
        self.stream = stream if stream is not None else sys.stdout
        is_tty = bool(getattr(self.stream, "isatty", lambda: False)())
        if mode not in ("auto", "tty", "plain", "off"):
            raise ValueError(f"live mode must be auto|tty|plain|off, got {mode!r}")
        self.mode = ("tty" if is_tty else "plain") if mode == "auto" else mode
        self.plain_interval_s = plain_interval_s
        self.max_lines = max_lines
        self._live: Live | None = None  #: the TTY's redrawn table, from the first update
        self._last_plain: float | None = None
        self._last_phase: str | None = None
        #: a line kept under the redrawn block (e.g. the Foxglove URL while a run flies)
        self.banner: str | None = None

    def update(
        self,
        t_s: float,
        duration_s: float,
        views: Sequence[DroneView],
        collisions: int,
        phase: str = "flying",
    ) -> None:
        """Show the latest snapshot (rate-limited in plain mode)."""
        if self.mode == "off":
            return
        if self.mode == "plain":
            now = time.monotonic()
            new_phase, self._last_phase = phase != self._last_phase, phase
            if (
                new_phase
                or self._last_plain is None
                or now - self._last_plain >= self.plain_interval_s
            ):
                self._last_plain = now
                print(plain_line(t_s, views, collisions, phase), file=self.stream, flush=True)
            return
        from rich.console import Group
        from rich.text import Text

        wide = 1 + sum(1 + len(v.neighbours) for v in views) <= self.max_lines
        head = header(t_s, duration_s, collisions, phase)
        table = status_table(head, views, wide=wide)
        block = Group(table, Text(self.banner)) if self.banner else table
        if self._live is None:
            from rich.console import Console
            from rich.live import Live

            console = Console(file=self.stream, force_terminal=True, highlight=False)
            self._live = Live(block, console=console, auto_refresh=False, redirect_stdout=False,
                              redirect_stderr=False)  # fmt: skip
            self._live.start()
        self._live.update(block, refresh=True)

    def message(self, text: str) -> None:
        """Print a line above the table (crash reports, progress) without breaking the redraw."""
        if self._live is not None:
            self._live.console.print(text, markup=False, highlight=False, soft_wrap=True)
            return
        print(text, file=self.stream, flush=True)

    def close(self) -> None:
        """Leave the last table on screen (and the cursor shown); plain output needs nothing."""
        if self._live is not None:
            self._live.stop()
            self._live = None
