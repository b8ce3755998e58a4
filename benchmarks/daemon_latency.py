"""Benchmark of the companion daemon with N neighbours; prints one JSON object on stdout.

- `latency_p50_ms`, `latency_p99_ms`: reception -> setpoint, by the daemon's own clock: from the
  moment the radio driver received a frame (`Frame.rx_time_s` of each /reception) to the moment
  the first setpoint after it, the one computed with it, was handed to the MAVLink link (the t_s
  of that /command). The daemon decodes, authenticates (HMAC key), replay-checks, steps the Brain
  and sends in that time (it logs after sending); with `rates.step_on_reception = false` it also
  waits for the next control tick.
- `step_p50_ms`, `step_p99_ms`: the Brain step + send alone (`step_s` of each /command).
- `cpu_percent_one_core`: the daemon process's CPU (user + system, /proc) while N neighbours
  talk at 5 Hz each; `cpu_percent_baseline` the same daemon flying with no neighbour, measured
  first in the same run, and `cpu_ratio_vs_baseline` their ratio.
- `rss_mb`: the daemon's resident memory (VmRSS) at the end of the window; `startup_s`: from
  starting `swarmlink fly` to its first setpoint (it connects, warms the core up, takes off);
  `backend`: the core's path in the daemon (`--numpy` sets SWARMLINK_NO_NUMBA=1 for it;
  `--cold-cache` gives it an empty NUMBA_CACHE_DIR, so it compiles every kernel first).
- `load_average`: the machine's 1-minute load average at the start and end of each run (other
  work on the machine stretches the latencies; CPU time is the daemon's own, not wall time).

The top level is the default mode (`rates.step_on_reception`, event-driven: each reception
steps the Brain and sends its setpoint at once); `other_mode` is the same run with the other
setting (fused at the next control tick).

Real parts: `swarmlink vehicle` (ArduPilot flavour, UDP) and `swarmlink fly` run as processes;
this script hosts the zenoh router and plays the air node for the daemon's radio, publishing N
neighbours' signed messages with RSSI to the daemon's rx key. Progress goes to stderr.
With `--neighbours 0` nobody talks: the latencies are null and the CPU is the daemon's own.
Usage: `.venv/bin/python benchmarks/daemon_latency.py [--neighbours 10] [--seconds 20] [--quick]`.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import secrets
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import zenoh

from companion import protocol
from companion.config import drone_config, write_config
from companion.core.types import NeighbourMessage
from companion.flightlog import read_flightlog
from radio_drivers.zenoh import RxMeta, rx_key, session_config
from sitl_harness.fullstack.processes import ChildSpec, Supervisor, sigterm_as_interrupt

REPO = Path(__file__).resolve().parents[1]
SWARM = "bench"
NODE = 1


def progress(text: str) -> None:
    print(f"[daemon_latency] {text}", file=sys.stderr, flush=True)


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (from /proc/<pid>/stat)."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    ticks = os.sysconf("SC_CLK_TCK")
    return (int(fields[11]) + int(fields[12])) / ticks


def load_average() -> float:
    """The 1-minute load average (how busy the machine was)."""
    return round(os.getloadavg()[0], 2)


def cpu_percent(pid: int, seconds: float) -> float:
    c0, t0 = cpu_seconds(pid), time.monotonic()
    time.sleep(seconds)
    return 100.0 * (cpu_seconds(pid) - c0) / (time.monotonic() - t0)


class Neighbours:
    """N fake neighbours on a ring around the drone, each sending at `rate_hz` (a thread)."""

    def __init__(
        self, session: zenoh.Session, key: bytes, n: int, seed: int, rate_hz: float = 5.0
    ) -> None:
        self.pub = session.declare_publisher(rx_key(SWARM, str(NODE)))
        self.rate_hz = rate_hz
        self.codec = protocol.SwarmCodec(key)
        self.n = n
        self.rng = np.random.default_rng(seed)
        self.sent = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(5.0)

    def _run(self) -> None:
        if self.n == 0:  # nobody talks: the daemon's own load alone
            return
        period = 1.0 / (self.rate_hz * max(self.n, 1))  # staggered: one after the other
        seq = {j: protocol.sequence_start(time.time()) for j in range(self.n)}
        next_t = time.monotonic()
        j = 0
        while not self._stop.is_set():
            next_t += period
            time.sleep(max(0.0, next_t - time.monotonic()))
            sender = 10 + j
            distance_m = 2.0 + 0.2 * j
            rssi = -63.0 - 20.0 * math.log10(distance_m) + self.rng.normal(0.0, 5.0)
            msg = NeighbourMessage(
                sender_id=sender, seq=seq[j], vx_body_mps=0.3, vy_body_mps=0.1 * (j % 3 - 1),
                yaw_rad=0.3 * j, height_m=1.0, flags=0,
            )  # fmt: skip
            seq[j] += 1
            meta = RxMeta(str(sender), float(rssi), None)
            self.pub.put(self.codec.encode(msg), attachment=meta.encode())
            self.sent += 1
            j = (j + 1) % self.n


@dataclass
class Rig:
    """A flying daemon beside a built-in vehicle, on a router this script hosts."""

    tmp: Path
    router: zenoh.Session
    key: bytes
    daemon: subprocess.Popen
    log_path: Path


def rss_mb(pid: int) -> float:
    """Resident memory of a process (VmRSS from /proc/<pid>/status), MB."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return round(int(line.split()[1]) / 1024.0, 1)
    return math.nan


#: environment for the daemon (set by main from --numpy / --cold-cache)
DAEMON_ENV: dict[str, str] = {}
#: where the daemon writes a cProfile of its whole run (--cprofile), if anywhere
DAEMON_PROFILE: list[str] = []
#: when the last `swarmlink fly` was started (monotonic s)
DAEMON_STARTED_S = [math.nan]


@contextlib.contextmanager
def flying_daemon(prefix: str, **config_sections: dict) -> Iterator[Rig]:
    """Start router, vehicle and `swarmlink fly` (sections override the generated config);
    yield once the daemon has taken off; stop what is left and close the router afterwards.

    The children run under `swarmlink sim`'s Supervisor (own process group, PR_SET_PDEATHSIG,
    logs in the temporary directory): whatever kills this script, nothing it started outlives it.
    """
    env = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}
    with tempfile.TemporaryDirectory(prefix=prefix) as tmp_text:
        tmp = Path(tmp_text)
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        router = zenoh.open(session_config("router", listen=[endpoint]))
        try:
            with Supervisor(tmp / "logs") as sup:
                key = secrets.token_bytes(32)
                key_path = tmp / "swarm.key"
                key_path.write_text(key.hex())
                key_path.chmod(0o600)
                port = free_port(socket.SOCK_DGRAM)
                vehicle = sup.start(ChildSpec(
                    "vehicle",
                    [sys.executable, "-m", "swarmlink", "vehicle", "--flavour", "ardupilot",
                     "--mavlink", f"udpin:127.0.0.1:{port}", "--id", str(NODE), "--home", "2,2"],
                    env=env,
                ))  # fmt: skip
                sup.wait_for_log(vehicle, "listening", 30.0)
                log_path = tmp / "daemon.mcap"
                cfg = drone_config(
                    NODE,
                    swarm=SWARM,
                    key_file=str(key_path),
                    autopilot={
                        "connection": f"udpout:127.0.0.1:{port}",
                        "connect_timeout_s": 30.0,
                    },
                    radio={"spec": f"zenoh:{{swarm}}/{{node}}?connect={endpoint}"},
                    flight={"arm_and_takeoff": True, "takeoff_height_m": 1.0},
                    log={"path": str(log_path)},
                    **config_sections,
                )
                config_path = write_config(cfg, tmp / "drone.toml")
                daemon_env = {**env, **DAEMON_ENV}
                if daemon_env.get("NUMBA_CACHE_DIR") == "cold":
                    daemon_env["NUMBA_CACHE_DIR"] = str(tmp / "numba-cache")
                DAEMON_STARTED_S[0] = time.monotonic()
                profile = ["-m", "cProfile", "-o", DAEMON_PROFILE[0]] if DAEMON_PROFILE else []
                daemon = sup.start(ChildSpec(
                    "daemon",
                    [sys.executable, *profile, "-m", "swarmlink", "fly", "--config",
                     str(config_path)],
                    env=daemon_env,
                    stage=1,
                    stop_signal=signal.SIGTERM,
                ))  # fmt: skip
                progress("waiting for the daemon to take off")
                sup.wait_for_log(daemon, "started: node 1 flying", 60.0)
                yield Rig(tmp, router, key, daemon.popen, log_path)
        finally:
            router.close()


def latencies_ms(sent_s: list[float], rx_s: list[float]) -> np.ndarray:
    """Each reception's latency to the first setpoint sent at or after it (which used it), ms."""
    sent, rx = np.sort(np.asarray(sent_s)), np.asarray(rx_s)
    k = np.searchsorted(sent, rx, side="left")
    used = k < sent.size
    return 1000.0 * (sent[k[used]] - rx[used])


def run_once(args: argparse.Namespace, step_on_reception: bool) -> dict:
    """One daemon run: baseline window, then N neighbours; the numbers of that run."""
    load_start = load_average()
    mode = "step_on_reception" if step_on_reception else "step at control ticks"
    with flying_daemon(
        "daemon_latency_",
        rates={"step_on_reception": step_on_reception},
        ekf={"max_neighbours": max(16, args.neighbours)},
    ) as rig:
        daemon = rig.daemon
        time.sleep(1.0)
        progress(f"[{mode}] baseline: no neighbours, {args.baseline_seconds:g} s")
        cpu_base = cpu_percent(daemon.pid, args.baseline_seconds)
        neighbours = Neighbours(rig.router, rig.key, args.neighbours, args.seed)
        neighbours.start()
        time.sleep(1.0)  # filters start, slots fill
        progress(f"[{mode}] {args.neighbours} neighbours at 5 Hz: {args.seconds:g} s")
        t_start = time.monotonic()
        cpu_load = cpu_percent(daemon.pid, args.seconds)
        t_end = time.monotonic()
        rss = rss_mb(daemon.pid)
        neighbours.stop()
        daemon.send_signal(signal.SIGTERM)
        code = daemon.wait(timeout=30.0)
        sent_s, steps, rx_s, rejects, first_s = [], [], [], 0, math.inf
        for rec in read_flightlog(rig.log_path, {"/command", "/reception", "/reject"}):
            t = rec.data["t_s"]
            if rec.topic == "/command":
                first_s = min(first_s, t)
            if not t_start <= t <= t_end:  # same host: both use CLOCK_MONOTONIC
                continue
            if rec.topic == "/command":
                sent_s.append(t)  # a command's t_s is when it was sent
                steps.append(rec.data["step_s"])
            elif rec.topic == "/reception":
                rx_s.append(rec.data["rx_time_s"])
            elif rec.topic == "/reject":
                rejects += 1
    lat_ms = latencies_ms(sent_s, rx_s) if rx_s else np.empty(0)
    if not lat_ms.size and args.neighbours:
        raise SystemExit("no setpoint followed a reception: nothing to measure")
    step_ms = 1000.0 * np.asarray(steps)

    def pct(a: np.ndarray, q: float) -> float | None:  # None: nothing heard (0 neighbours)
        return round(float(np.percentile(a, q)), 3) if a.size else None

    return {
        "latency_p50_ms": pct(lat_ms, 50),
        "latency_p99_ms": pct(lat_ms, 99),
        "cpu_percent_one_core": round(cpu_load, 2),
        "cpu_percent_baseline": round(cpu_base, 2),
        "cpu_ratio_vs_baseline": round(cpu_load / cpu_base, 2) if cpu_base > 0 else None,
        "step_p50_ms": pct(step_ms, 50),
        "step_p99_ms": pct(step_ms, 99),
        "receptions_per_s": round(len(rx_s) / (t_end - t_start), 1),
        "setpoints_per_s": round(len(steps) / (t_end - t_start), 1),
        "rejected": rejects,
        "rss_mb": rss,
        "startup_s": round(first_s - DAEMON_STARTED_S[0], 2),
        "daemon_exit_code": code,
        "load_average": [load_start, load_average()],
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--neighbours", type=int, default=10)
    parser.add_argument("--seconds", type=float, default=20.0, help="measurement window")
    parser.add_argument("--baseline-seconds", type=float, default=8.0)
    parser.add_argument("--seed", type=int, default=6)
    parser.add_argument("--quick", action="store_true", help="short windows (smoke test)")
    parser.add_argument("--numpy", action="store_true", help="daemon on the numpy reference")
    parser.add_argument("--cold-cache", action="store_true", help="daemon compiles its kernels")
    parser.add_argument("--one-mode", action="store_true", help="skip the other_mode run")
    parser.add_argument("--cprofile", help="write the daemon's cProfile here (pstats file)")
    args = parser.parse_args(argv)
    if args.cprofile:
        DAEMON_PROFILE.append(str(Path(args.cprofile).resolve()))
    if args.numpy:
        DAEMON_ENV["SWARMLINK_NO_NUMBA"] = "1"
    if args.cold_cache:
        DAEMON_ENV["NUMBA_CACHE_DIR"] = "cold"
    if args.quick:
        args.seconds, args.baseline_seconds = 5.0, 3.0
    from companion.config import RatesConfig

    default_eager = RatesConfig().step_on_reception
    default = run_once(args, step_on_reception=default_eager)
    other = None if args.one_mode else run_once(args, step_on_reception=not default_eager)
    out = {
        **default,
        "backend": "numpy" if args.numpy else "compiled (unless numba cannot import)",
        "numba_cache": "cold" if args.cold_cache else "warm",
        "mode": f"default (rates.step_on_reception = {str(default_eager).lower()})",
        "neighbours": args.neighbours,
        "seconds": args.seconds,
        "cpus": os.cpu_count(),
        "other_mode": other and {"step_on_reception": not default_eager, **other},
    }
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    with sigterm_as_interrupt():  # SIGTERM (e.g. `timeout`) stops the children in order
        sys.exit(main())
