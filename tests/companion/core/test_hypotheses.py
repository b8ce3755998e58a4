"""Several position hypotheses per neighbour: each a paper EKF, weighed by how its ranges fit."""

import dataclasses
import math

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from companion.core import ekf
from companion.core.brain import Brain, BrainParams
from companion.core.models import RssiModel, UwbRangeModel
from companion.core.state import N_STATE, X, Y
from companion.core.task import Arena, TaskParams
from companion.core.types import NeighbourMessage, OwnState, Reception
from sitl_harness.batch.simulator import Cell, SimParams, simulate
from sitl_harness.channel import ChannelParams

ARENA = Arena.square(4.0)


@pytest.mark.parametrize("model", [UwbRangeModel(), RssiModel()], ids=["uwb", "rssi"])
def test_log_likelihood_equals_filterpy(model):
    rng = np.random.default_rng(4)
    n = 6
    x = rng.normal(scale=1.5, size=(n, N_STATE))
    a = rng.normal(size=(n, N_STATE, N_STATE))
    P = a @ np.swapaxes(a, 1, 2) / N_STATE + 0.1 * np.eye(N_STATE)
    z = model.function(x) + rng.normal(scale=0.5, size=(n, 1))
    valid = np.array([True, True, False, True, True, True])
    ll = ekf.log_likelihood(x, P, ekf.Observation(model, z, valid))
    for i in range(n):
        kf = ExtendedKalmanFilter(N_STATE, 1)
        kf.x, kf.P = x[i][:, None].copy(), P[i].copy()
        kf.update(
            z[i][:, None],
            lambda s: model.jacobian(s[:, 0]),
            lambda s: model.function(s[:, 0])[:, None],
            R=np.diag(model.noise_var),
        )
        expected = kf.log_likelihood if valid[i] else 0.0
        assert ll[i] == pytest.approx(expected, rel=1e-9, abs=1e-12)


def _rx(seq, t_s, range_m):
    return Reception(NeighbourMessage(2, seq, -0.3, 0.1, 0.0, 1.0), t_s, None, range_m)


def test_each_hypothesis_is_the_paper_filter_from_its_turned_start_and_the_best_is_used():
    k_hyp = 3
    params = BrainParams(task=TaskParams(arena=ARENA), init_guess="one_metre", hypotheses=k_hyp)
    brain = Brain(params, own_id=1)
    m = params.models
    memory = params.hypothesis_memory_s
    z = m.own.measure([0.3, 0.0], [-0.3, 0.1], 0.0, 0.0, 1.0, 1.0)
    own = OwnState(0.0, 0.3, 0.0, 0.0, 1.0, 1.0, 1.0)
    times, ranges = [0.1, 0.3, 0.5, 0.8, 1.0], [2.0, 1.9, 1.85, 1.7, 1.6]
    xs = Ps = None
    score = np.zeros(k_hyp)
    for seq, (t, r) in enumerate(zip(times, ranges, strict=True), start=1):
        _, diag = brain.step(t + 0.01, dataclasses.replace(own, t_s=t), [_rx(seq, t, r)])
        obs_range = ekf.Observation(m.uwb, [[r]] * k_hyp)
        if xs is None:
            xs, Ps = ekf.initial_state(np.tile(z, (k_hyp, 1)), m.own)
            turn = 2 * np.pi * np.arange(k_hyp) / k_hyp
            px, py = xs[:, X].copy(), xs[:, Y].copy()
            xs[:, X], xs[:, Y] = (
                np.cos(turn) * px - np.sin(turn) * py,
                np.sin(turn) * px + np.cos(turn) * py,
            )
            fade = 0.0
        else:
            dt = t - times[seq - 2]
            xs, Ps = ekf.predict(xs, Ps, dt, m.process)
            fade = math.exp(-dt / memory)
        score = score * fade + ekf.log_likelihood(xs, Ps, obs_range)
        upd = ekf.update(xs, Ps, [ekf.Observation(m.own, np.tile(z, (k_hyp, 1))), obs_range])
        xs, Ps = upd.x, upd.P
        slot = diag.neighbours[0].slot
        assert brain.state.hx[slot] == pytest.approx(xs, abs=1e-12)
        assert brain.state.hP[slot] == pytest.approx(Ps, abs=1e-12)
        assert brain.state.hll[slot] == pytest.approx(score, abs=1e-9)
        best = int(np.argmax(score))
        assert diag.neighbours[0].x == pytest.approx(xs[best], abs=1e-12)
        assert diag.neighbours[0].P == pytest.approx(Ps[best], abs=1e-12)


def test_hypotheses_start_spread_around_the_flight_direction_at_the_measured_range():
    params = BrainParams(task=TaskParams(arena=ARENA), hypotheses=4)
    brain = Brain(params, own_id=1)
    own = OwnState(0.0, 0.5, 0.0, 0.0, 1.0, 1.0, 1.0)  # at (1, 1) m, heading north
    _, diag = brain.step(0.0, own, [_rx(1, 0.0, 2.0)])
    pos = brain.state.hx[diag.neighbours[0].slot][:, [X, Y]]
    bearings = np.sort(np.mod(np.arctan2(pos[:, 1], pos[:, 0]), 2 * np.pi))
    assert np.diff(bearings) == pytest.approx([np.pi / 2] * 3, abs=0.05)
    # the paper's guess is one of them: the flight direction, first towards the arena centre
    assert bearings[0] == pytest.approx(np.pi / 4, abs=0.05)
    assert np.hypot(pos[:, 0], pos[:, 1]) == pytest.approx([2.0] * 4, abs=0.1)
    assert BrainParams().hypotheses == 1 and Brain(BrainParams(), 1).state.hx is None


def test_bad_hypothesis_settings_are_refused():
    for bad in (0, 17, 2.5):
        with pytest.raises(ValueError, match="hypotheses must be an integer"):
            BrainParams(hypotheses=bad)
    with pytest.raises(ValueError, match="hypothesis_memory_s"):
        BrainParams(hypotheses=4, hypothesis_memory_s=0.0)


@pytest.mark.parametrize(
    ("measure", "max_collided_k8", "min_collided_k1"), [("uwb", 5, 12), ("rssi", 12, 15)]
)
def test_eight_hypotheses_avoid_far_more_collisions_in_the_room_task(
    measure, max_collided_k8, min_collided_k1
):
    # 3 MAVs of 0.5 m from three corners of a 4 m arena (the paper's config 11), 40 s, 30 seeds:
    # most collisions of the paper's filter happen in the first seconds, while every bearing is
    # still a guess (measured: UWB 20 -> 1 of 30 runs collided, RSSI 20 -> 6)
    collided = {}
    bearing = {}
    for k in (1, 8):
        cell = Cell(
            arena_side_m=4.0, diameter_m=0.5, team_size=3, sim=SimParams(duration_s=40.0),
            channel=ChannelParams(measure=measure), brain={"method": "paper", "hypotheses": k},
        )  # fmt: skip
        runs = simulate(cell, list(range(30)))
        collided[k] = sum(m["collided"] for m in runs)
        bearing[k] = float(np.nanmean([m["bearing_rmse_rad"] for m in runs]))
    assert collided[8] <= max_collided_k8 and collided[1] >= min_collided_k1, collided
    if measure == "uwb":
        assert bearing[8] < 0.75 * bearing[1], bearing
