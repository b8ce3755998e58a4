"""Benchmark of `swarmlink ground` with 20 simulated drones; prints one JSON object on stdout.

- `cpu_percent_one_core`: the ground tool's CPU (this process: user + system) while it takes
  everything 20 drones and their companions send (tests/ground/fake_swarm.py in its own
  process: per drone HEARTBEAT x2, SYS_STATUS, LOCAL_POSITION_NED, ATTITUDE at 10 Hz and, from
  each companion, 19 neighbours' estimates at 1 Hz as 4 NAMED_VALUE_FLOAT each: ~3,500
  messages/s), redraws the table every second and records everything to MCAP;
  `cpu_percent_baseline` the same tool over the same span with 1 drone, and their ratio;
- `estimate_age_ms_p50/p99/max`: at each table redraw, the age of every estimate on screen
  (now minus the moment its companion sent it; both processes read CLOCK_MONOTONIC);
  `newest_estimate_age_ms_p50` the newest one per redraw; `estimate_delivery_ms_p50/p99` the
  part of it spent between sending and the ground taking it in (the rest is the wait for the
  next estimate, 1 s apart per neighbour); `messages_per_s` against `messages_per_s_nominal`
  says how far the fake swarm (one Python process) kept its schedule;
- `param_set_rtt_ms_p50/p99`: PARAM_SET -> PARAM_VALUE round trip to one companion, with the
  20 drones talking (`..._baseline`: with one). The fake companion answers at once, so this is
  the ground's and the link's share; H1's daemon answers from its own loop (add its step time).
- `messages_per_s`, `record_messages`, `load_average`.

Usage: `.venv/bin/python benchmarks/ground.py [--drones 20] [--seconds 15]`. The fake swarm is
started with the same supervision as `swarmlink sim` (it dies with this script).
"""

from __future__ import annotations

import argparse
import io
import json
import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ground.app import Ground  # noqa: E402
from ground.endpoints import parse_endpoint  # noqa: E402
from ground.record import GroundRecorder  # noqa: E402
from ground.table import render  # noqa: E402
from sitl_harness.fullstack.processes import sigterm_as_interrupt, supervised_popen  # noqa: E402


def progress(text: str) -> None:
    print(f"[ground bench] {text}", file=sys.stderr, flush=True)


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def cpu_s() -> float:
    t = os.times()
    return t.user + t.system


def watch(drones: int, seconds: float, measure_params: bool) -> dict:
    """Run the ground against `drones` fake drones; its CPU, estimate ages, param RTT."""
    port = free_udp_port()
    systems = ",".join(str(i) for i in range(1, drones + 1))
    fake = supervised_popen(
        [sys.executable, "-m", "tests.ground.fake_swarm", "--port", str(port),
         "--systems", systems],
        cwd=REPO, stdout=subprocess.PIPE, text=True,
    )  # fmt: skip
    try:
        assert fake.stdout is not None and fake.stdout.readline().strip() == "ready"
        with tempfile.TemporaryDirectory() as tmp:
            recorder = GroundRecorder(Path(tmp) / "ground.mcap")
            out = io.StringIO()
            with Ground(
                [parse_endpoint(f"udpin:127.0.0.1:{port}")], recorder=recorder, out=out
            ) as g:
                found = g.wait_for_companions(range(1, drones + 1), 30.0)
                if len(found) < drones:
                    raise SystemExit(f"only {len(found)} of {drones} companions heard")
                g.step(1.0)
                ages, newest, delivery = [], [], []
                c0, t0, m0 = cpu_s(), time.monotonic(), g.view.messages
                next_draw = t0
                while time.monotonic() - t0 < seconds:
                    g.step(timeout_s=0.05)
                    now = time.monotonic()
                    if now >= next_draw:
                        render(g.view, now)  # what the operator sees, drawn as the tool does
                        per_draw = [
                            now - (e.time_boot_ms / 1000.0)
                            for v in g.view.vehicles.values()
                            if v.companion is not None
                            for e in v.companion.estimates.values()
                            if e.complete
                        ]
                        if per_draw:
                            ages += per_draw
                            newest.append(min(per_draw))
                        delivery += [
                            e.t_s - e.time_boot_ms / 1000.0
                            for v in g.view.vehicles.values()
                            if v.companion is not None
                            for e in v.companion.estimates.values()
                            if e.complete
                        ]
                        next_draw = now + 1.0
                wall = time.monotonic() - t0
                cpu = 100.0 * (cpu_s() - c0) / wall
                rate = (g.view.messages - m0) / wall
                rtts = []
                if measure_params:
                    for k in range(10):
                        t_send = time.monotonic()
                        answer = g.set_param("SWL_SPEED", 0.5 + 0.01 * (k % 5), [1])[1]
                        if answer.ok:
                            rtts.append(time.monotonic() - t_send)
            recorder.close()
            recorded = recorder.count
    finally:
        fake.kill()
        fake.wait(timeout=10)
    ages_ms = 1000.0 * np.asarray(ages)
    newest_ms = 1000.0 * np.asarray(newest)
    res = {
        "cpu_percent_one_core": round(cpu, 1),
        "messages_per_s": round(rate, 0),
        "record_messages": recorded,
        "estimate_age_ms_p50": _pct(ages_ms, 50),
        "estimate_age_ms_p99": _pct(ages_ms, 99),
        "estimate_age_ms_max": _pct(ages_ms, 100),
        "newest_estimate_age_ms_p50": _pct(newest_ms, 50),
        "estimate_delivery_ms_p50": _pct(1000.0 * np.asarray(delivery), 50),
        "estimate_delivery_ms_p99": _pct(1000.0 * np.asarray(delivery), 99),
        "messages_per_s_nominal": drones * 5 * 10 + drones * (drones - 1) * 4,
    }
    if rtts:
        rtt_ms = 1000.0 * np.asarray(rtts)
        res["param_set_rtt_ms_p50"] = round(float(np.percentile(rtt_ms, 50)), 2)
        res["param_set_rtt_ms_p99"] = round(float(np.percentile(rtt_ms, 99)), 2)
        res["param_sets_answered"] = len(rtts)
    return res


def _pct(values: np.ndarray, q: float) -> float | None:
    """A percentile, rounded; None when there is nothing (one drone has no neighbour)."""
    return round(float(np.percentile(values, q)), 1) if values.size else None


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--drones", type=int, default=20)
    ap.add_argument("--seconds", type=float, default=15.0)
    args = ap.parse_args(argv)
    load0 = round(os.getloadavg()[0], 2)
    progress(f"baseline: 1 drone, {args.seconds:g} s")
    base = watch(1, args.seconds, measure_params=True)
    progress(f"{args.drones} drones, {args.seconds:g} s")
    full = watch(args.drones, args.seconds, measure_params=True)
    base_cpu = base["cpu_percent_one_core"]
    print(json.dumps({
        "drones": args.drones,
        "seconds": args.seconds,
        **full,
        "cpu_percent_baseline": base_cpu,
        "cpu_ratio_vs_baseline": round(full["cpu_percent_one_core"] / base_cpu, 2)
        if base_cpu > 0 else None,
        "messages_per_s_baseline": base["messages_per_s"],
        "param_set_rtt_ms_p50_baseline": base.get("param_set_rtt_ms_p50"),
        "param_set_rtt_ms_p99_baseline": base.get("param_set_rtt_ms_p99"),
        "load_average": [load0, round(os.getloadavg()[0], 2)],
        "cpus": os.cpu_count(),
    }))  # fmt: skip
    return 0


if __name__ == "__main__":
    with sigterm_as_interrupt():
        sys.exit(main())
