"""The posterior Cramer-Rao bound: closed forms in linear cases, and below the filters' errors."""

import numpy as np
import pytest

from sitl_harness.batch.pcrb import information_recursion, information_step, run_bounds
from sitl_harness.batch.simulator import Cell, SimParams, simulate
from sitl_harness.channel import ChannelParams


def test_static_linear_state_gains_one_measurement_of_information_per_step():
    # x constant (F = I, Q = 0), z = H x + v: J_k = J0 + k H^T R^-1 H exactly
    rng = np.random.default_rng(1)
    n, m, T = 3, 2, 12
    H = rng.normal(size=(m, n))
    R = np.diag([0.5, 2.0])
    J0 = np.diag([0.1, 0.2, 0.3])
    Js = information_recursion(
        J0, np.broadcast_to(np.eye(n), (T, n, n)), np.zeros((n, n)),
        np.broadcast_to(H, (T, m, n)), R, np.ones(T, bool),
    )  # fmt: skip
    for k in range(T + 1):
        assert Js[k] == pytest.approx(J0 + k * H.T @ np.linalg.inv(R) @ H, rel=1e-9)


def test_scalar_random_walk_reaches_the_riccati_steady_state():
    # x_{k+1} = x_k + w (var q), z = x + v (var r): the steady prediction variance p solves
    # p = q + p r / (p + r), i.e. p = (q + sqrt(q^2 + 4 q r)) / 2, and J = 1 / p + 1 / r
    q, r = 0.3, 2.0
    J = np.array([[1e-3]])
    for _ in range(200):
        J = information_step(J, np.eye(1), np.array([[q]]), np.eye(1), np.array([[r]]))
    p = (q + np.sqrt(q * q + 4 * q * r)) / 2
    assert J[0, 0] == pytest.approx(1 / p + 1 / r, rel=1e-12)
    # without measurements the information only decays
    J2 = information_step(J, np.eye(1), np.array([[q]]), None, None)
    assert J2[0, 0] == pytest.approx(1 / (1 / J[0, 0] + q), rel=1e-12)


@pytest.mark.parametrize("measure", ["uwb", "rssi"])
def test_bound_is_below_every_filters_error(measure):
    # 2 MAVs of 0.1 m in a 4 m arena (the paper's config 4, no collisions to cut runs short),
    # the paper's filter: after 10 s its position RMSE over 6 seeds is above the bound, per pair
    sim = SimParams(duration_s=40.0, yaw_rad=(0.0, 1.0))
    cell = Cell(4.0, 0.1, 2, sim=sim, channel=ChannelParams(measure=measure, uwb_noise_m=0.1))
    runs = simulate(cell, list(range(1, 7)), with_series=True)
    errs, bounds = {}, {}
    for run in runs:
        for pair, (err, bound) in run_bounds(
            run, sim.height_m, sim.control_dt_s, sim.ticks_per_message, measure
        ).items():
            t = np.asarray(run["t_s"])
            late = (t > 10.0) & np.isfinite(err)
            errs.setdefault(pair, []).append(err[late])
            bounds.setdefault(pair, []).append(bound[late])
    for pair in errs:
        rmse = np.sqrt(np.mean(np.concatenate(errs[pair]) ** 2))
        bound = np.sqrt(np.mean(np.concatenate(bounds[pair]) ** 2))
        assert 0 < bound < rmse, (pair, bound, rmse)


SMALL_CAMPAIGN = """
[campaign]
name = "bound_check"
seed = 5
runs = 2
team_sizes = [2]
[[configs]]
id = 4
arena_side_m = 4.0
diameter_m = 0.1
[defaults]
sim = { duration_s = 15.0 }
brain = { method = "paper" }
[variants.rssi]
[variants.uwb]
channel = { measure = "uwb" }
"""


def test_campaign_report_adds_the_bound_ratio_of_every_cell(tmp_path):
    """`campaign report --pcrb N`: each cell with estimates gets RMSE/PCRB from its first N runs
    (re-flown from their stored seeds: the same as computing it directly), a column and a PNG."""
    import json

    from sitl_harness.batch.campaign import run_campaign
    from sitl_harness.batch.campaign_file import load_campaign
    from sitl_harness.batch.pcrb import cell_bound_ratio
    from sitl_harness.batch.report import _bound_ratios
    from swarmlink.cli import main

    path = tmp_path / "small.toml"
    path.write_text(SMALL_CAMPAIGN)
    campaign = load_campaign(path)
    out = tmp_path / "tiny"
    run_campaign(campaign, out, jobs=1, quiet=True)
    argv = ["campaign", "report", str(out), "--no-figures", "--pcrb", "1", "--pcrb-seconds", "15"]
    assert main([*argv, "--pcrb-after", "5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary) == 2 and all(s["pcrb_runs"] == 1 for s in summary)
    task = next(t for t in campaign.tasks if t.variant == "rssi")
    direct = cell_bound_ratio(task.cell, list(task.seeds[:1]), 15.0, 5.0)
    row = next(s for s in summary if s["variant"] == "rssi")
    assert row["pcrb_ratio"] == pytest.approx(direct.ratio, rel=1e-12)
    assert row["pcrb_ratio"] > 1.0  # the paper's EKF does not beat the bound on RSSI
    assert "RMSE/PCRB" in (out / "tables.txt").read_text()
    assert _bound_ratios(tmp_path, summary).stat().st_size > 10_000  # pcrb.png
    assert main([*argv, "--pcrb-after", "30"]) == 2  # nothing left to compare: refused
