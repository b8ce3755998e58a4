"""Localization RMSE over the posterior Cramer-Rao bound, per configuration and radio; JSON.

Batch runs with series (`simulate(..., with_series=True)`); for every ordered pair the bound of
`sitl_harness.batch.pcrb.run_bounds` along the true trajectory; after `--after` seconds
(converged), the ratio sqrt(mean err^2) / sqrt(mean bound^2) over all pairs and runs.

Usage: `.venv/bin/python scripts/pcrb_ratios.py [--seeds 1-20] [--duration 60] [--after 20]`
"""

from __future__ import annotations

import argparse
import json

from sitl_harness.batch.pcrb import rmse_over_bound
from sitl_harness.batch.simulator import Cell, SimParams, simulate
from sitl_harness.channel import ChannelParams

CASES = [  # (label, arena side, diameter, team size)
    ("config 4, 2 MAVs", 4.0, 0.1, 2),
    ("config 4, 3 MAVs", 4.0, 0.1, 3),
    ("config 11, 3 MAVs", 4.0, 0.5, 3),
]


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seeds", default="1-20")
    ap.add_argument("--duration", type=float, default=60.0)
    ap.add_argument("--after", type=float, default=20.0)
    ap.add_argument("--hypotheses", type=int, default=1)
    ap.add_argument("--method", default="paper", help="companion.core.methods name [paper]")
    args = ap.parse_args(argv)
    first, last = (int(x) for x in args.seeds.split("-"))
    seeds = list(range(first, last + 1))
    rows = []
    for label, side, diameter, n in CASES:
        for radio in ("rssi", "uwb"):
            sim = SimParams(duration_s=args.duration, yaw_rad=(0.0, 1.0, 2.0))
            cell = Cell(
                side, diameter, n, sim=sim, channel=ChannelParams(measure=radio, uwb_noise_m=0.1),
                brain={"method": args.method, "hypotheses": args.hypotheses},
            )  # fmt: skip
            runs = simulate(cell, seeds, with_series=True)
            res = rmse_over_bound(
                runs, sim.height_m, sim.control_dt_s, sim.ticks_per_message, radio, args.after
            )
            rows.append(
                {"case": label, "radio": radio, "samples": res.samples, "rmse_m": res.rmse_m,
                 "pcrb_m": res.pcrb_m, "ratio": res.ratio}
            )  # fmt: skip
            print(json.dumps(rows[-1]), flush=True)
    print("| case | radio | RMSE m | PCRB m | RMSE / PCRB |\n| --- | --- | --- | --- | --- |")
    for r in rows:
        print(f"| {r['case']} | {r['radio']} | {r['rmse_m']:.2f} | {r['pcrb_m']:.2f} | "
              f"{r['ratio']:.1f} |")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
