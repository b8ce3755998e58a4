"""The daemon's flight log: MCAP with JSON messages and JSON schemas (opens in Foxglove).

Topics: /own_state, /reception, /reject, /estimate (per neighbour: the filter's state, its
variances and the position covariance), /command (with the rule that chose it), /event (link
and radio events, start/stop). Chunks are closed and flushed to the OS at least every
`flush_interval_s`, so a SIGKILL loses at most that much; the in-progress file (no summary yet)
reads back with `read_flightlog`, which stops cleanly at a truncated tail. Times: each record
carries the daemon's monotonic `t_s`; the MCAP log time is wall-clock nanoseconds derived from it
with one offset taken when the log opens.

A flood of bad frames must not fill the disk: `RejectRecorder` writes the first N /reject
records per (reason, why) each second in full and sums the rest in one summary record per
second (`suppressed`); `reject_counts` adds both back up, exactly. The budget is a rate, like
journald's: a flood of R kinds lasting D s writes at most R (N + 1) (D + 1) records
(`RejectRecorder.max_records`), however many frames it holds; a longer flight's log is longer.
"""

from __future__ import annotations

import json
import logging
import math
import os
import struct
import time
from collections import Counter
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mcap.exceptions import InvalidMagic, McapError
from mcap.records import Channel, Message, Schema
from mcap.stream_reader import StreamReader

from companion.jsonsafe import dumps_compact
from companion.mcaplog import JsonMcapWriter

if TYPE_CHECKING:
    from companion.core.brain import NeighbourDiagnostics
    from companion.core.types import OwnState, Reception

__all__ = [
    "TOPICS",
    "FlightLog",
    "FlightLogError",
    "LogRecord",
    "RejectRecorder",
    "command_record",
    "estimate_record",
    "own_state_record",
    "own_state_reject_record",
    "read_flightlog",
    "reception_record",
    "reject_counts",
]

log = logging.getLogger(__name__)

_NUM = {"type": ["number", "null"]}  # JSON has no NaN: a non-finite value is written as null
_NUM_OR_NULL = _NUM
_INT = {"type": "integer"}
_STR = {"type": "string"}


def _schema(title: str, props: dict[str, Any], required: list[str] | None = None) -> dict:
    props = {"t_s": {"type": "number"}, **props}
    return {
        "$schema": "https://json-schema.org/draft/2020-12/schema",
        "title": title,
        "type": "object",
        "properties": props,
        "required": required if required is not None else list(props),
    }


#: topic -> JSON schema of its messages. Every record also carries `t_s` (daemon monotonic s).
TOPICS: dict[str, dict] = {
    "/own_state": _schema(
        "swarmlink.OwnState",
        {
            "vx_body_mps": _NUM,
            "vy_body_mps": _NUM,
            "yaw_rad": _NUM,
            "height_m": _NUM,
            "north_m": _NUM,
            "east_m": _NUM,
            "state_t_s": _NUM,
            "armed": {"type": "boolean"},
            "mode": _STR,
        },
        ["t_s", "vx_body_mps", "vy_body_mps", "yaw_rad", "height_m", "north_m", "east_m"],
    ),
    "/reception": _schema(
        "swarmlink.Reception",
        {
            "sender_id": _INT,
            "seq": _INT,
            "rx_time_s": _NUM,
            "rssi_dbm": _NUM_OR_NULL,
            "range_m": _NUM_OR_NULL,
            "vx_body_mps": _NUM,
            "vy_body_mps": _NUM,
            "yaw_rad": _NUM,
            "height_m": _NUM,
            "flags": _INT,
        },
        ["t_s", "sender_id", "seq", "rx_time_s", "rssi_dbm", "range_m"],
    ),
    "/reject": _schema(
        "swarmlink.Reject",
        {
            "reason": _STR,
            "count": _INT,
            "link_address": _STR,
            "message": _STR,
            "why": _STR,
            "suppressed": _INT,  # a summary: this many more rejects, not written one by one
            "first_t_s": _NUM,
            "last_t_s": _NUM,
        },
        ["t_s", "reason", "count"],
    ),
    "/estimate": _schema(
        "swarmlink.Estimate",
        {
            "sender_id": _INT,
            "x_m": _NUM,
            "y_m": _NUM,
            "range_m": _NUM,
            "bearing_rad": _NUM,
            "cone_alpha_rad": _NUM,
            "vx_rel_mps": _NUM,
            "vy_rel_mps": _NUM,
            "last_rx_s": _NUM,
            "state": {"type": "array", "items": _NUM},  # the filter's 10 states (eq. 4)
            "variance": {"type": "array", "items": _NUM},  # the covariance's diagonal
            "cov_xy": _NUM,  # with variance[0:2]: the relative position's 2 x 2 block (m^2)
        },
        ["t_s", "sender_id", "x_m", "y_m", "state", "variance", "cov_xy"],
    ),
    "/command": _schema(
        "swarmlink.Command",
        {
            "vx_body_mps": _NUM,
            "vy_body_mps": _NUM,
            "vn_mps": _NUM,
            "ve_mps": _NUM,
            "yaw_rad": _NUM,
            "rule": _STR,
            "state_age_s": _NUM,
            "clamped": {"type": "boolean"},
            "trigger": _STR,
            "step_s": _NUM,
            "latency_s": _NUM,
            "n_receptions": _INT,
        },
        ["t_s", "vx_body_mps", "vy_body_mps", "vn_mps", "ve_mps", "yaw_rad", "rule"],
    ),
    "/event": _schema(
        "swarmlink.Event",
        {"kind": _STR, "message": _STR, "detail": {"type": "object"}},
        ["t_s", "kind"],
    ),
}


# -- the records of each topic, built here beside their schemas --------------------------------


def own_state_record(own: OwnState, armed: bool, mode: str) -> dict[str, Any]:
    """A /own_state record: the autopilot's state as the Brain gets it."""
    return {
        "vx_body_mps": own.vx_body_mps, "vy_body_mps": own.vy_body_mps, "yaw_rad": own.yaw_rad,
        "height_m": own.height_m, "north_m": own.north_m, "east_m": own.east_m,
        "state_t_s": own.t_s, "armed": armed, "mode": mode,
    }  # fmt: skip


def own_state_reject_record(own: OwnState, why: str, count: int) -> dict[str, Any]:
    """A /reject record of an own state refused as implausible (`why`, the `count`-th)."""
    return {
        "reason": "own_state", "why": why, "count": count,
        "message": f"own state t={own.t_s} v=({own.vx_body_mps}, {own.vy_body_mps}) "
        f"yaw={own.yaw_rad} h={own.height_m} ne=({own.north_m}, {own.east_m})",
    }  # fmt: skip


def reception_record(r: Reception) -> dict[str, Any]:
    """A /reception record: one admitted neighbour message and what the radio measured."""
    m = r.message
    return {
        "sender_id": m.sender_id, "seq": m.seq, "rx_time_s": r.rx_time_s,
        "rssi_dbm": r.rssi_dbm, "range_m": r.range_m,
        "vx_body_mps": m.vx_body_mps, "vy_body_mps": m.vy_body_mps,
        "yaw_rad": m.yaw_rad, "height_m": m.height_m, "flags": m.flags,
    }  # fmt: skip


def command_record(
    body_mps: tuple[float, float],
    ne_mps: tuple[float, float],
    yaw_rad: float,
    rule: str,
    state_age_s: float,
    clamped: bool,
    trigger: str,
    step_s: float,
    latency_s: float | None = None,
    n_receptions: int = 0,
) -> dict[str, Any]:
    """A /command record: the setpoint sent (body and north-east), the rule that chose it,
    what triggered the step and how long it took (`latency_s` from the oldest reception)."""
    record = {
        "vx_body_mps": body_mps[0], "vy_body_mps": body_mps[1], "vn_mps": ne_mps[0],
        "ve_mps": ne_mps[1], "yaw_rad": yaw_rad, "rule": rule, "state_age_s": state_age_s,
        "clamped": clamped, "trigger": trigger, "step_s": step_s,
    }  # fmt: skip
    if n_receptions:
        record["latency_s"] = latency_s
        record["n_receptions"] = n_receptions
    return record


def estimate_record(n: NeighbourDiagnostics) -> dict[str, Any]:
    """One neighbour's estimate as a /estimate record (own body frame, at the step time)."""
    return {
        "sender_id": n.sender_id,
        "x_m": n.rel_pos_body_m[0],
        "y_m": n.rel_pos_body_m[1],
        "range_m": n.range_m,
        "bearing_rad": n.bearing_rad,
        "cone_alpha_rad": n.cone_alpha_rad,
        "vx_rel_mps": n.rel_vel_body_mps[0],
        "vy_rel_mps": n.rel_vel_body_mps[1],
        "last_rx_s": n.last_rx_s,
        **_filter_fields(n.x, n.P),
    }


def _filter_fields(x: Any, P: Any) -> dict[str, Any]:
    """The filter's state, its variances and the position block's covariance, in micro-units.

    Not the whole 10 x 10 covariance: 21 numbers instead of 110 make the record much cheaper
    to encode (float to JSON text is most of a record's cost), and the diagonal plus
    `cov_xy` is what an evaluation reads (each state's 1-sigma, the position error ellipse).
    Rounded to 1e-6: plenty for a log, and shorter text.
    """
    import numpy as np  # the daemon has it loaded; readers of a log need it not

    v = np.round(np.concatenate((x, P.diagonal(), P[0, 1:2])), 6).tolist()
    return {"state": v[:10], "variance": v[10:20], "cov_xy": v[20]}


class FlightLogError(RuntimeError):
    """The flight log cannot be opened, written or read."""


@dataclass(frozen=True, slots=True)
class LogRecord:
    """One message read back from a flight log."""

    topic: str
    log_time_ns: int
    data: dict[str, Any]


class FlightLog:
    """An MCAP writer for one daemon run. Use as a context manager or call `close()`.

    A disk that fails while flying (full, unplugged) must not stop the drone: the first OSError
    is logged, kept in `failed`, and from then on records are counted in `dropped`, not written.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        flush_interval_s: float = 1.0,
        metadata: Mapping[str, str] | None = None,
        clock_t_s: float | None = None,
    ) -> None:
        """Create (truncate) `path`; `clock_t_s` is the caller's monotonic now, for log times."""
        self.path = Path(path)
        self.flush_interval_s = float(flush_interval_s)
        try:
            self._log = JsonMcapWriter(self.path, library="swarmlink", metadata=metadata)
        except OSError as exc:
            raise FlightLogError(f"cannot create flight log {self.path}: {exc.strerror}") from exc
        mono = time.monotonic() if clock_t_s is None else clock_t_s
        self._offset_ns = time.time_ns() - int(mono * 1e9)
        self._last_flush_t_s = mono
        self.counts: dict[str, int] = dict.fromkeys(TOPICS, 0)
        self.failed: OSError | None = None
        self.dropped = 0
        self._closed = False
        self.flush(mono)
        if self.failed is not None:  # at start-up a disk that cannot take the log is an error
            self.close()
            raise FlightLogError(f"cannot write flight log {self.path}: {self.failed}")

    def _channel(self, topic: str) -> int:
        if topic not in TOPICS:
            raise FlightLogError(f"unknown flight-log topic {topic!r}; known: {list(TOPICS)}")
        return self._log.channel(topic, TOPICS[topic])

    def write(self, topic: str, t_s: float, record: Mapping[str, Any]) -> None:
        """Append one message on `topic` at daemon time `t_s`; flushes when the interval is up."""
        if self._closed:
            raise FlightLogError(f"flight log {self.path} is closed")
        if self.failed is not None:
            self.dropped += 1
            return
        channel_id = self._channel(topic)
        body = {"t_s": t_s, **record}
        data = dumps_compact(body).encode()  # numpy through .tolist(), a NaN as null
        try:
            self._log.write(channel_id, self._offset_ns + int(t_s * 1e9), data)
        except OSError as exc:
            self._fail(exc)
            return
        self.counts[topic] += 1
        if t_s - self._last_flush_t_s >= self.flush_interval_s:
            self.flush(t_s)

    def event(self, t_s: float, kind: str, message: str = "", **detail: Any) -> None:
        """Log a link/radio/lifecycle event (`kind` like "link_lost", "radio_error")."""
        self.write("/event", t_s, {"kind": kind, "message": message, "detail": detail})

    def flush(self, t_s: float | None = None) -> None:
        """Close the current chunk and hand everything to the OS (survives a SIGKILL)."""
        if self._closed or self.failed is not None:
            return
        self._last_flush_t_s = time.monotonic() if t_s is None else t_s
        try:
            self._log.flush()
        except OSError as exc:
            self._fail(exc)

    def _fail(self, exc: OSError) -> None:
        self.failed = exc
        self.dropped += 1
        log.error("flight log %s cannot be written (%s): recording stops, flying goes on",
                  self.path, exc)  # fmt: skip

    def close(self) -> None:
        """Write the summary (index, statistics) and close the file; idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            if self.failed is None:
                self._log.close()
            else:
                self._log.abort()
        except OSError as exc:  # the summary, or buffered bytes, that cannot reach the disk
            if self.failed is None:
                self._fail(exc)

    def __enter__(self) -> FlightLog:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()


@dataclass(slots=True)
class _RejectWindow:
    """One (reason, why)'s current second: how many were written in full, how many summed."""

    start_s: float
    full: int = 0
    suppressed: int = 0
    first_t_s: float = 0.0
    last_t_s: float = 0.0
    count: int = 0
    link_address: str = ""
    flushed: bool = False  #: `flush` wrote its summary (later ones wait for its replacement)


class RejectRecorder:
    """Rate-limits /reject records so that a flood cannot fill the disk, and loses no count.

    Per (reason, why), the first `per_s` rejects of each `window_s` are written in full; the
    rest of that window are counted and written as one summary record (`suppressed` = how
    many, `count` = the caller's running count at the last of them) when the window is over:
    at the next reject of that kind, at `flush(t_s)` or at `close(t_s)`. Call `admit()` for
    each reject; write the full record yourself when it says True.

    A rate, not a count, on purpose: a flood late in a flight is recorded as fully as one at
    its start, and disk use grows with the flood's duration, not its frame count
    (`max_records`).
    """

    def __init__(self, flightlog: FlightLog, per_s: int = 20, window_s: float = 1.0) -> None:
        if per_s < 1 or not window_s > 0:
            raise ValueError(f"per_s must be >= 1 and window_s > 0, got {per_s}, {window_s}")
        self.flightlog = flightlog
        self.per_s = int(per_s)
        self.window_s = float(window_s)
        self._windows: dict[tuple[str, str], _RejectWindow] = {}
        self.written = 0  #: rejects written in full
        self.suppressed = 0  #: rejects only counted in a summary (written or pending)
        self.summaries = 0  #: summary records written

    def admit(self, t_s: float, reason: str, why: str, count: int, link_address: str = "") -> bool:
        """True: write this reject in full now; False: it is summed into the next summary."""
        key = (reason, why)
        window = self._windows.get(key)
        if window is None or t_s - window.start_s >= self.window_s:
            if window is not None:
                self._summarise(key, window, t_s)
            window = self._windows[key] = _RejectWindow(t_s)
        if window.full < self.per_s:
            window.full += 1
            self.written += 1
            return True
        if not window.suppressed:
            window.first_t_s = t_s
        window.suppressed += 1
        window.last_t_s, window.count, window.link_address = t_s, count, link_address
        self.suppressed += 1
        return False

    def max_records(self, span_s: float) -> int:
        """The most /reject records one (reason, why) writes if its rejects span `span_s` s.

        Each window starts at the first reject at least `window_s` after the previous window
        started, so at most floor(span_s / window_s) + 1 windows open, each writing `per_s`
        records in full, one summary, and one more summary only for rejects that reached it
        after `flush` had summarised it.
        """
        if span_s < 0:
            raise ValueError(f"span_s must be >= 0, got {span_s}")
        return (math.floor(span_s / self.window_s) + 1) * (self.per_s + 2)

    def flush(self, t_s: float) -> None:
        """Write the summaries of every window that is over by `t_s` (call about once a second).

        The window stays (summarised once): a reject stamped inside it that is handled only
        now (a frame queued while the caller's clock moved on) is still counted in that
        window, not in a new one, and summed when the window is replaced or at `close`.
        """
        for key, window in self._windows.items():
            if not window.flushed and t_s - window.start_s >= self.window_s:
                self._summarise(key, window, t_s)
                window.flushed = True

    def close(self, t_s: float) -> None:
        """Write every pending summary (before the flight log closes)."""
        for key, window in self._windows.items():
            self._summarise(key, window, t_s)
        self._windows.clear()

    def _summarise(self, key: tuple[str, str], window: _RejectWindow, t_s: float) -> None:
        if not window.suppressed:
            return
        reason, why = key
        n = window.suppressed
        self.flightlog.write("/reject", max(t_s, window.last_t_s), {
            "reason": reason, "why": why, "count": window.count, "suppressed": n,
            "first_t_s": window.first_t_s, "last_t_s": window.last_t_s,
            "link_address": window.link_address,
            "message": f"{n} more {reason}/{why} rejects in {window.last_t_s - window.start_s:.3f}"
            f" s after the first {self.per_s} (summed, not written one by one)",
        })  # fmt: skip
        self.summaries += 1
        window.suppressed = 0


def read_flightlog(path: str | Path, topics: set[str] | None = None) -> Iterator[LogRecord]:
    """Yield the records of a flight log in file order; a truncated tail (SIGKILL) ends it."""
    channels: dict[int, Channel] = {}
    schemas: dict[int, Schema] = {}
    try:
        stream = open(path, "rb")  # noqa: SIM115 - closed below
    except OSError as exc:
        raise FlightLogError(f"cannot open flight log {path}: {exc.strerror}") from exc
    with stream:
        reader = StreamReader(stream, skip_magic=False)
        try:
            for rec in reader.records:
                if isinstance(rec, Schema):
                    schemas[rec.id] = rec
                elif isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message):
                    channel = channels.get(rec.channel_id)
                    if channel is None:
                        raise FlightLogError(f"{path}: message on unknown channel")
                    if topics is None or channel.topic in topics:
                        yield LogRecord(channel.topic, rec.log_time, json.loads(rec.data))
        except InvalidMagic as exc:
            if os.path.getsize(path) >= 8:
                raise FlightLogError(f"{path} is not an MCAP file") from exc
            return  # killed before the header was written: an empty log
        except (McapError, struct.error):
            # A file cut by a kill ends mid-record: everything before it was yielded.
            return


def reject_counts(
    records: str | Path | Iterator[LogRecord], key: str | tuple[str, ...] = ("reason", "why")
) -> Counter[Any]:
    """How many rejects a flight log holds per `key` field(s): summaries count `suppressed`."""
    if isinstance(records, str | Path):
        records = read_flightlog(records, {"/reject"})
    counts: Counter[Any] = Counter()
    for rec in records:
        if rec.topic != "/reject":
            continue
        d = rec.data
        k = d.get(key) if isinstance(key, str) else tuple(d.get(f) for f in key)
        counts[k] += d.get("suppressed", 1)
    return counts
