"""The oracle decider: the Brain's decision rule with perfect relative positions and velocities."""

import numpy as np
import pytest

from sitl_harness.batch.oracle import OracleDecider
from sitl_harness.batch.simulator import Cell, SimParams, simulate

# the paper's config 11 (4 m arena, 0.5 m MAVs), 3 MAVs, start yaws 0, 1, 2 rad
CONFIG_11 = dict(arena_side_m=4.0, diameter_m=0.5, team_size=3)
SIM = SimParams(duration_s=60.0, yaw_rad=(0.0, 1.0, 2.0))
SEEDS = list(range(101, 107))


@pytest.mark.parametrize("brain", [{}, {"task": {"policy": "orca"}}], ids=["cones", "orca"])
def test_oracle_with_three_drones_never_collides(brain):
    cell = Cell(**CONFIG_11, sim=SIM, brain=brain)
    runs = simulate(cell, SEEDS, decider_factory=OracleDecider)
    assert not any(m["collided"] for m in runs)
    assert all(m["flight_time_s"] == 60.0 for m in runs)
    # and the rule acts: drones do get in each other's way
    assert sum(m["rule_counts"]["M2"] for m in runs) > 100


def test_the_same_rule_on_estimates_collides_where_the_oracle_does_not():
    # the paper's filter (RSSI, one hypothesis) in the same cell: collisions are the estimate's
    cell = Cell(**CONFIG_11, sim=SIM, brain={"method": "paper"})
    assert sum(m["collided"] for m in simulate(cell, SEEDS)) >= 2


def test_oracle_estimates_are_the_truth_in_the_measured_frame():
    sim = SimParams(duration_s=3.0, yaw_rad=(0.0, 1.0, 2.0), sigma_psi_rad=0.0)
    cell = Cell(**CONFIG_11, sim=sim)
    (m,) = simulate(cell, [5], decider_factory=OracleDecider, with_series=True)
    # with exact yaws the estimate is exact (recorded as float32): no range or bearing error
    assert m["range_rmse_m"] == pytest.approx(0.0, abs=1e-6)
    assert m["bearing_rmse_rad"] == pytest.approx(0.0, abs=1e-6)
    assert np.isfinite(m["range_rmse_m"])


ORACLE_CAMPAIGN = """
[campaign]
name = "oracle_check"
seed = 3
runs = 3
team_sizes = [3]
[[configs]]
id = 11
arena_side_m = 4.0
diameter_m = 0.5
[defaults]
sim = { duration_s = 20.0, yaw_rad = [0.0, 1.0, 2.0] }
[variants.estimates]
[variants.oracle]
decider = "oracle"
"""


def test_a_campaign_variant_can_be_the_oracle(tmp_path):
    """`decider = "oracle"` in a variant: its runs are the oracle's, stored like any other; a
    Brain cell's stored parameters carry no decider key (earlier campaigns resume unchanged)."""
    import json
    import sqlite3

    from sitl_harness.batch.campaign import run_campaign
    from sitl_harness.batch.campaign_file import load_campaign
    from sitl_harness.batch.simulator import resolved

    path = tmp_path / "oracle.toml"
    path.write_text(ORACLE_CAMPAIGN)
    campaign = load_campaign(path)
    cells = {t.variant: t for t in campaign.tasks}
    assert cells["oracle"].cell.decider == "oracle" and cells["estimates"].cell.decider == "brain"
    assert "decider" not in resolved(cells["estimates"].cell)
    run_campaign(campaign, tmp_path / "out", jobs=1, quiet=True)
    task = cells["oracle"]
    expected = simulate(task.cell, list(task.seeds), decider_factory=OracleDecider)
    with sqlite3.connect(tmp_path / "out" / "results.sqlite") as db:
        cols = [r[1] for r in db.execute("PRAGMA table_info(runs)")]
        rows = [dict(zip(cols, r, strict=True)) for r in db.execute("SELECT * FROM runs")]
    oracle_rows = sorted((r for r in rows if r["variant"] == "oracle"), key=lambda r: r["run"])
    assert [r["flight_time_s"] for r in oracle_rows] == [m["flight_time_s"] for m in expected]
    assert [r["range_rmse_m"] for r in oracle_rows] == pytest.approx(
        [m["range_rmse_m"] for m in expected], abs=1e-9
    )
    assert all(json.loads(r["params"])["decider"] == "oracle" for r in oracle_rows)


def test_the_oracle_knows_exactly_so_uncertainty_margins_change_nothing():
    """Perfect knowledge has no covariance: the default's uncertainty-aware cones are the plain
    cones in the oracle (the same flights), and the oracle flying the default never collides."""
    plain = {"cones": {"uncertainty_sigmas": 0.0}}
    sim = SimParams(duration_s=30.0, yaw_rad=(0.0, 1.0, 2.0))
    runs = [
        simulate(Cell(**CONFIG_11, sim=sim, brain=b), SEEDS[:3], decider_factory=OracleDecider)
        for b in ({}, plain)
    ]
    assert [m["flight_time_s"] for m in runs[0]] == [m["flight_time_s"] for m in runs[1]]
    assert [m["coverage"] for m in runs[0]] == [m["coverage"] for m in runs[1]]
    assert not any(m["collided"] for m in runs[0])
