"""`swarmlink radio record SPEC`: write (distance, RSSI/range, bearing) samples for `calibrate`.

Where the distance comes from:

- `--truth zenoh:<swarm>[?connect=tcp/HOST:PORT]` with `--node <own swarm id>`: true poses on the
  zenoh keys `swarmlink/<swarm>/truth/<node>` (`companion.truth.TruthPose`: what the simulator's
  vehicles publish, or a motion-capture bridge in a lab). Each
  received message is matched to its sender's pose by the swarm id it carries, and distance and
  bearing (transmitter in the receiver's body frame, x forward, y right) are computed from the
  newest poses of both (older than `--max-truth-age-s` is skipped, and counted).
- `--distance-m D [--bearing-deg B]`: a tape-measure walk-around; every message gets D (and B).
  Rows are appended, so one file can collect several runs at different distances.

Only frames that decode as swarm messages are recorded (a stranger's beacon would spoil a fit).
Every row is flushed as it is written: an interrupted recording keeps what it has.
"""

from __future__ import annotations

import argparse
import asyncio
import csv
import math
import sys
import threading
import time
import urllib.parse
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

from companion import protocol
from companion.bringup.args import Key, add_key_arguments, exit_code, key_from_args
from companion.errors import CompanionError
from companion.truth import TruthPose, truth_key
from radio_drivers import open_radio
from radio_drivers.errors import RadioSpecError

COLUMNS = (
    "t_s",
    "source",
    "sender_id",
    "rssi_dbm",
    "range_m",
    "distance_m",
    "bearing_rad",
)


def distance_and_bearing(rx: TruthPose, tx: TruthPose) -> tuple[float, float]:
    """3-D distance and body-frame bearing atan2(y, x) of transmitter `tx` seen from `rx`."""
    dn, de, dz = tx.north_m - rx.north_m, tx.east_m - rx.east_m, tx.height_m - rx.height_m
    c, s = math.cos(rx.yaw_rad), math.sin(rx.yaw_rad)
    x, y = c * dn + s * de, -s * dn + c * de
    return math.sqrt(dn * dn + de * de + dz * dz), math.atan2(y, x)


class ZenohTruth:
    """Newest true pose of every node of a swarm, from zenoh (callbacks on zenoh's threads)."""

    def __init__(self, spec: str, clock: Any) -> None:
        scheme, _, body = spec.partition(":")
        swarm, _, query = body.partition("?")
        if scheme != "zenoh" or not swarm:
            raise RadioSpecError(
                f"truth source {spec!r} should be zenoh:<swarm>[?connect=tcp/HOST:PORT]"
            )
        params = urllib.parse.parse_qs(query)
        self.swarm = swarm
        self.connect = [e for v in params.get("connect", []) for e in v.split(",") if e]
        self._clock = clock
        self._poses: dict[str, tuple[TruthPose, float]] = {}  #: node -> (pose, received at)
        self._lock = threading.Lock()
        self._session: Any = None
        self.bad_messages = 0

    def open(self) -> None:
        import zenoh

        from radio_drivers.zenoh import session_config

        self._session = zenoh.open(session_config("peer", connect=self.connect))
        self._sub = self._session.declare_subscriber(truth_key(self.swarm), self._on_sample)

    def _on_sample(self, sample: Any) -> None:
        try:
            pose = TruthPose.decode(bytes(sample.payload.to_bytes()))
        except ValueError:
            self.bad_messages += 1
            return
        with self._lock:
            self._poses[str(pose.node)] = (pose, self._clock())

    def latest(self, node: str) -> tuple[TruthPose, float] | None:
        """The newest pose of `node` and when this process received it (for staleness)."""
        with self._lock:
            return self._poses.get(node)

    def close(self) -> None:
        if self._session is not None:
            self._session.close()
            self._session = None


@dataclass
class RecordStats:
    """What a recording kept and why it skipped the rest."""

    rows: int = 0
    not_a_message: int = 0
    no_truth: int = 0
    stale_truth: int = 0


def _open_csv(path: Path) -> tuple[TextIO, Any]:
    new = not path.exists() or path.stat().st_size == 0
    handle = path.open("a", newline="")
    writer = csv.writer(handle)
    if new:
        writer.writerow(COLUMNS)
        handle.flush()
    return handle, writer


def _fmt(value: float | None) -> str:
    return "" if value is None else f"{value:.6g}"


async def record(
    spec: str,
    out: Path,
    *,
    key: Key = None,
    truth: ZenohTruth | None = None,
    node: str | None = None,
    distance_m: float | None = None,
    bearing_rad: float | None = None,
    max_truth_age_s: float = 0.5,
    duration_s: float = 0.0,
    count: int = 0,
    progress: TextIO | None = None,
) -> RecordStats:
    """Record frames from `spec` into the CSV `out` until `duration_s` or `count` rows."""
    if (truth is None) == (distance_m is None):
        raise ValueError("give either a truth source (with the own node) or a fixed distance")
    if truth is not None and not node:
        raise ValueError("--truth needs --node: the swarm id of the drone this radio is on")
    if distance_m is not None and not distance_m > 0:
        raise ValueError(f"--distance-m must be > 0, got {distance_m}")
    stats = RecordStats()
    loop = asyncio.get_running_loop()
    deadline = loop.time() + duration_s if duration_s > 0 else math.inf
    next_report = loop.time()
    handle, writer = _open_csv(out)
    try:
        async with open_radio(spec) as radio:
            t0 = radio.clock()
            while count <= 0 or stats.rows < count:
                now = loop.time()
                if now >= deadline:
                    break
                if progress is not None and now >= next_report:
                    progress.write(f"\r{out}: {stats.rows} rows, skipped {_skipped(stats)}   ")
                    progress.flush()
                    next_report = now + 1.0
                try:
                    frame = await radio.recv(timeout_s=min(1.0, deadline - now))
                except TimeoutError:
                    continue
                try:
                    sender = protocol.decode(frame.payload, key).sender_id
                except CompanionError:
                    stats.not_a_message += 1
                    continue
                dist, bearing = distance_m, bearing_rad
                if truth is not None:
                    own, other = truth.latest(str(node)), truth.latest(str(sender))
                    if own is None or other is None:
                        stats.no_truth += 1
                        continue
                    age = frame.rx_time_s - min(own[1], other[1])
                    if age > max_truth_age_s:
                        stats.stale_truth += 1
                        continue
                    dist, bearing = distance_and_bearing(own[0], other[0])
                writer.writerow(
                    (
                        f"{frame.rx_time_s - t0:.4f}",
                        frame.source,
                        sender,
                        _fmt(frame.rssi_dbm),
                        _fmt(frame.range_m),
                        _fmt(dist),
                        _fmt(bearing),
                    )
                )
                handle.flush()
                stats.rows += 1
    finally:
        handle.close()
        if progress is not None:
            progress.write(f"\r{out}: {stats.rows} rows, skipped {_skipped(stats)}\n")
            progress.flush()
    return stats


def _skipped(stats: RecordStats) -> str:
    return (
        f"{stats.not_a_message} not messages, {stats.no_truth} without truth, "
        f"{stats.stale_truth} stale truth"
    )


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of `swarmlink radio record`."""
    parser.add_argument("spec", help="radio spec, e.g. ble:usb:0")
    parser.add_argument("--out", type=Path, required=True, help="CSV to append samples to")
    parser.add_argument("--truth", help="zenoh:<swarm>[?connect=tcp/HOST:PORT] true poses")
    parser.add_argument("--node", help="with --truth: the swarm id of the drone this radio is on")
    parser.add_argument("--distance-m", type=float, help="fixed, measured distance instead")
    parser.add_argument("--bearing-deg", type=float, help="with --distance-m: relative bearing")
    parser.add_argument("--max-truth-age-s", type=float, default=0.5)
    add_key_arguments(parser)
    parser.add_argument("--duration-s", type=float, default=0.0, help="stop after T s (0: never)")
    parser.add_argument("--count", type=int, default=0, help="stop after N rows (0: never)")


def run(args: argparse.Namespace) -> int:
    """Record until stopped; 2 on bad arguments, 1 when the radio or truth source fails."""

    def work() -> int:
        key = key_from_args(args)
        truth = None
        try:
            if args.truth:
                truth = ZenohTruth(args.truth, clock=time.monotonic)
                truth.open()
            bearing = math.radians(args.bearing_deg) if args.bearing_deg is not None else None
            stats = asyncio.run(
                record(
                    args.spec,
                    args.out,
                    key=key,
                    truth=truth,
                    node=args.node,
                    distance_m=args.distance_m,
                    bearing_rad=bearing,
                    max_truth_age_s=args.max_truth_age_s,
                    duration_s=args.duration_s,
                    count=args.count,
                    progress=sys.stderr,
                )
            )
        finally:
            if truth is not None:
                truth.close()
        print(f"recorded {stats.rows} rows to {args.out}; fit them: `swarmlink radio calibrate`")
        return 0

    return exit_code("swarmlink radio record", work)
