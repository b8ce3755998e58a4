"""How many drones does `swarmlink sim` run in real time on this machine (built-in or ArduPilot)?

Steps the team size up (3, 6, 10, 15, 20, 25, 30, ... by default); each size flies a short
full-stack run (arena side scaled to keep the default density, no collisions stopping it) and is
judged from what the run recorded:

- setpoints late: per daemon, a gap between consecutive setpoints longer than 2 control
  periods counts as a late setpoint (the daemon by design skips a timer step that comes within
  half a period of a reception-driven one, so gaps up to 1.5 periods are on time);
  late_fraction = late / expected setpoints (flight x rate);
- air node keeping up: it delivered >= 99 % of (transmissions x (N - 1)) (the channel is
  lossless here) and every link was heard at >= 96 % of the radio rate (4.8 Hz at 5 Hz).

A size passes when late_fraction < 1 % and the air node keeps up (a failing size is re-run
`--retries` times: other work on a shared machine comes and goes; the 1-minute load average is
recorded with every run); `max_realtime_drones` is the largest size below the first size that
failed every attempt (the search stops there). CPU is the children's
user+system time over the run's wall time, in cores, and per drone relative to the first
(baseline) size of the same run. Prints one JSON object on stdout; progress goes to stderr.
Ctrl-C or SIGTERM ends the run in progress and the search with it (the JSON says `interrupted`).

With `--autopilot ardupilot` every drone is a stock ArduPilot SITL (`--sitl-binary`, default
../shared/sitl/arducopter, its copter.parm beside it) with its truth bridge; `cpu_cores_by_kind`
then splits the CPU into autopilot (arducopter), daemon and harness (air node, truth bridges,
this process's router and recorder).

    .venv/bin/python benchmarks/sim_scale.py [--sizes 3,6,10,15,20,25] [--flight-s 20]
    .venv/bin/python benchmarks/sim_scale.py --autopilot ardupilot --sizes 3,5,8,10,12
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import re
import resource
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from companion.flightlog import read_flightlog
from sitl_harness.fullstack.run import run_sim
from sitl_harness.fullstack.scenario import Scenario

LATE_PERIODS = 2.0  #: a setpoint gap longer than this many control periods is late
MIN_LINK_SHARE = 0.96  #: every link heard at >= 96 % of the radio rate (4.8 Hz of 5 Hz)
_STATS = re.compile(r"transmissions=(\d+), delivered=(\d+)")


def _children_cpu_s() -> float:
    ru = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ru.ru_utime + ru.ru_stime


def judge(out_dir: Path, nodes: list[str], t0: float, t1: float, sc: Scenario) -> dict:
    """Late setpoints and air-node delivery of a finished run, from its logs."""
    period = 1.0 / sc.control_hz
    late = expected = 0
    link_rates = []
    latencies = []
    for node in nodes:
        times, rx = [], {}
        for rec in read_flightlog(out_dir / f"drone{node}.mcap", {"/command", "/reception"}):
            t = rec.data["t_s"]
            if not (t0 <= t <= t1):
                continue
            if rec.topic == "/command":
                times.append(t)
                if rec.data.get("latency_s") is not None:
                    latencies.append(rec.data["latency_s"])
            else:
                rx[rec.data["sender_id"]] = rx.get(rec.data["sender_id"], 0) + 1
        gaps = np.diff(np.sort(np.asarray(times)))
        late += int(np.count_nonzero(gaps > LATE_PERIODS * period))
        expected += int((t1 - t0) * sc.control_hz)
        for other in nodes:
            if other != node:
                link_rates.append(rx.get(int(other), 0) / (t1 - t0))
    air = (out_dir / "logs" / "air.log").read_text(errors="replace")
    stats = _STATS.findall(air)
    tx, delivered = (int(v) for v in stats[-1]) if stats else (0, 0)
    n = len(nodes)
    delivered_ratio = delivered / max(1, tx * (n - 1))
    return {
        "late_setpoints": late,
        "expected_setpoints": expected,
        "late_fraction": late / max(1, expected),
        "air_transmissions": tx,
        "air_delivered_ratio": delivered_ratio,
        "link_rate_min_hz": min(link_rates) if link_rates else 0.0,
        "link_rate_mean_hz": float(np.mean(link_rates)) if link_rates else 0.0,
        "command_latency_p99_ms": float(np.percentile(latencies, 99) * 1e3) if latencies else None,
    }


def run_size(
    n: int, flight_s: float, seed: int, work: Path, autopilot: str = "builtin",
    binary: Path | None = None,
) -> dict:  # fmt: skip
    """One full-stack run of `n` drones and its verdict."""
    arena = 4.0 * math.sqrt(n / 3.0)
    extra: dict = {}
    if autopilot == "ardupilot":
        assert binary is not None
        parm = binary.with_name("copter.parm")
        extra["ardupilot"] = {"binary": binary, "defaults": parm if parm.is_file() else None}
    sc = Scenario(drones=n, arena_m=round(arena, 2), duration_s=flight_s, seed=seed, live="off",
                  boot_timeout_s=60.0 + 6.0 * n, autopilot=autopilot, **extra)  # fmt: skip
    out = work / f"n{n}"
    cpu0, wall0 = _children_cpu_s(), time.monotonic()
    result = run_sim(sc, out, io.StringIO())
    wall = time.monotonic() - wall0
    cpu = _children_cpu_s() - cpu0
    load_1min = os.getloadavg()[0]
    m = result.metrics
    row: dict = {
        "drones": n,
        "arena_m": sc.arena_m,
        "ended_by": result.ended_by,
        "error": (result.error or "")[:300] or None,
        "wall_s": wall,
        "timing_s": m.get("timing_s"),
        "children_cpu_cores": cpu / wall,
        "load_avg_1min_at_end": load_1min,  # other work on the machine shows here
        "autopilot": autopilot,
        "processes": (3 if autopilot == "ardupilot" else 2) * n + 1,
    }
    by_kind: dict[str, float] = {}
    for p in m.get("processes", []):
        if p.get("cpu_s") is not None and p.get("run_s"):
            kind = p["name"].rstrip("0123456789")
            by_kind[kind] = by_kind.get(kind, 0.0) + p["cpu_s"] / p["run_s"]
    row["cpu_cores_by_kind"] = by_kind  # average over each child's life, start-up included
    timing = m.get("timing_s") or {}
    if timing.get("harness_cpu_s") is not None:
        row["cpu_cores_by_kind"]["harness"] = timing["harness_cpu_s"] / wall
    if result.ended_by == "duration" and "t0_monotonic_s" in m:
        t0 = m["t0_monotonic_s"]
        row.update(judge(out, m["nodes"], t0 + 1.0, t0 + m["recorded_s"], sc))
        row["realtime"] = (
            row["late_fraction"] < 0.01
            and row["air_delivered_ratio"] >= 0.99
            and row["link_rate_min_hz"] >= MIN_LINK_SHARE * sc.radio_hz
        )
    else:
        row["realtime"] = False
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--sizes", default="3,6,10,15,20,25,30,40")
    parser.add_argument("--flight-s", type=float, default=20.0)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--keep", type=Path, help="keep the runs' outputs here")
    parser.add_argument("--retries", type=int, default=1, help="re-run a failing size this often")
    parser.add_argument("--autopilot", default="builtin", choices=["builtin", "ardupilot"])
    parser.add_argument(
        "--sitl-binary", type=Path,
        default=Path(__file__).resolve().parents[2] / "shared" / "sitl" / "arducopter",
    )  # fmt: skip
    args = parser.parse_args()
    sizes = [int(v) for v in args.sizes.split(",")]
    rows = []
    with tempfile.TemporaryDirectory(prefix="sim_scale_") as tmp:
        work = args.keep or Path(tmp)
        for n in sizes:
            print(f"sim_scale: {n} {args.autopilot} drones...", file=sys.stderr, flush=True)
            for attempt in range(1 + args.retries):
                row = run_size(n, args.flight_s, args.seed + attempt, work / f"try{attempt}",
                               args.autopilot, args.sitl_binary)  # fmt: skip
                row["attempt"] = attempt
                rows.append(row)
                if row["ended_by"] == "interrupted":  # Ctrl-C / SIGTERM: stop, report what ran
                    break
                print(
                    f"sim_scale: {n} drones (attempt {attempt}): realtime={row['realtime']} "
                    f"late={row.get('late_fraction', float('nan')):.4f} "
                    f"air={row.get('air_delivered_ratio', float('nan')):.3f} "
                    f"links>={row.get('link_rate_min_hz', float('nan')):.2f} Hz "
                    f"cpu={row['children_cpu_cores']:.2f} cores wall={row['wall_s']:.0f} s "
                    f"load={row['load_avg_1min_at_end']:.1f}",
                    file=sys.stderr,
                    flush=True,
                )
                if row["realtime"]:
                    break
            if not row["realtime"]:
                break
    base = rows[0]
    for row in rows:
        row["cpu_per_drone_vs_baseline"] = (row["children_cpu_cores"] / row["drones"]) / (
            base["children_cpu_cores"] / base["drones"]
        )
    passing = [r["drones"] for r in rows if r["realtime"]]
    # what the swarm would need of an idle machine: CPU per drone of the largest passing run
    best = max((r for r in rows if r["realtime"]), key=lambda r: r["drones"], default=None)
    per_drone = best["children_cpu_cores"] / best["drones"] if best else None
    failed = [r["drones"] for r in rows if not r["realtime"] and r["drones"] not in passing]
    print(
        json.dumps(
            {
                "max_realtime_drones": max(
                    (n for n in passing if all(f > n for f in failed)), default=0
                ),
                "target_drones": 25 if args.autopilot == "builtin" else None,
                "autopilot": args.autopilot,
                "cpu_cores_per_drone": per_drone,
                "idle_machine_estimate_drones": (
                    int((os.cpu_count() or 1) * 0.9 / per_drone) if per_drone else None
                ),  # an estimate (90 % of all cores), not a measurement
                "load_avg_1min_max": max(r["load_avg_1min_at_end"] for r in rows),
                "criteria": "gaps > 2 periods < 1 %, air delivered >= 99 %, links >= 4.8 Hz",
                "interrupted": any(r["ended_by"] == "interrupted" for r in rows),
                "flight_s": args.flight_s,
                "cpus": os.cpu_count(),
                "baseline_drones": base["drones"],
                "runs": rows,
            },
            indent=2,
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
