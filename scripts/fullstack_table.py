"""Full-stack collision table: `swarmlink sim` runs one after another; prints JSON + markdown.

For every radio x team size x seed, one real `swarmlink sim` run (built-in vehicles, daemons,
zenoh air node, ground recorder: real processes, real time) into OUT/<radio>-n<N>-s<seed>, then
from its metrics.json: whether it collided, the per-pair bearing RMSE (every receiver-sender
pair's estimate against truth, `ground.metrics`), flight time; and from the daemons' flight
logs whether the machine kept real time: setpoints per second in flight against the control
rate and the Brain step time (the /command records' `step_s`). A run whose metrics.json exists
is not flown again (re-run the command to resume). Larger teams get an arena that keeps the
3-drone density (side 4 m * sqrt(N / 3), as configs/campaigns/teams.toml).

Each row also has the range RMSE, the convergence time and the worst border excursion (how far
a drone's centre went past the arena border, m, from truth.mcap while flying). `--autopilot
ardupilot --sitl-binary PATH` flies stock ArduPilot SITL instead of the built-in vehicle.

Usage:
  .venv/bin/python scripts/fullstack_table.py --out out/fullstack
  .venv/bin/python scripts/fullstack_table.py --out out/fullstack --radios rssi uwb
  .venv/bin/python scripts/fullstack_table.py --out out/fullstack-paper --method paper
  .venv/bin/python scripts/fullstack_table.py --out out/vs --drones 3 --radios rssi uwb \
      --first-seed 0 --seeds 3 --autopilot ardupilot --sitl-binary ../shared/sitl/arducopter
"""

from __future__ import annotations

import argparse
import json
import math
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from companion.flightlog import FlightLogError, read_flightlog
from ground.metrics import square_arena
from sitl_harness.fullstack.truthlog import read_truth


def arena_m(drones: int) -> float:
    """The arena side that keeps the paper's config-11 density (3 drones in 4 m) for N drones."""
    return round(4.0 * math.sqrt(drones / 3.0), 3)


def fly(out: Path, radio: str, drones: int, seed: int, args: argparse.Namespace) -> float:
    """One `swarmlink sim` run into `out` (skipped when it finished before); wall seconds."""
    if (out / "metrics.json").is_file():
        return 0.0
    argv = [
        sys.executable, "-m", "swarmlink", "sim", "--drones", str(drones),
        "--arena", str(arena_m(drones)), "--duration", str(args.duration), "--radio", radio,
        "--seed", str(seed), "--out", str(out), "--live", "off", "--autopilot", args.autopilot,
    ]  # fmt: skip
    if args.sitl_binary is not None:
        argv += ["--sitl-binary", str(args.sitl_binary)]
    if args.method:
        argv += ["--set", f'method="{args.method}"']
    t0 = time.monotonic()
    with open(out.parent / f"{out.name}.log", "w", encoding="utf-8") as log:
        subprocess.run(argv, stdout=log, stderr=subprocess.STDOUT, check=False)
    return time.monotonic() - t0


def realtime(out: Path, control_hz: float) -> dict[str, Any]:
    """How well the daemons kept time, from their /command records: setpoints per second over
    control_hz (above 1: the event-driven steps on receptions add setpoints), the share of
    setpoints that came late (more than 2 control periods after the previous one), the longest
    gap, and the step time (state sample to setpoint sent, `step_s`) p50/p99."""
    rates, steps, gaps = [], [], []
    for path in sorted(out.glob("drone*.mcap")):
        try:
            cmds = [r for r in read_flightlog(path, {"/command"})]
        except FlightLogError:
            continue
        if len(cmds) < 2:
            continue
        t_s = np.array([r.log_time_ns for r in cmds]) / 1e9
        span_s = t_s[-1] - t_s[0]
        rates.append((len(cmds) - 1) / span_s / control_hz if span_s > 0 else math.nan)
        gaps.append(np.diff(t_s))
        steps += [r.data["step_s"] for r in cmds if "step_s" in r.data]
    gap = np.concatenate(gaps) if gaps else np.empty(0)
    return {
        "setpoint_rate_ratio_min": float(min(rates)) if rates else math.nan,
        "late_setpoint_share": float(np.mean(gap > 2.0 / control_hz)) if gap.size else math.nan,
        "max_setpoint_gap_s": float(gap.max()) if gap.size else math.nan,
        "step_s_p50": float(np.percentile(steps, 50)) if steps else math.nan,
        "step_s_p99": float(np.percentile(steps, 99)) if steps else math.nan,
    }


def border_excursion_m(out: Path, metrics: dict[str, Any]) -> float:
    """How far the worst drone's centre went past the arena border while flying (0: never)."""
    t0 = metrics.get("t0_monotonic_s")
    try:
        tracks = read_truth(out / "truth.mcap")
    except OSError:
        return math.nan
    if t0 is None or not tracks:
        return math.nan
    arena = square_arena(float(metrics["arena_m"]))
    worst = 0.0
    for tr in tracks.values():
        flying = tr.rx_t_s >= t0
        if flying.any():
            pos = np.stack([tr.north_m[flying], tr.east_m[flying]], axis=-1)
            worst = max(worst, float(-arena.border_distance_m(pos).min()))
    return worst


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """One table row from the runs of one radio and team size."""
    pair_bearing = [b for r in rows for b in r["pair_bearing_rmse_rad"] if math.isfinite(b)]
    return {
        "runs": len(rows),
        "collided": sum(r["collided"] for r in rows),
        "failed": sum(r["error"] is not None for r in rows),
        "pair_bearing_rmse_rad_mean": float(np.mean(pair_bearing)) if pair_bearing else math.nan,
        "pair_bearing_rmse_rad_median": float(np.median(pair_bearing))
        if pair_bearing
        else math.nan,
        "pair_bearing_rmse_rad_max": float(np.max(pair_bearing)) if pair_bearing else math.nan,
        "flight_time_s_mean": float(np.mean([r["flight_time_s"] for r in rows])),
        "range_rmse_m": [r["range_rmse_m"] for r in rows],
        "bearing_rmse_rad": [r["bearing_rmse_rad"] for r in rows],
        "convergence_time_s": [r["convergence_time_s"] for r in rows],
        "border_excursion_m": [r["border_excursion_m"] for r in rows],
        "flight_time_s": [r["flight_time_s"] for r in rows],
        "collisions": [r["collisions"] for r in rows],
        "setpoint_rate_ratio_min": float(np.nanmin([r["setpoint_rate_ratio_min"] for r in rows])),
        "late_setpoint_share_max": float(np.nanmax([r["late_setpoint_share"] for r in rows])),
        "max_setpoint_gap_s": float(np.nanmax([r["max_setpoint_gap_s"] for r in rows])),
        "step_s_p99_max": float(np.nanmax([r["step_s_p99"] for r in rows])),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="one directory per run inside")
    parser.add_argument("--drones", type=int, nargs="+", default=[3, 5])
    parser.add_argument("--radios", nargs="+", default=["rssi"], choices=["rssi", "uwb"])
    parser.add_argument("--seeds", type=int, default=10, help="seeds 1..N per team size")
    parser.add_argument("--duration", type=float, default=120.0, help="flight time, s")
    parser.add_argument("--method", help="every daemon's task.method (default: the default)")
    parser.add_argument("--control-hz", type=float, default=10.0, help="the scenario's rate")
    parser.add_argument("--first-seed", type=int, default=1, help="seeds FIRST..FIRST+N-1")
    parser.add_argument("--autopilot", default="builtin", choices=["builtin", "ardupilot"])
    parser.add_argument(
        "--sitl-binary", type=Path, help="ArduPilot arducopter (--autopilot ardupilot)"
    )
    args = parser.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    runs, table = [], {}
    for radio in args.radios:
        for n in args.drones:
            rows = []
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                out = args.out / f"{radio}-n{n}-s{seed}"
                wall_s = fly(out, radio, n, seed, args)
                try:
                    m = json.loads((out / "metrics.json").read_text())
                except (OSError, ValueError) as exc:
                    m = {"collided": False, "flight_time_s": math.nan, "pairs": [],
                         "error": f"no metrics.json: {exc}"}  # fmt: skip
                row = {
                    "radio": radio, "drones": n, "seed": seed, "wall_s": wall_s,
                    "collided": bool(m["collided"]), "flight_time_s": m["flight_time_s"],
                    "error": m.get("error"), "ended_by": m.get("ended_by"),
                    "pair_bearing_rmse_rad": [
                        p.get("bearing_rmse_rad", math.nan) for p in m.get("pairs", [])
                    ],
                    "bearing_rmse_rad": m.get("bearing_rmse_rad", math.nan),
                    "range_rmse_m": m.get("range_rmse_m", math.nan),
                    "convergence_time_s": m.get("convergence_time_s", math.nan),
                    "collisions": len(m.get("collisions", [])),
                    "border_excursion_m": border_excursion_m(out, m) if "arena_m" in m
                    else math.nan,
                    **realtime(out, args.control_hz),
                }  # fmt: skip
                print(json.dumps(row), file=sys.stderr, flush=True)
                rows.append(row)
            runs += rows
            table[f"{radio} n={n}"] = summarise(rows)
    print(json.dumps({"method": args.method or "default", "autopilot": args.autopilot,
                      "table": table, "runs": runs}))  # fmt: skip
    print()
    print(
        "| radio, drones | runs | collided | pair bearing RMSE mean / median / max (rad) "
        "| mean flight time (s) | late setpoints (max share) | longest gap (s) "
        "| step p99, worst run (ms) |"
    )
    print("| --- | --- | --- | --- | --- | --- | --- | --- |")
    for name, t in table.items():
        print(
            f"| {name} | {t['runs']} | {t['collided']} | {t['pair_bearing_rmse_rad_mean']:.2f} / "
            f"{t['pair_bearing_rmse_rad_median']:.2f} / {t['pair_bearing_rmse_rad_max']:.2f} | "
            f"{t['flight_time_s_mean']:.1f} | {100 * t['late_setpoint_share_max']:.2f} % | "
            f"{t['max_setpoint_gap_s']:.2f} | {1e3 * t['step_s_p99_max']:.1f} |"
        )
    print()
    print(f"| {args.autopilot}: radio, drones, seed | flight time (s) | collisions | worst border "
          "excursion (m) | range RMSE (m) | bearing RMSE (rad) | convergence (s) |")  # fmt: skip
    print("| --- | --- | --- | --- | --- | --- | --- |")
    for r in runs:
        print(
            f"| {r['radio']}, {r['drones']}, {r['seed']} | {r['flight_time_s']:.1f} | "
            f"{r['collisions']} | {r['border_excursion_m']:.2f} | {r['range_rmse_m']:.2f} | "
            f"{r['bearing_rmse_rad']:.2f} | {r['convergence_time_s']:.1f} |"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
