"""`swarmlink radio scan SPEC`: a live table of the neighbours a radio hears, for radio bring-up.

One row per link-level source: the swarm id its messages carry, RSSI and/or range (last, mean,
SD over the last `window` frames), the message rate over the last `rate_window_s`, and how many
of its frames failed to decode or to authenticate, and why (the reasons of
companion.protocol.REJECT_REASONS, e.g. `bad_tag 12, untagged 3`). Decoding happens here, in a
tool, never in a driver. `--key-file` takes a swarm key file (both keys of a changeover verify,
see companion/keys.py).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import math
import statistics
import sys
from dataclasses import dataclass, field
from typing import Any

from companion import protocol
from companion.bringup.args import add_key_arguments, exit_code, key_from_args
from companion.errors import CompanionError, MessageAuthError, MessageDecodeError
from radio_drivers import open_radio
from radio_drivers.base import Frame

WINDOW_FRAMES = 100
RATE_WINDOW_S = 5.0


@dataclass
class NeighbourStats:
    """What one source has shown so far (values over a sliding window)."""

    source: str
    sender_id: int | None = None
    frames: int = 0
    decode_failures: int = 0
    auth_failures: int = 0
    reasons: collections.Counter[str] = field(default_factory=collections.Counter)
    rssi_dbm: collections.deque[float] = field(default_factory=lambda: collections.deque())
    range_m: collections.deque[float] = field(default_factory=lambda: collections.deque())
    times_s: collections.deque[float] = field(default_factory=collections.deque)

    def rate_hz(self, now_s: float, window_s: float = RATE_WINDOW_S) -> float:
        """Frames per second over the last `window_s` (over the time seen, if shorter)."""
        recent = [t for t in self.times_s if now_s - t <= window_s]
        if len(recent) < 2:
            return 0.0
        span = max(now_s - recent[0], recent[-1] - recent[0])
        return (len(recent) - 1) / span if span > 0 else 0.0


def _summary(values: collections.deque[float]) -> tuple[float, float, float] | None:
    if not values:
        return None
    sd = statistics.stdev(values) if len(values) > 1 else 0.0
    return values[-1], statistics.fmean(values), sd


class NeighbourTable:
    """Accumulates frames per source and renders the table; pure (the caller supplies time)."""

    def __init__(self, window: int = WINDOW_FRAMES, rate_window_s: float = RATE_WINDOW_S) -> None:
        self.window = window
        self.rate_window_s = rate_window_s
        self.rows: dict[str, NeighbourStats] = {}

    def add(
        self,
        frame: Frame,
        sender_id: int | None = None,
        failure: str | None = None,
        reason: str | None = None,
    ) -> NeighbourStats:
        """Count one frame: `failure` is None, "decode" or "auth"; `reason` the exact why."""
        row = self.rows.get(frame.source)
        if row is None:
            row = self.rows[frame.source] = NeighbourStats(
                frame.source,
                rssi_dbm=collections.deque(maxlen=self.window),
                range_m=collections.deque(maxlen=self.window),
            )
        row.frames += 1
        row.times_s.append(frame.rx_time_s)
        while row.times_s and frame.rx_time_s - row.times_s[0] > self.rate_window_s:
            row.times_s.popleft()
        if frame.rssi_dbm is not None:
            row.rssi_dbm.append(frame.rssi_dbm)
        if frame.range_m is not None:
            row.range_m.append(frame.range_m)
        if failure is not None:
            row.reasons[reason or failure] += 1
        if failure == "auth":
            row.auth_failures += 1
        elif failure is not None:
            row.decode_failures += 1
        elif sender_id is not None:
            row.sender_id = sender_id
        return row

    def render(self, now_s: float) -> str:
        """The table as text, one line per source, sorted by source."""
        head = (
            f"{'source':<20} {'id':>5} {'frames':>7} {'rate Hz':>8}  "
            f"{'RSSI last/mean/SD dBm':>23}  {'range last/mean/SD m':>21}  "
            f"{'bad':>4} {'auth':>4}  why"
        )
        lines = [head, "-" * len(head)]
        for source in sorted(self.rows):
            r = self.rows[source]
            rssi = _summary(r.rssi_dbm)
            rng = _summary(r.range_m)
            rssi_s = "-" if rssi is None else f"{rssi[0]:7.1f} {rssi[1]:7.1f} {rssi[2]:5.1f}"
            rng_s = "-" if rng is None else f"{rng[0]:6.2f} {rng[1]:6.2f} {rng[2]:5.2f}"
            ident = "?" if r.sender_id is None else str(r.sender_id)
            rate = r.rate_hz(now_s, self.rate_window_s)
            lines.append(
                f"{source:<20} {ident:>5} {r.frames:>7} {rate:>8.2f}"
                f"  {rssi_s:>23}  {rng_s:>21}  {r.decode_failures:>4} {r.auth_failures:>4}"
                f"  {_reasons(r.reasons)}"
            )
        if not self.rows:
            lines.append("(nothing heard yet)")
        return "\n".join(lines)


def _reasons(reasons: collections.Counter[str]) -> str:
    return ", ".join(f"{why} {n}" for why, n in reasons.most_common(3)) or "-"


def classify_why(
    payload: bytes, key: bytes | list[bytes] | None
) -> tuple[int | None, str | None, str | None]:
    """As `classify`, plus the failure's exact reason (companion.protocol.REJECT_REASONS)."""
    try:
        return protocol.decode(payload, key).sender_id, None, None
    except MessageAuthError as exc:
        return None, "auth", exc.reason
    except MessageDecodeError as exc:
        return None, "decode", exc.reason
    except CompanionError:
        return None, "decode", "malformed"


def classify(payload: bytes, key: bytes | None) -> tuple[int | None, str | None]:
    """(sender id, None) for a good swarm message, (None, "auth" or "decode") otherwise."""
    try:
        return protocol.decode(payload, key).sender_id, None
    except MessageAuthError:
        return None, "auth"
    except CompanionError:
        return None, "decode"


async def scan(
    spec: str,
    key: bytes | list[bytes] | None = None,
    *,
    duration_s: float = 0.0,
    count: int = 0,
    refresh_s: float = 1.0,
    out: Any = None,
    live: bool | None = None,
) -> NeighbourTable:
    """Listen on `spec`, redraw the table every `refresh_s`, return it at the end."""
    out = out or sys.stdout
    live = out.isatty() if live is None else live
    table = NeighbourTable()
    loop = asyncio.get_running_loop()
    deadline = loop.time() + duration_s if duration_s > 0 else math.inf
    async with open_radio(spec) as radio:
        caps = radio.capabilities
        print(
            f"scanning {spec} (rssi: {caps.measures_rssi}, range: {caps.measures_range}); "
            "Ctrl-C to stop",
            file=out,
            flush=True,
        )
        next_draw = loop.time() + refresh_s
        seen = 0
        while count <= 0 or seen < count:
            now = loop.time()
            if now >= deadline:
                break
            if now >= next_draw:
                _draw(table, radio.clock(), out, live)
                next_draw = now + refresh_s
            try:
                frame = await radio.recv(timeout_s=max(0.01, min(next_draw, deadline) - now))
            except TimeoutError:
                continue
            seen += 1
            sender_id, failure, why = classify_why(frame.payload, key)
            table.add(frame, sender_id, failure, why)
        _draw(table, radio.clock(), out, live)
        extra = ", ".join(f"{k} {v}" for k, v in sorted(radio.stats.extra.items()))
        print(f"{seen} frames, dropped {radio.stats.dropped}; {extra}", file=out, flush=True)
    return table


def _draw(table: NeighbourTable, now_s: float, out: Any, live: bool) -> None:
    text = table.render(now_s)
    if live:
        out.write("\x1b[H\x1b[2J" + text + "\n")
    else:
        out.write(text + "\n\n")
    out.flush()


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of `swarmlink radio scan`."""
    parser.add_argument("spec", help="radio spec, e.g. ble:usb:0 or uwb-linktrack:/dev/ttyUSB0")
    add_key_arguments(parser)
    parser.add_argument("--duration-s", type=float, default=0.0, help="stop after T s (0: never)")
    parser.add_argument("--count", type=int, default=0, help="stop after N frames (0: never)")
    parser.add_argument("--refresh-s", type=float, default=1.0, help="redraw period")


def run(args: argparse.Namespace) -> int:
    """Scan until stopped; 2 on a bad spec or key, 1 when the radio fails."""

    def work() -> int:
        key = key_from_args(args)
        coro = scan(
            args.spec, key, duration_s=args.duration_s, count=args.count, refresh_s=args.refresh_s
        )
        asyncio.run(coro)
        return 0

    return exit_code("swarmlink radio scan", work)
