"""Live terminal status of a full-stack run: per drone mode, rule, estimated vs true neighbours.

`status_lines` is a pure function from a snapshot to text lines (tested on its own). `LiveView`
redraws that block in place on a TTY (ANSI cursor moves) and degrades to one plain line every
`plain_interval_s` when the output is a pipe or a file (CI logs stay readable).

The true range/bearing come from the truth poses (bearing in the observer's body frame: 0 ahead,
positive to the right). The daemons publish no status topic: their mode, rule and estimates are
read from their MCAP flight logs as those grow (`FlightLogTail`, up to one flush interval late),
and show as `?` until a daemon has logged them.
"""

from __future__ import annotations

import io
import json
import math
import sys
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import TextIO

from sitl_harness.truth import TruthPose

_MAGIC_BYTES = 8
_OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x04, 0x05, 0x06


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
    rule: str | None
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

    A status is a mapping with optional `mode`, `rule` and `estimates`
    ({neighbour node: {"range_m": .., "bearing_rad": ..}}).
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
                rule=str(st["rule"]) if st.get("rule") is not None else None,
                neighbours=tuple(neighbours),
            )
        )
    return views


def _num(value: object) -> float | None:
    return float(value) if isinstance(value, int | float) and math.isfinite(value) else None


def _fmt(value: float | None, fmt: str) -> str:
    """`value` formatted, or a `?` padded to the same width when unknown."""
    return "?".rjust(len(format(0.0, fmt))) if value is None else format(value, fmt)


def _deg(value_rad: float | None) -> float | None:
    return None if value_rad is None else math.degrees(value_rad)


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
    clock = f"t={t_s:6.1f}/{duration_s:.0f} s" if phase == "flying" else f"{phase} ({t_s:.0f} s)"
    head = f"swarmlink sim  {clock}  collisions so far: {collisions}"
    lines = [head]
    for v in views:
        lines.append(
            f"  drone {v.node:>3}  {v.mode:<10} h={_fmt(v.height_m, '4.2f')} m"
            f"  v={_fmt(v.speed_mps, '4.2f')} m/s  rule={v.rule or '?'}"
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
    parts = [f"{v.node}:{v.mode}/{_fmt(v.height_m, '.1f')}m/{v.rule or '?'}" for v in views]
    clock = f"t={t_s:6.1f}s" if phase == "flying" else f"{phase} {t_s:.0f}s"
    return f"[sim {clock}] " + " ".join(parts) + f" collisions={collisions}"


class LiveView:
    """Draws the status block in place on a TTY, or prints plain lines now and then."""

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
        self._drawn = 0
        self._last_plain: float | None = None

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
            if self._last_plain is None or now - self._last_plain >= self.plain_interval_s:
                self._last_plain = now
                print(plain_line(t_s, views, collisions, phase), file=self.stream, flush=True)
            return
        lines = status_lines(t_s, duration_s, views, collisions, phase=phase)
        if len(lines) > self.max_lines:
            lines = status_lines(t_s, duration_s, views, collisions, wide=False, phase=phase)
        out = []
        if self._drawn:
            out.append(f"\x1b[{self._drawn}F")  # cursor up to the start of the block
        out.extend(f"{line}\x1b[K\n" for line in lines)
        if self._drawn > len(lines):
            out.append("\x1b[J")  # clear what the previous, longer block left below
        self.stream.write("".join(out))
        self.stream.flush()
        self._drawn = len(lines)

    def message(self, text: str) -> None:
        """Print a line above the block (crash reports, progress) without breaking the redraw."""
        if self.mode == "tty" and self._drawn:
            self.stream.write(f"\x1b[{self._drawn}F\x1b[J")
            self._drawn = 0
        print(text, file=self.stream, flush=True)


class FlightLogTail:
    """Follows a growing MCAP flight log: each `poll` parses the records completed since the last.

    Only whole records are parsed (a chunk being written is left for the next poll), so reading
    a file that a daemon is appending to is safe and costs only the new bytes.
    """

    def __init__(self, path: Path):
        self.path = Path(path)
        self.pos = _MAGIC_BYTES
        self.topics: dict[int, str] = {}
        self.errors = 0

    def poll(self, topics: set[str] | None = None) -> list[tuple[str, dict]]:
        """New (topic, message) pairs, in file order."""
        try:
            with open(self.path, "rb") as fh:
                fh.seek(self.pos)
                data = fh.read()
        except FileNotFoundError:
            return []
        out: list[tuple[str, dict]] = []
        off = 0
        while off + 9 <= len(data):
            opcode = data[off]
            length = int.from_bytes(data[off + 1 : off + 9], "little")
            if off + 9 + length > len(data):
                break  # the rest is still being written
            body = data[off + 9 : off + 9 + length]
            off += 9 + length
            try:
                self._record(opcode, body, length, out, topics)
            except Exception:  # a damaged record must not stop the live view
                self.errors += 1
        self.pos += off
        return out

    def _record(
        self, opcode: int, body: bytes, length: int, out: list, topics: set[str] | None
    ) -> None:
        from mcap.data_stream import ReadDataStream
        from mcap.records import Channel, Chunk, Message
        from mcap.stream_reader import breakup_chunk

        if opcode == _OP_CHUNK:
            records = breakup_chunk(Chunk.read(ReadDataStream(io.BytesIO(body))))
        elif opcode == _OP_CHANNEL:
            records = [Channel.read(ReadDataStream(io.BytesIO(body)))]
        elif opcode == _OP_MESSAGE:
            records = [Message.read(ReadDataStream(io.BytesIO(body)), length)]
        else:
            return
        for rec in records:
            if isinstance(rec, Channel):
                self.topics[rec.id] = rec.topic
            elif isinstance(rec, Message):
                topic = self.topics.get(rec.channel_id)
                if topic is not None and (topics is None or topic in topics):
                    out.append((topic, json.loads(rec.data)))


class DaemonStatus:
    """The latest mode, rule and estimates of every daemon, from their flight logs."""

    TOPICS = {"/own_state", "/command", "/estimate"}

    def __init__(self, logs: Mapping[str, Path]):
        self.tails = {node: FlightLogTail(path) for node, path in logs.items()}
        self.status: dict[str, dict] = {node: {"estimates": {}} for node in logs}

    def poll(self) -> dict[str, dict]:
        """Read what the daemons logged since the last poll; returns the status per node."""
        for node, tail in self.tails.items():
            st = self.status[node]
            for topic, msg in tail.poll(self.TOPICS):
                if topic == "/own_state" and msg.get("mode"):
                    st["mode"] = msg["mode"]
                elif topic == "/command":
                    st["rule"] = msg.get("rule")
                elif topic == "/estimate" and "sender_id" in msg:
                    st["estimates"][str(msg["sender_id"])] = {
                        "range_m": msg.get("range_m"),
                        "bearing_rad": msg.get("bearing_rad"),
                    }
        return self.status
