"""A small sweep run end to end: stored with its points, plotted against its parameter."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from sitl_harness.batch.campaign import run_campaign
from sitl_harness.batch.campaign_file import load_campaign
from sitl_harness.batch.report import write_report
from sitl_harness.batch.store import ResultStore
from sitl_harness.batch.sweep_plot import mean_interval, sweep_lines

SMALL = """
[campaign]
name = "small_sweep"
seed = 3
runs = 3
team_sizes = [2]
[[configs]]
id = 1
arena_side_m = 2.0
diameter_m = 0.3
[defaults]
sim = { duration_s = 6.0 }
[variants.avoidance]
optional = true
[sweeps.s]
description = "noise x team"
base = "avoidance"
grid = { "channel.rssi_noise_db" = [1.0, 8.0], team_size = [2, 3] }
"""


def test_a_sweep_is_stored_summarised_and_plotted(tmp_path: Path):
    path = tmp_path / "small.toml"
    path.write_text(SMALL)
    out = tmp_path / "out"
    res = run_campaign(load_campaign(path), out, jobs=1, quiet=True)
    assert res["simulated"] == 2 * 2 * 3
    store = ResultStore(out, create=False)
    try:
        rows, meta = store.rows(), store.meta("sweeps")
    finally:
        store.close()
    assert meta["s"]["keys"] == ["channel.rssi_noise_db", "team_size"]
    lines = sweep_lines(rows, meta["s"])
    ft = {ln.label: ln for ln in lines if ln.metric == "flight_time_s"}
    assert set(ft) == {"team_size=2", "team_size=3"}
    for team, line in ((2, ft["team_size=2"]), (3, ft["team_size=3"])):
        assert line.x == (1.0, 8.0) and line.runs == (3, 3)
        for x, mean, hi in zip(line.x, line.mean, line.hi, strict=True):
            name = f"s[channel.rssi_noise_db={x:g}]"
            sample = [r["flight_time_s"] for r in rows if (r["variant"], r["team_size"]) ==
                      (name, team)]  # fmt: skip
            assert mean == np.mean(sample)
            assert math.isclose(hi - mean, 1.96 * np.std(sample, ddof=1) / math.sqrt(3))
    write_report(out, quiet=True)
    assert (out / "sweep_s.png").stat().st_size > 10_000
    assert len(json.loads((out / "summary.json").read_text())) == 4


def test_collided_share_interval_stays_inside_zero_and_one():
    for k in range(0, 9):
        mean, lo, hi = mean_interval([1.0] * k + [0.0] * (8 - k), binary=True)
        assert mean == k / 8 and 0.0 <= lo <= mean <= hi <= 1.0
    mean, lo, hi = mean_interval([10.0, 20.0], binary=False)
    assert (mean, hi - mean) == (15.0, 1.96 * np.std([10.0, 20.0], ddof=1) / math.sqrt(2))
