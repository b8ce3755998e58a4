"""The issue-14 baselines table of a campaign results directory (configs/campaigns/baselines.toml).

Per configuration and team size: mean flight time and collisions per flight hour of the paper's
method, the default, ORCA on the default's estimates and the oracle (the default's decision on
true relative states), per radio; the z-tests of the default against the paper's method and
against ORCA (mean flight time, runs of the same seeds: the first `runs` of each cell), and the
default's collision rate over the oracle's. Prints JSON lines and a markdown table.

    .venv/bin/python scripts/baselines_table.py out/baselines [--radio rssi|uwb]
"""

from __future__ import annotations

import argparse
import json
from collections import defaultdict
from pathlib import Path

from sitl_harness.batch.report import collision_rate, z_test
from sitl_harness.batch.store import ResultStore

NAMES = {  # radio -> column -> variant
    "rssi": {"paper": "paper", "default": "default", "orca": "orca", "oracle": "oracle"},
    "uwb": {"paper": "paper_uwb", "default": "default_uwb", "orca": "orca_uwb", "oracle": "oracle"},
}


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("dir", type=Path)
    ap.add_argument("--radio", choices=sorted(NAMES), default="rssi")
    args = ap.parse_args(argv)
    store = ResultStore(args.dir, create=False)
    try:
        rows = store.rows()
    finally:
        store.close()
    cells: dict[tuple[str, int, int], dict[int, dict]] = defaultdict(dict)
    for r in rows:
        cells[(r["variant"], r["config"], r["team_size"])][r["run"]] = r
    names = NAMES[args.radio]
    keys = sorted({(c, m) for (_, c, m) in cells})
    table = []
    for config, team in keys:
        got = {col: cells.get((v, config, team), {}) for col, v in names.items()}
        if not all(got.values()):
            continue
        runs = sorted(set.intersection(*(set(g) for g in got.values())))  # the same seeds
        ft = {col: [got[col][i]["flight_time_s"] for i in runs] for col in got}
        hit = {col: [bool(got[col][i]["collided"]) for i in runs] for col in got}
        rate = {col: collision_rate(ft[col], hit[col]) for col in got}
        row = {
            "config": config, "team_size": team, "runs": len(runs), "radio": args.radio,
            **{f"{col}_flight_s": sum(ft[col]) / len(runs) for col in got},
            **{f"{col}_per_hour": rate[col].per_hour for col in got},
            **{f"{col}_per_hour_95": [rate[col].lo, rate[col].hi] for col in got},
            "z_p_default_vs_paper": z_test(ft["default"], ft["paper"]),
            "z_p_default_vs_orca": z_test(ft["default"], ft["orca"]),
        }  # fmt: skip
        table.append(row)
        print(json.dumps(row))
    print(
        f"\n{args.radio}: mean flight time s / collisions per hour; p: z-test of the default's "
        "flight time against the paper's method and ORCA (same seeds)\n"
        "| config | MAVs | runs | paper | default | ORCA | oracle | p vs paper | p vs ORCA |\n"
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    )
    for r in table:
        cols = " | ".join(
            f"{r[f'{c}_flight_s']:.0f} / {r[f'{c}_per_hour']:.3g}"
            for c in ("paper", "default", "orca", "oracle")
        )
        ps = " | ".join(
            "-" if zp[1] is None else f"{'-' if (zp[0] or 0) < 0 else '+'}{zp[1]:.2g}"
            for zp in (r["z_p_default_vs_paper"], r["z_p_default_vs_orca"])
        )
        print(f"| {r['config']} | {r['team_size']} | {r['runs']} | {cols} | {ps} |")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
