import math

import numpy as np
import pytest

from companion.core.task import Arena
from companion.core.types import Rule
from ground.metrics import (
    airspace_density,
    convergence_time_s,
    coverage,
    coverage_cells,
    estimate_errors,
    find_collisions,
    rule_counts,
    run_metrics,
    segment_min_distance_m,
    square_arena,
    true_rel_body_m,
)

ARENA = square_arena(2.0, (-1.0, -1.0))  # [-1, 1] x [-1, 1]


def test_density_of_eq_15():
    assert airspace_density(2, 0.5, 4.0) == pytest.approx(2 * math.pi * 0.25**2 / 16)
    assert airspace_density(3, 0.1, 1.0) == pytest.approx(3 * math.pi * 0.0025)


def test_coverage_of_a_known_path():
    # one drone flies straight along the middle of a 2 m arena: one row of 10 cells of 0.2 m
    t = np.linspace(0, 1, 3)
    pos = np.stack([np.full(3, 0.1), np.linspace(-0.99, 0.99, 3)], axis=-1)[:, None, :]
    grid = coverage_cells(pos, ARENA)
    assert grid.shape == (10, 10)
    assert grid[5].all() and grid.sum() == 10  # sparse samples, but the segment is filled in
    assert coverage(pos, ARENA) == pytest.approx(0.1)
    # two drones on two different rows, one of them partly outside the arena (ignored)
    pos2 = np.concatenate([pos, pos + [[-0.4, 0.5]]], axis=1)
    assert coverage(pos2, ARENA) == pytest.approx((10 + 8) / 100)  # east -0.49..1.0: 8 cells
    assert t.size == pos.shape[0]


def test_segment_min_distance_catches_a_pass_through():
    assert segment_min_distance_m([-1.0, 0.1], [1.0, 0.1]) == pytest.approx(0.1)
    assert segment_min_distance_m([1.0, 1.0], [2.0, 2.0]) == pytest.approx(math.sqrt(2))
    assert segment_min_distance_m([3.0, 4.0], [3.0, 4.0]) == pytest.approx(5.0)


def test_collisions_time_place_and_border():
    t = np.arange(5) * 0.5
    a = np.stack([np.linspace(-0.8, 0.8, 5), np.full(5, 0.8)], axis=-1)  # flies along a border
    b = np.stack([np.linspace(0.8, -0.8, 5), np.full(5, 0.7)], axis=-1)  # head-on, 0.1 m aside
    c = np.stack([np.zeros(5), np.full(5, -0.5)], axis=-1)  # far away, still
    pos = np.stack([a, b, c], axis=1)
    events = find_collisions(t, pos, 0.3, ARENA)
    assert len(events) == 1
    ev = events[0]
    # closing at 1.6 m/s from 0.8 m apart (north) at t=0.5: centres 0.3 m apart at t=0.9
    # (0.1 m east offset: north gap sqrt(0.3^2-0.1^2)), found between samples
    assert ev["pair"] == [0, 1]
    assert ev["t_s"] == pytest.approx(0.5 + (0.8 - math.sqrt(0.08)) / 1.6)
    assert ev["near_border"] is True and ev["east_m"] == pytest.approx(0.75)
    assert ev["north_m"] == pytest.approx(0.0, abs=1e-12)
    m = run_metrics(t, pos, np.zeros((5, 3)), 0.3, ARENA)
    assert m["collided"] and m["flight_time_s"] == pytest.approx(ev["t_s"])
    far = run_metrics(t, pos, np.zeros((5, 3)), 0.09, ARENA)
    assert not far["collided"] and far["flight_time_s"] == pytest.approx(2.0)


def test_contact_counted_once_until_separation():
    t = np.arange(6.0)
    gap = np.array([1.0, 0.1, 0.1, 1.0, 1.0, 0.1, 0.3])
    pos = np.stack([np.zeros((7, 2)), np.stack([gap, np.zeros(7)], axis=-1)], axis=1)
    t = np.arange(7.0)
    events = find_collisions(t, pos, 0.2, square_arena(10.0, (-5.0, -5.0)))
    # contact reached 0.2 m: at t = 0 + 0.8/0.9 and t = 4 + 0.8/0.9; one event each
    assert [e["t_s"] for e in events] == pytest.approx([0.8 / 0.9, 4 + 0.8 / 0.9])
    assert find_collisions(t, pos + 0.0, 0.05, square_arena(10.0, (-5.0, -5.0))) == []


def test_true_relative_position_and_errors_in_body_frame():
    pos = np.array([[[0.0, 0.0], [1.0, 0.0]]])  # drone 1 is 1 m north of drone 0
    yaw = np.array([[math.pi / 2, 0.0]])  # drone 0 faces east: drone 1 is on its left
    rel = true_rel_body_m(pos, yaw)
    assert rel[0, 0, 1] == pytest.approx([0.0, -1.0], abs=1e-12)
    assert rel[0, 1, 0] == pytest.approx([-1.0, 0.0], abs=1e-12)
    est = rel.copy()
    est[0, 0, 1] = [0.0, -2.0]  # right bearing, range 1 m too long
    est[0, 1, 0] = [0.0, 1.0]  # right range, bearing off by -pi/2
    r_err, b_err = estimate_errors(pos, yaw, est)
    assert r_err[0, 0, 1] == pytest.approx(1.0) and b_err[0, 0, 1] == pytest.approx(0.0)
    assert r_err[0, 1, 0] == pytest.approx(0.0, abs=1e-12)
    assert b_err[0, 1, 0] == pytest.approx(-math.pi / 2)


def test_convergence_time():
    t = np.arange(0, 10, 0.5)
    err = np.where(t < 4.0, 1.0, 0.1)
    err[t == 2.0] = 0.1  # a brief good sample does not count
    assert convergence_time_s(t, err, hold_s=3.0) == pytest.approx(4.0)
    assert math.isnan(convergence_time_s(t, np.ones_like(t)))
    assert convergence_time_s(t, np.zeros_like(t), valid=t >= 1.0) == pytest.approx(1.0)


def test_pair_metrics_and_rule_counts_in_run_metrics():
    rng = np.random.default_rng(0)
    t = np.arange(50) * 0.1
    pos = rng.uniform(-0.9, 0.9, size=(50, 2, 2))
    yaw = rng.uniform(-3, 3, size=(50, 2))
    est = true_rel_body_m(pos, yaw) * 1.1  # 10 % too far, right bearing
    valid = np.ones((50, 2, 2), dtype=bool)
    valid[:10] = False
    rules = np.full((50, 2), Rule.NONE)
    rules[5:8, 0] = Rule.M2
    rules[9, 1] = Rule.M1
    m = run_metrics(t, pos, yaw, 0.0, ARENA, est, valid, rules, with_series=True)
    assert [(p["rx"], p["tx"]) for p in m["pairs"]] == [(0, 1), (1, 0)]
    d = np.linalg.norm(pos[10:, 1] - pos[10:, 0], axis=-1)
    assert m["pairs"][0]["range_rmse_m"] == pytest.approx(np.sqrt(np.mean((0.1 * d) ** 2)))
    assert m["pairs"][0]["samples"] == 40 and m["bearing_rmse_rad"] == pytest.approx(0, abs=1e-9)
    assert m["pairs"][1]["convergence_time_s"] == pytest.approx(1.0)
    assert np.isnan(m["pairs"][0]["range_err_m"][0]) and len(m["pairs"][0]["bearing_err_rad"]) == 50
    assert m["rule_counts"] == {"NONE": 96, "M1": 1, "M2": 3, "FALLBACK": 0}
    assert rule_counts([[3, 3]])["FALLBACK"] == 2


def test_left_arena_and_bad_shapes():
    pos = np.array([[[0.0, 0.0]], [[1.5, 0.0]]])
    assert run_metrics([0.0, 1.0], pos, np.zeros((2, 1)), 0.1, ARENA)["left_arena"]
    with pytest.raises(ValueError, match="pos_ne_m"):
        run_metrics([0.0], pos, np.zeros((2, 1)), 0.1, ARENA)
    assert square_arena(4.0).centre_ne_m == pytest.approx([2.0, 2.0])
    assert square_arena(4.0).border_distance_m([[1.0, 0.5], [5.0, 2.0]]) == pytest.approx([0.5, -1])
    with pytest.raises(ValueError, match="side_m"):
        square_arena(0.0)
    # the metrics' arena is the core's (what the Brain flies in), its corner and its borders
    assert square_arena(4.0, (1.0, 2.0)) == Arena.square(4.0, (1.0, 2.0))
    assert ARENA.south_west_ne_m == (-1.0, -1.0) and ARENA.side_m == 2.0
