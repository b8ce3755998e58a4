"""ORCA (companion.core.orca) against the RVO2 library's own implementation (pyrvo bindings)."""

import numpy as np
import pytest

from companion.core.orca import Lines, OrcaParams, feasible, new_velocity, orca_lines, solve

RADIUS_M = 0.25


def _scenario(rng, n, spread_m, overlap=False):
    pos = rng.uniform(0, spread_m, size=(n, 2))
    if overlap:
        pos[1] = pos[0] + rng.normal(scale=0.1, size=2)  # two agents already in contact
    vel = rng.normal(scale=0.8, size=(n, 2))
    pref = rng.normal(scale=1.2, size=(n, 2))
    return pos, vel, pref


def _ours(pos, vel, pref, params):
    """Our ORCA for every agent (neighbours in RVO2's order: nearest first); also whether each
    agent's half-planes left room (else the 3-D program's least-bad velocity)."""
    n = pos.shape[0]
    out = np.empty((n, 2))
    room = np.empty(n, dtype=bool)
    for i in range(n):
        others = [j for j in range(n) if j != i]
        others.sort(key=lambda j: float(np.sum((pos[j] - pos[i]) ** 2)))
        rel, ones = pos[others] - pos[i], np.ones((1, n - 1), bool)
        out[i] = new_velocity(
            rel[None], vel[i][None], vel[others][None], 2 * RADIUS_M, ones, pref[i][None], params
        )[0]
        lines = orca_lines(rel[None], vel[i][None], vel[others][None], 2 * RADIUS_M, ones, params)
        room[i] = feasible(lines, pref[i][None], params.max_speed_mps)[0]
    return out, room


def _rvo2(pyrvo, pos, vel, pref, params):
    sim = pyrvo.RVOSimulator(
        params.time_step_s, 1e3, 64, params.time_horizon_s, params.time_horizon_s,
        RADIUS_M, params.max_speed_mps,
    )  # fmt: skip
    ids = [sim.add_agent((float(p[0]), float(p[1]))) for p in pos]
    for a, v, w in zip(ids, vel, pref, strict=True):
        sim.set_agent_velocity(a, (float(v[0]), float(v[1])))
        sim.set_agent_pref_velocity(a, (float(w[0]), float(w[1])))
    sim.do_step()
    return np.array([sim.get_agent_velocity(a).to_tuple() for a in ids])


@pytest.mark.parametrize("n,spread,overlap", [(2, 3.0, False), (4, 2.5, False), (6, 2.0, False),
                                              (8, 1.8, False), (5, 2.0, True)])  # fmt: skip
def test_orca_velocities_equal_rvo2s(n, spread, overlap):
    # Where the half-planes leave room (the 2-D program) the velocities agree to RVO2's float32
    # precision. Where they do not (crowds, overlaps: the 3-D program) RVO2's float32 projections
    # are ill-conditioned now and then: its answer moves by up to 4 mm/s when the positions move
    # by 3e-7 m (ours by 1e-6 mm/s), so there the typical case must agree and none by > 1 cm/s.
    pyrvo = pytest.importorskip(
        "pyrvo", reason="pyrvo (RVO2's bindings: x86_64 wheels only) is not installed, so ORCA "
        "is not compared with RVO2 here",
    )  # fmt: skip
    params = OrcaParams(time_horizon_s=2.0, time_step_s=0.1, max_speed_mps=2.0)
    rng = np.random.default_rng(100 + n)
    err_2d, err_3d = [], []
    changed = 0
    for _ in range(40):
        pos, vel, pref = _scenario(rng, n, spread, overlap)
        ours, room = _ours(pos, vel, pref, params)
        theirs = _rvo2(pyrvo, pos, vel, pref, params)
        err = np.abs(ours - theirs).max(axis=-1)
        err_2d += err[room].tolist()
        err_3d += err[~room].tolist()
        changed += int((np.linalg.norm(ours - pref, axis=-1) > 1e-3).sum())
    assert len(err_2d) > 20 and max(err_2d) < 5e-5
    if err_3d:
        assert np.median(err_3d) < 5e-5 and max(err_3d) < 1e-2
    assert changed > 20  # the scenarios make ORCA act, not just pass the preference through
    if overlap or n >= 8:
        assert len(err_3d) > 20  # and the crowded ones exercise the 3-D program


def test_head_on_pair_passes_and_each_takes_half():
    params = OrcaParams(time_horizon_s=2.0, time_step_s=0.1, max_speed_mps=2.0)
    pos = np.array([[0.0, 0.0], [3.0, 0.0]])
    vel = np.array([[1.0, 0.0], [-1.0, 0.0]])
    out, _ = _ours(pos, vel, vel.copy(), params)
    assert out[0, 1] == pytest.approx(-out[1, 1], abs=1e-12)  # reciprocal: mirrored dodges
    assert abs(out[0, 1]) > 0.05
    # flown for a while, they pass without touching
    p, v = pos.copy(), vel.copy()
    closest = np.inf
    for _ in range(80):
        v, _ = _ours(p, v, vel, params)
        p = p + 0.1 * v
        closest = min(closest, float(np.linalg.norm(p[1] - p[0])))
    assert closest > 2 * RADIUS_M - 1e-9  # ORCA may graze (distance 2r), never overlap
    assert p[0, 0] > 3.0 and p[1, 0] < 0.0


def test_batched_equals_one_by_one_and_inactive_neighbours_are_ignored():
    params = OrcaParams()
    rng = np.random.default_rng(7)
    rel = rng.uniform(-2, 2, size=(3, 4, 5, 2))
    own = rng.normal(size=(3, 4, 2))
    other = rng.normal(size=(3, 4, 5, 2))
    active = rng.random((3, 4, 5)) < 0.7
    pref = rng.normal(size=(3, 4, 2))
    rel_nan = np.where(active[..., None], rel, np.nan)  # inactive slots may hold garbage
    batch = new_velocity(rel_nan, own, other, 0.5, active, pref, params)
    for i in range(3):
        for j in range(4):
            a = active[i, j]
            one = new_velocity(
                rel[i, j][a][None], own[i, j][None], other[i, j][a][None], 0.5,
                np.ones((1, int(a.sum())), bool), pref[i, j][None], params,
            )[0]  # fmt: skip
            assert batch[i, j] == pytest.approx(one, abs=1e-12)


def test_hard_lines_are_never_crossed():
    # a wall ahead (half-plane x <= 0 for the velocity: do not move forward) and a neighbour
    # coming from behind: ORCA may not push the drone forward, whatever the neighbour does
    params = OrcaParams()
    # admissible: left of the direction, det(d, v - p) >= 0; d = (0, 1) admits v_x <= 0
    hard = Lines(np.zeros((1, 1, 2)), np.array([[[0.0, 1.0]]]), np.ones((1, 1), bool))
    rng = np.random.default_rng(3)
    for _ in range(50):
        rel = rng.uniform(-1.5, 0.0, size=(1, 3, 2))
        other = rng.normal(size=(1, 3, 2)) + [2.0, 0.0]
        v = new_velocity(rel, [0.0, 0.0], other, 0.5, np.ones((1, 3), bool), [[1.0, 0.0]],
                         params, hard)  # fmt: skip
        assert v[0, 0] <= 1e-9
        assert np.linalg.norm(v[0]) <= params.max_speed_mps + 1e-9


def test_lines_and_solver_shapes():
    lines = orca_lines(np.array([[[2.0, 0.0]]]), [[1.0, 0.0]], np.zeros((1, 1, 2)), 0.5,
                       [[True]], OrcaParams())  # fmt: skip
    assert lines.point.shape == (1, 1, 2) and lines.valid.all()
    free = solve(Lines(np.zeros((2, 0, 2)), np.zeros((2, 0, 2)), np.zeros((2, 0), bool)),
                 [[3.0, 4.0], [0.1, 0.0]], 2.0)  # fmt: skip
    assert free == pytest.approx(np.array([[1.2, 1.6], [0.1, 0.0]]))
    with pytest.raises(ValueError):
        OrcaParams(time_horizon_s=0.0)
