"""Collision table of a few variants of one cell in the batch simulator; prints JSON + markdown.

Each variant is a name and overrides of the cell (`sim`, `channel`, `brain` tables as in a
campaign file, the brain's pieces added to the paper's method unless it names a `method`; plus
`decider`: "brain" (default) or "oracle", and `team_size`, `arena_side_m`,
`diameter_m`). For each: the share of runs that collided, collisions per flight hour with an
exact 95% Poisson interval (`sitl_harness.batch.report.collision_rate`, as in `campaign report`),
mean flight time and the mean bearing RMSE of the estimates.

Usage (config 11, 3 MAVs, 120 s, seeds 101-140, start yaws 0, 1, 2 rad):
  .venv/bin/python scripts/avoidance_table.py --preset dynamics
  .venv/bin/python scripts/avoidance_table.py --preset policy     # the pieces beyond the paper
  .venv/bin/python scripts/avoidance_table.py --preset turning    # the chosen one, turning
  .venv/bin/python scripts/avoidance_table.py --variants '{"a": {"channel": {"measure": "uwb"}}}'
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from typing import Any

import numpy as np

from sitl_harness.batch.report import collision_rate
from sitl_harness.batch.simulator import Cell, SimParams, simulate
from sitl_harness.channel import ChannelParams

UWB = {"measure": "uwb", "uwb_noise_m": 0.1}
TURN_SLOW, TURN_FAST, TURN_03 = (0.05, -0.05, 0.03), (0.2, -0.2, 0.15), (0.3, -0.3, 0.3)


def _merge(*tables: dict[str, Any]) -> dict[str, Any]:
    """Brain override tables merged left to right (nested tables merged, not replaced)."""
    out: dict[str, Any] = {}
    for t in tables:
        for k, v in t.items():
            out[k] = _merge(out.get(k, {}), v) if isinstance(v, dict) else v
    return out


#: the pieces of configs/campaigns/ablation.toml
K8 = {"hypotheses": 8}
COMBINED = {"task": {"policy": "combined"}}
UNCERTAINTY = {"cones": {"uncertainty_sigmas": 2.0}}
START = {"task": {"start_weave_s": 4.0, "start_weave_radps": 0.4}}
MEMORY = {"hypothesis_memory_s": 30.0}
YAW_RATE = {"yaw_rate_model": True}
FULL = _merge(K8, COMBINED, UNCERTAINTY, START, MEMORY, YAW_RATE)
PRESETS: dict[str, dict[str, dict[str, Any]]] = {
    "dynamics": {
        f"{radio} K={k} {dyn}": {
            "sim": {"dynamics": dyn},
            "channel": UWB if radio == "uwb" else {},
            "brain": {"hypotheses": k},
        }
        for radio in ("rssi", "uwb")
        for k in (1, 8)
        for dyn in ("paper", "ardupilot")
    },
    # the pieces beyond the paper, one at a time on top of K = 8 + the combined rule
    "policy": {
        f"{radio} {name}": {"channel": UWB if radio == "uwb" else {}, "brain": brain}
        for radio in ("rssi", "uwb")
        for name, brain in {
            "K8+combined": _merge(K8, COMBINED),
            "+uncertainty": _merge(K8, COMBINED, UNCERTAINTY),
            "+plausible": _merge(K8, COMBINED, {"cones": {"plausible_nats": 1.0}}),
            "+start": _merge(K8, COMBINED, START),
            "+memory": _merge(K8, COMBINED, MEMORY),
            "+yaw_rate": _merge(K8, COMBINED, YAW_RATE),
            "full": FULL,
            "full-combined": _merge(K8, UNCERTAINTY, START, MEMORY, YAW_RATE),
        }.items()
    },
    # the chosen combination on turning drones, with and without the yaw-rate prediction
    "turning": {
        f"{radio} {name} {label}": {
            "channel": UWB if radio == "uwb" else {},
            "brain": brain,
            "sim": {"yaw_rate_radps": list(rates)},
        }
        for radio in ("rssi", "uwb")
        for name, brain in {
            "full": FULL,
            "full-yaw_rate": _merge(K8, COMBINED, UNCERTAINTY, START, MEMORY),
            # the paper's policy with every other piece: RSSI's best in the ablation
            "full-combined": _merge(K8, UNCERTAINTY, START, MEMORY, YAW_RATE),
        }.items()
        for label, rates in {"still": (0.0,), "fast": TURN_FAST, "w03": TURN_03}.items()
    },
}


def run_variant(base: dict[str, Any], over: dict[str, Any], seeds: list[int]) -> dict[str, Any]:
    sim = SimParams(**{**base["sim"], **over.get("sim", {})})
    channel = ChannelParams(**{**base["channel"], **over.get("channel", {})})
    cell = Cell(
        over.get("arena_side_m", base["arena_side_m"]),
        over.get("diameter_m", base["diameter_m"]),
        over.get("team_size", base["team_size"]),
        sim=sim,
        channel=channel,
        brain={"method": "paper", **over.get("brain", {})},  # pieces on the paper's method
    )
    factory = None
    if over.get("decider", "brain") == "oracle":
        from sitl_harness.batch.oracle import OracleDecider

        factory = OracleDecider
    t0 = time.perf_counter()
    runs = simulate(cell, seeds, decider_factory=factory)
    rate = collision_rate([m["flight_time_s"] for m in runs], [m["collided"] for m in runs])
    bearing = [m["bearing_rmse_rad"] for m in runs if math.isfinite(m["bearing_rmse_rad"])]
    return {
        "runs": len(runs),
        "collided_share": rate.collisions / len(runs),
        "collisions_per_hour": rate.per_hour,
        "collisions_per_hour_95": [rate.lo, rate.hi],
        "mean_flight_time_s": float(np.mean([m["flight_time_s"] for m in runs])),
        "bearing_rmse_rad": float(np.mean(bearing)) if bearing else float("nan"),
        "wall_s": time.perf_counter() - t0,
    }


def markdown(rows: dict[str, dict[str, Any]]) -> str:
    out = [
        "| variant | collided | collisions / h (95%) | mean flight time s | bearing RMSE rad |",
        "| --- | --- | --- | --- | --- |",
    ]
    for name, r in rows.items():
        lo, hi = r["collisions_per_hour_95"]
        out.append(
            f"| {name} | {100 * r['collided_share']:.0f}% | {r['collisions_per_hour']:.1f} "
            f"({lo:.1f}-{hi:.1f}) | {r['mean_flight_time_s']:.1f} | {r['bearing_rmse_rad']:.2f} |"
        )
    return "\n".join(out)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--preset", choices=sorted(PRESETS))
    ap.add_argument("--variants", help="JSON object: name -> overrides")
    ap.add_argument("--only", help="comma-separated variant names of the preset to run")
    ap.add_argument("--seeds", default="101-140", help="first-last")
    ap.add_argument("--duration", type=float, default=120.0)
    ap.add_argument("--arena", type=float, default=4.0)
    ap.add_argument("--diameter", type=float, default=0.5)
    ap.add_argument("--team", type=int, default=3)
    ap.add_argument("--yaw", default="0,1,2", help="start yaws per drone (rad, cycled)")
    args = ap.parse_args(argv)
    variants = dict(PRESETS[args.preset]) if args.preset else {}
    if args.variants:
        variants.update(json.loads(args.variants))
    if args.only:
        keep = [v.strip() for v in args.only.split(",")]
        variants = {k: variants[k] for k in keep}
    first, last = (int(x) for x in args.seeds.split("-"))
    seeds = list(range(first, last + 1))
    base = {
        "arena_side_m": args.arena,
        "diameter_m": args.diameter,
        "team_size": args.team,
        "sim": {"duration_s": args.duration, "yaw_rad": [float(y) for y in args.yaw.split(",")]},
        "channel": {},
    }
    rows = {}
    for name, over in variants.items():
        rows[name] = run_variant(base, over, seeds)
        print(f"{name}: {json.dumps(rows[name])}", file=sys.stderr)
    print(json.dumps({"setup": base, "seeds": args.seeds, "rows": rows}, indent=1))
    print(markdown(rows))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
