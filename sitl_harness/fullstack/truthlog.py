"""Ground truth of a full-stack run: recorded from zenoh to `truth.mcap`, read back as arrays.

`TruthRecorder` takes every `TruthPose` the vehicles publish (zenoh callbacks may call `on_payload`
from any thread), keeps the latest pose per node for the live view and collision watch, and
writes each pose to MCAP (topic `/truth/<node>`, JSON with a JSON schema, opens in Foxglove),
flushed every second so an interrupted run keeps what it saw. Every record carries the pose as
published plus `rx_t_s`, the recorder's monotonic receive time (the clock the daemons' flight logs
use). `read_truth` gives per-node tracks; `resample` puts them on one time grid for
`ground.metrics`.
"""

from __future__ import annotations

import json
import math
import struct
import threading
import time
from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from mcap.exceptions import McapError
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from numpy.typing import NDArray

from companion.mcaplog import JsonMcapWriter
from sitl_harness.truth import TruthPose, truth_key

_NUM = {"type": "number"}
TRUTH_SCHEMA: dict[str, Any] = {
    "$schema": "https://json-schema.org/draft/2020-12/schema",
    "title": "swarmlink.TruthPose",
    "type": "object",
    "properties": {
        "node": {"type": "string"},
        "t_s": _NUM,
        "rx_t_s": _NUM,
        "north_m": _NUM,
        "east_m": _NUM,
        "height_m": _NUM,
        "yaw_rad": _NUM,
        "vn_mps": _NUM,
        "ve_mps": _NUM,
        "armed": {"type": "boolean"},
    },
    "required": ["node", "t_s", "rx_t_s", "north_m", "east_m", "height_m", "yaw_rad"],
}
_FIELDS = ("t_s", "rx_t_s", "north_m", "east_m", "height_m", "yaw_rad", "vn_mps", "ve_mps")


class TruthRecorder:
    """Thread-safe sink for truth poses: latest pose per node + an MCAP file on disk."""

    def __init__(self, path: Path, flush_interval_s: float = 1.0):
        self.path = Path(path)
        self._log = JsonMcapWriter(self.path, library="swarmlink")
        self._fh = self._log.file  # the open file, which a test closes unfinished (a kill)
        self._lock = threading.Lock()
        self._latest: dict[str, TruthPose] = {}
        self._last_flush: float | None = None
        self.flush_interval_s = flush_interval_s
        self.bad_payloads = 0
        self._closed = False
        self._subscriber: Any = None

    @property
    def count(self) -> int:
        """Poses recorded so far."""
        return self._log.count

    def attach(self, session: Any, swarm: str) -> None:
        """Subscribe to every truth pose of `swarm` on an open zenoh session."""
        self._subscriber = session.declare_subscriber(
            truth_key(swarm), lambda sample: self.on_payload(sample.payload.to_bytes())
        )

    def on_payload(self, payload: bytes, rx_t_s: float | None = None) -> None:
        """Record one published payload (garbage is counted, never raised on a zenoh thread)."""
        rx = time.monotonic() if rx_t_s is None else rx_t_s
        try:
            pose = TruthPose.decode(payload)
        except ValueError:
            with self._lock:
                self.bad_payloads += 1
            return
        self.record(pose, rx)

    def record(self, pose: TruthPose, rx_t_s: float) -> None:
        """Record one decoded pose received at monotonic `rx_t_s`."""
        data = json.dumps({**asdict(pose), "rx_t_s": rx_t_s}, separators=(",", ":")).encode()
        with self._lock:
            if self._closed:
                return
            self._latest[pose.node] = pose
            channel = self._log.channel(f"/truth/{pose.node}", TRUTH_SCHEMA)
            self._log.write(channel, time.time_ns(), data)
            if self._last_flush is None:
                self._last_flush = rx_t_s
            elif rx_t_s - self._last_flush >= self.flush_interval_s:
                self._log.flush()
                self._last_flush = rx_t_s

    def latest(self) -> dict[str, TruthPose]:
        """The newest pose of every node seen so far."""
        with self._lock:
            return dict(self._latest)

    def close(self) -> None:
        """Stop listening, write the MCAP summary and close the file; idempotent."""
        if self._subscriber is not None:
            self._subscriber.undeclare()
            self._subscriber = None
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._log.close()

    def __enter__(self) -> TruthRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class TruthTrack:
    """One node's recorded truth, as arrays in receive order (times in seconds)."""

    node: str
    t_s: NDArray[np.float64]  #: as published by the vehicle
    rx_t_s: NDArray[np.float64]  #: recorder's monotonic receive time
    north_m: NDArray[np.float64]
    east_m: NDArray[np.float64]
    height_m: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]
    vn_mps: NDArray[np.float64]
    ve_mps: NDArray[np.float64]
    armed: NDArray[np.bool_]


def read_truth(path: Path) -> dict[str, TruthTrack]:
    """Read `truth.mcap` back (a file cut short by a kill reads up to its last whole chunk)."""
    rows: dict[str, list[dict[str, Any]]] = {}
    channels: dict[int, Channel] = {}
    with open(path, "rb") as fh:
        try:
            for rec in StreamReader(fh, skip_magic=False).records:
                if isinstance(rec, Channel):
                    channels[rec.id] = rec
                elif isinstance(rec, Message) and rec.channel_id in channels:
                    obj = json.loads(rec.data)
                    rows.setdefault(obj["node"], []).append(obj)
        except (McapError, EOFError, ValueError, struct.error):
            pass  # truncated tail: keep what was read
    tracks = {}
    for node, items in sorted(rows.items(), key=lambda kv: _node_order(kv[0])):
        cols = {f: np.array([float(r.get(f, 0.0)) for r in items]) for f in _FIELDS}
        armed = np.array([bool(r.get("armed", False)) for r in items])
        tracks[node] = TruthTrack(node=node, armed=armed, **cols)
    return tracks


def _node_order(node: str) -> tuple[int, str]:
    return (int(node), node) if node.isdigit() else (math.inf, node)  # type: ignore[return-value]


@dataclass(frozen=True)
class TruthGrid:
    """All nodes' truth on one time grid: what `ground.metrics` takes."""

    nodes: tuple[str, ...]
    t_s: NDArray[np.float64]  #: (T,) recorder monotonic time
    pos_ne_m: NDArray[np.float64]  #: (T, N, 2)
    height_m: NDArray[np.float64]  #: (T, N)
    yaw_rad: NDArray[np.float64]  #: (T, N)
    vel_ne_mps: NDArray[np.float64]  #: (T, N, 2)


def resample(
    tracks: Mapping[str, TruthTrack],
    dt_s: float = 0.05,
    nodes: Sequence[str] | None = None,
    t_start_s: float | None = None,
    t_end_s: float | None = None,
) -> TruthGrid:
    """Interpolate every node onto one grid (recorder time) where all nodes have data."""
    nodes = tuple(nodes if nodes is not None else tracks)
    if not nodes or any(len(tracks[n].rx_t_s) < 2 for n in nodes):
        raise ValueError("need at least two truth samples of every node to resample")
    start = max(float(tracks[n].rx_t_s[0]) for n in nodes)
    end = min(float(tracks[n].rx_t_s[-1]) for n in nodes)
    start = start if t_start_s is None else max(start, t_start_s)
    end = end if t_end_s is None else min(end, t_end_s)
    if end <= start:
        raise ValueError("the nodes' truth tracks do not overlap in time")
    t = np.arange(start, end, dt_s)

    def interp(track: TruthTrack, values: NDArray[np.float64]) -> NDArray[np.float64]:
        order = np.argsort(track.rx_t_s, kind="stable")
        return np.interp(t, track.rx_t_s[order], values[order])

    def interp_angle(track: TruthTrack) -> NDArray[np.float64]:
        c = interp(track, np.cos(track.yaw_rad))
        s = interp(track, np.sin(track.yaw_rad))
        return np.arctan2(s, c)

    pos = np.stack(
        [
            np.stack(
                [interp(tracks[n], tracks[n].north_m), interp(tracks[n], tracks[n].east_m)], -1
            )
            for n in nodes
        ],
        axis=1,
    )
    vel = np.stack(
        [
            np.stack([interp(tracks[n], tracks[n].vn_mps), interp(tracks[n], tracks[n].ve_mps)], -1)
            for n in nodes
        ],
        axis=1,
    )
    height = np.stack([interp(tracks[n], tracks[n].height_m) for n in nodes], axis=1)
    yaw = np.stack([interp_angle(tracks[n]) for n in nodes], axis=1)
    return TruthGrid(nodes, t, pos, height, yaw, vel)
