"""Soak benchmark: one daemon hearing 50 neighbours at 10 Hz for minutes; prints one JSON object.

Real parts, as in benchmarks/daemon_latency.py (whose machinery this imports): `swarmlink
vehicle` and `swarmlink fly` (keyed, flying the room task) as processes; this script hosts the
zenoh router and plays the air node, publishing the neighbours' signed messages with RSSI to
the daemon's rx key. After a warm-up (filters created, log running; `--warmup-s`, by default
5% of the window, 5-30 s) it measures for `--minutes`:

- `rss_start_mb`, `rss_end_mb`, `rss_max_mb`: the daemon's resident memory (VmRSS) at the start
  and end of the window and its peak; `rss_samples_mb` ten samples in between (memory flat);
- `latency_p99_ms` (and p50): reception -> setpoint by the daemon's own clock (each /reception's
  driver receive time to the first /command sent after it), over the whole window;
  `latency_p99_first_ms` / `latency_p99_last_ms` the same over its first and last fifth: a
  queue that grows shows as a latency that grows;
- `sent`, `received`: messages published and messages the daemon logged as received in the
  window (frames a full receive queue drops are missing from `received`);
- `loadavg_1min` at the start and end of the window (the machine's load: stalls it causes show
  in the p99 of the whole window).

Progress goes to stderr. Usage:
`.venv/bin/python benchmarks/daemon_soak.py [--minutes 10] [--neighbours 50] [--rate-hz 10]`.
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from daemon_latency import Neighbours, flying_daemon, latencies_ms  # noqa: E402

from companion.flightlog import read_flightlog  # noqa: E402
from sitl_harness.fullstack.processes import sigterm_as_interrupt  # noqa: E402

N_RSS_SAMPLES = 10


def progress(text: str) -> None:
    print(f"[daemon_soak] {text}", file=sys.stderr, flush=True)


def rss_mb(pid: int) -> float:
    """Resident memory of a process in MiB (VmRSS from /proc/<pid>/status)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    raise RuntimeError(f"no VmRSS for pid {pid}")


def p(values: np.ndarray, q: float) -> float | None:
    return round(float(np.percentile(values, q)), 3) if values.size else None


def soak(args: argparse.Namespace) -> dict:
    """Start vehicle and daemon, warm up, measure for `args.minutes`, stop, read the log."""
    window_s = 60.0 * args.minutes
    neighbours = None
    with flying_daemon("daemon_soak_", ekf={"max_neighbours": max(16, args.neighbours + 4)}) as rig:
        daemon = rig.daemon
        try:
            neighbours = Neighbours(
                rig.router, rig.key, args.neighbours, args.seed, rate_hz=args.rate_hz
            )
            neighbours.start()
            progress(
                f"{args.neighbours} neighbours at {args.rate_hz:g} Hz; warm-up {args.warmup_s:g} s"
            )
            time.sleep(args.warmup_s)
            sent0 = neighbours.sent
            t_start = time.monotonic()
            load_start = os.getloadavg()[0]
            rss = [rss_mb(daemon.pid)]
            samples: list[float] = []
            every_s = window_s / N_RSS_SAMPLES
            for i in range(1, N_RSS_SAMPLES + 1):
                time.sleep(max(0.0, t_start + i * every_s - time.monotonic()))
                if daemon.poll() is not None:
                    raise RuntimeError(f"the daemon exited with {daemon.returncode} mid-soak")
                rss.append(rss_mb(daemon.pid))
                samples.append(round(rss[-1], 2))
                progress(
                    f"{(time.monotonic() - t_start) / 60.0:5.2f}/{args.minutes:g} min, daemon "
                    f"RSS {rss[-1]:.1f} MB, {neighbours.sent - sent0} messages sent"
                )
            t_end = time.monotonic()
            load_end = os.getloadavg()[0]
            sent = neighbours.sent - sent0
            neighbours.stop()
            daemon.send_signal(signal.SIGTERM)
            code = daemon.wait(timeout=60.0)
            progress("reading the flight log")
            sent_s, rx_s = [], []
            for rec in read_flightlog(rig.log_path, {"/command", "/reception"}):
                t = rec.data["t_s"]  # same host: the daemon's monotonic clock is ours
                if t_start <= t <= t_end:
                    if rec.topic == "/command":
                        sent_s.append(t)
                    else:
                        rx_s.append(rec.data["rx_time_s"])
        finally:
            if neighbours is not None:
                neighbours.stop()
    if not sent_s or not rx_s:
        raise RuntimeError("no receptions or setpoints in the window: nothing to measure")
    rx = np.asarray(rx_s)
    lat = latencies_ms(sent_s, rx_s)
    fifth = window_s / 5.0
    first = latencies_ms(sent_s, rx[rx < t_start + fifth].tolist())
    last = latencies_ms(sent_s, rx[rx >= t_end - fifth].tolist())
    return {
        "minutes": args.minutes,
        "rss_start_mb": round(rss[0], 2),
        "rss_end_mb": round(rss[-1], 2),
        "rss_max_mb": round(max(rss), 2),
        "rss_samples_mb": samples,
        "latency_p50_ms": p(lat, 50),
        "latency_p99_ms": p(lat, 99),
        "latency_p99_first_ms": p(first, 99),
        "latency_p99_last_ms": p(last, 99),
        "neighbours": args.neighbours,
        "rate_hz": args.rate_hz,
        "sent": sent,
        "received": int(rx.size),
        "setpoints": len(sent_s),
        "daemon_exit_code": code,
        "loadavg_1min": [round(load_start, 2), round(load_end, 2)],  # a shared machine's load
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--minutes", type=float, default=10.0, help="measurement window")
    parser.add_argument("--neighbours", type=int, default=50)
    parser.add_argument("--rate-hz", type=float, default=10.0, help="messages per neighbour")
    parser.add_argument(
        "--warmup-s", type=float, default=None, help="default: 5%% of the window, 5-30 s"
    )
    parser.add_argument("--seed", type=int, default=9)
    args = parser.parse_args(argv)
    if not (args.minutes > 0 and 1 <= args.neighbours <= 200 and args.rate_hz > 0):
        parser.error("--minutes and --rate-hz must be > 0, --neighbours 1..200")
    if args.warmup_s is None:  # filters created, allocator and log settled before the window
        args.warmup_s = min(30.0, max(5.0, 0.05 * 60.0 * args.minutes))
    print(json.dumps(soak(args)))
    return 0


if __name__ == "__main__":
    with sigterm_as_interrupt():  # SIGTERM (e.g. `timeout`) stops the children in order
        sys.exit(main())
