import json
import math

import numpy as np
import pytest

from sitl_harness.batch.simulator import (
    Cell,
    SimParams,
    brain_params,
    cell_from_resolved,
    resolved,
    simulate,
)
from sitl_harness.channel import ChannelParams
from sitl_harness.errors import ParameterError

ROOMY = dict(arena_side_m=4.0, diameter_m=0.1, team_size=2)


def _dump(m):
    return json.dumps(m, sort_keys=True)


def test_same_seed_same_result_whatever_the_batch():
    cell = Cell(2.0, 0.3, 3, sim=SimParams(duration_s=15.0))
    a = simulate(cell, [11, 12, 13])
    b = simulate(cell, [12])
    c = simulate(cell, [11, 12, 13])
    assert [_dump(x) for x in a] == [_dump(x) for x in c]  # bit for bit, floats in full
    assert _dump(a[1]) == _dump(b[0])  # independent of the other runs in the batch
    assert a[0]["seed"] == 11 and _dump(a[0]) != _dump(a[1])


def test_without_avoidance_the_drones_collide_early_at_the_centre():
    cell = Cell(**ROOMY, avoidance=False, sim=SimParams(duration_s=60.0))
    runs = simulate(cell, [1, 2, 3])
    # from opposite corners (inset 0.25 m) at 0.5 m/s: 3.5*sqrt(2)/2 m each minus 0.05 m
    expected = (3.5 * math.sqrt(2) - 0.1) / 2 / 0.5
    for m in runs:
        assert m["collided"] and m["flight_time_s"] == pytest.approx(expected, abs=0.05)
        c = m["collisions"][0]
        assert (c["north_m"], c["east_m"]) == pytest.approx((2.0, 2.0), abs=0.05)
        assert not c["near_border"] and "range_rmse_m" not in m
        assert m["rule_counts"]["M2"] == 0
        # one decision per drone per tick before the collision
        assert sum(m["rule_counts"].values()) == 2 * round(m["sim_time_s"] / 0.1)


def test_avoidance_lasts_much_longer_in_a_roomy_configuration():
    seeds = list(range(6))
    sim = SimParams(duration_s=90.0)
    with_av = simulate(Cell(**ROOMY, sim=sim), seeds)
    without = simulate(Cell(**ROOMY, avoidance=False, sim=sim), seeds)
    ft_av = np.mean([m["flight_time_s"] for m in with_av])
    ft_no = np.mean([m["flight_time_s"] for m in without])
    assert ft_av > 8 * ft_no, (ft_av, ft_no)
    assert sum(m["rule_counts"]["M2"] for m in with_av) > 0  # the cones did the work
    for m in with_av:
        assert len(m["pairs"]) == 2 and all(p["samples"] > 0 for p in m["pairs"])
        # the paper's RSSI filter: 0.6-1.0 m here; guessing 2 m without measuring gives 1.2-1.6
        assert 0 < m["range_rmse_m"] < 1.1 and m["coverage"] > ft_no / 100
    assert np.mean([m["coverage"] for m in with_av]) > 2 * np.mean([m["coverage"] for m in without])
    assert np.mean([m["range_rmse_m"] for m in with_av]) < 0.95


def test_messages_delay_loss_and_heading():
    sim = SimParams(duration_s=6.0, yaw_rad=(0.5, -2.0), yaw_rate_radps=(0.1,))
    delayed = Cell(**ROOMY, sim=sim, channel=ChannelParams(delay_s=0.25))
    m = simulate(delayed, [5], with_series=True)[0]
    assert m["yaw_rad"][10] == pytest.approx([0.5 + 0.1, -2.0 + 0.1])
    first = [np.flatnonzero(~np.isnan(p["range_err_m"]))[0] for p in m["pairs"]]
    # drone 0 sends on even ticks, drone 1 on odd ticks; 0.25 s delay -> delivered 3 ticks later
    assert sorted(first) == [3, 4]
    deaf = Cell(**ROOMY, sim=sim, channel=ChannelParams(loss_prob=1.0))
    m = simulate(deaf, [5])[0]
    assert all(p["samples"] == 0 for p in m["pairs"]) and m["rule_counts"]["M2"] == 0


def test_resolved_parameters_round_trip_and_brain_overrides():
    cell = Cell(3.0, 0.5, 2, brain={"task": {"policy": "combined"}, "cones": {"kappa_alpha": 2}})
    params = json.loads(json.dumps(resolved(cell)))
    assert cell_from_resolved(params) == cell
    bp = brain_params(cell)
    assert bp.task.policy == "combined" and bp.cones.kappa_alpha == 2
    assert bp.cones.radius_m == 0.25 and bp.task.arena.side_m == pytest.approx(3.0)
    with pytest.raises(ParameterError, match="colour"):
        brain_params(Cell(3.0, 0.5, 2, brain={"cones": {"colour": 1}}))
    with pytest.raises(ParameterError, match="policy"):
        brain_params(Cell(3.0, 0.5, 2, brain={"task": {"policy": "reckless"}}))


@pytest.mark.parametrize(
    "kwargs, name",
    [
        ({"control_dt_s": 0.0}, "control_dt_s"),
        ({"message_period_s": 0.15}, "message_period_s"),
        ({"sigma_v_mps": -1.0}, "sigma_v_mps"),
        ({"yaw_rad": ()}, "yaw_rad"),
    ],
)
def test_bad_sim_parameters_are_named(kwargs, name):
    with pytest.raises(ParameterError, match=name):
        SimParams(**kwargs)


def test_bad_cells_refused():
    with pytest.raises(ParameterError, match="team_size"):
        Cell(4.0, 0.1, 33)
    with pytest.raises(ParameterError, match="do not fit"):
        Cell(2.0, 0.5, 12)  # 12 starts 0.5 m apart on a 2 m arena's border
    with pytest.raises(ParameterError, match="arena_side_m"):
        Cell(0.4, 0.1, 2)


# Recorded with the simulator before the ArduPilot-fitted dynamics existed (commit 7673f65):
# (seed, flight time, bearing RMSE, decisions) for config 11 with 3 MAVs and a 2 m arena of
# 0.3 m MAVs with 2, 60 s. `dynamics = "paper"` must give them bit for bit (rounded to 1e-9 for
# printing only) with `method = "paper"`, and configs/campaigns/paper.toml must choose both.
PAPER_GOLDEN = {
    (4.0, 0.5, 3): [
        (1, 60.0, 0.872102512, 1803),
        (2, 30.886085846, 0.871387495, 927),
        (3, 9.956965638, 1.114128814, 300),
        (4, 12.98183779, 1.260310609, 390),
        (5, 60.0, 0.587296747, 1803),
        (6, 37.939266605, 0.772700734, 1140),
    ],
    (2.0, 0.3, 2): [
        (1, 5.421092312, 1.647948932, 110),
        (2, 60.0, 0.725712002, 1202),
        (3, 5.295752895, 1.160298218, 106),
        (4, 32.327583884, 0.980244104, 648),
        (5, 60.0, 0.674198956, 1202),
        (6, 60.0, 0.573991075, 1202),
    ],
}


@pytest.mark.parametrize("key", list(PAPER_GOLDEN))
def test_paper_dynamics_reproduce_the_recorded_paper_runs(key):
    side, diameter, n = key
    sim = SimParams(duration_s=60.0, dynamics="paper")
    cell = Cell(side, diameter, n, sim=sim, brain={"method": "paper"})
    got = [
        (
            m["seed"],
            round(m["flight_time_s"], 9),
            round(m["bearing_rmse_rad"], 9),
            sum(m["rule_counts"].values()),
        )
        for m in simulate(cell, [1, 2, 3, 4, 5, 6])
    ]
    assert got == PAPER_GOLDEN[key]


def test_paper_campaign_flies_the_paper_dynamics_and_the_default_is_ardupilots():
    from pathlib import Path

    from sitl_harness.batch.campaign_file import load_campaign

    root = Path(__file__).resolve().parents[3]
    paper = load_campaign(root / "configs" / "campaigns" / "paper.toml")
    assert {t.cell.sim.dynamics for t in paper.tasks} == {"paper"}
    assert {t.cell.brain["method"] for t in paper.tasks} == {"paper"}
    assert SimParams().dynamics == "ardupilot"
    with pytest.raises(ParameterError, match="dynamics"):
        SimParams(dynamics="px5")


def test_teams_of_five_to_twelve_start_on_the_border_and_fly():
    # 12 MAVs of 0.5 m at config 11's density (8 m arena): no avoidance, the wall rule only, all
    # heading for the centre: they collide there, later than the 3-MAV corner start would
    cell = Cell(8.0, 0.5, 12, avoidance=False, sim=SimParams(duration_s=30.0))
    start = cell.start_positions_ne_m()
    assert start.shape == (12, 2)
    (m,) = simulate(cell, [3])
    assert m["collided"] and 2.0 < m["flight_time_s"] < 10.0
    flown = Cell(8.0, 0.5, 12, sim=SimParams(duration_s=5.0))
    (m,) = simulate(flown, [3], with_series=True)
    assert np.allclose(m["pos_ne_m"][0], start)
    assert len(m["pairs"]) == 12 * 11


def test_teams_campaign_keeps_the_papers_densities():
    from pathlib import Path

    from sitl_harness.batch.campaign_file import load_campaign

    root = Path(__file__).resolve().parents[3]
    teams = load_campaign(root / "configs" / "campaigns" / "teams.toml")
    cells = {(t.config, t.team_size): t.cell for t in teams.tasks if t.variant == "avoidance"}
    assert sorted({n for _, n in cells}) == [2, 3, 5, 8, 12]
    for (config, n), cell in cells.items():
        assert config % 100 == n  # each configuration holds only its own team size
        density = n * (cell.diameter_m / 2) ** 2 / cell.arena_side_m**2
        paper = 3 * (cell.diameter_m / 2) ** 2 / 4.0**2  # 3 MAVs in the paper's 4 m arena
        assert density == pytest.approx(paper, rel=1e-4)


def test_turning_campaign_pairs_every_rate_with_and_without_the_yaw_rate_model():
    from pathlib import Path

    from sitl_harness.batch.campaign_file import load_campaign

    root = Path(__file__).resolve().parents[3]
    turning = load_campaign(root / "configs" / "campaigns" / "turning.toml")
    cells = {t.variant: t.cell for t in turning.tasks}
    assert len(cells) == 8
    for name, cell in cells.items():
        base = cells[name.removesuffix("_yaw_rate")]
        assert cell.sim.yaw_rate_radps == base.sim.yaw_rate_radps
        assert brain_params(cell).yaw_rate_model == name.endswith("_yaw_rate")


def test_a_cells_method_defaults_to_swarmlink_and_paper_means_the_papers_params():
    from companion.core.brain import BrainParams
    from companion.core.cones import ConeParams
    from companion.core.methods import DEFAULT_METHOD, with_method
    from companion.core.task import Arena, TaskParams

    base = BrainParams(
        cones=ConeParams(radius_m=0.25), task=TaskParams(arena=Arena.square(3.0)), n_slots=2
    )
    assert brain_params(Cell(3.0, 0.5, 2, brain={"method": "paper"})) == base
    assert brain_params(Cell(3.0, 0.5, 2)) == with_method(base, DEFAULT_METHOD)
    assert brain_params(Cell(3.0, 0.5, 2)) != base
    # explicit keys go over the method
    assert brain_params(Cell(3.0, 0.5, 2, brain={"hypotheses": 3})).hypotheses == 3
    with pytest.raises(ParameterError, match="unknown method 'orca'.*known: paper"):
        brain_params(Cell(3.0, 0.5, 2, brain={"method": "orca"}))
