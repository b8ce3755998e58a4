"""Uncertainty-aware cones: a neighbour whose estimate is spread across the line of sight gets a
wider cone (`ConeParams.uncertainty_sigmas`; 0 is the paper's eq. 12 exactly)."""

import dataclasses
import math

import numpy as np
import pytest

from companion.core import compiled
from companion.core.brain import (
    BrainParams,
    OwnArrays,
    decide_step,
    initial_state,
    select_backend,
)
from companion.core.cones import (
    ConeParams,
    build_cones,
    expansion_angle_rad,
    uncertainty_margin_m,
)
from companion.core.state import VX_I, VX_JRI, Z_I, Z_J, X, Y
from companion.core.task import Arena, TaskParams

R, EPS = 0.25, -0.22


def test_a_zero_margin_gives_the_papers_cones_exactly():
    rng = np.random.default_rng(3)
    rho = rng.uniform(0.05, 5.0, size=(4, 3))
    paper = expansion_angle_rad(rho, R, EPS, 1.3)
    assert np.array_equal(expansion_angle_rad(rho, R, EPS, 1.3, np.zeros((4, 3))), paper)
    pos = rng.normal(size=(4, 3, 2))
    vel = rng.normal(size=(4, 3, 2))
    act = rng.random((4, 3)) > 0.3
    a = build_cones(pos, vel, rho, act, R, EPS, 1.3)
    b = build_cones(pos, vel, rho, act, R, EPS, 1.3, margin_m=np.zeros((4, 3)))
    for x, y in zip(a, b, strict=True):
        assert np.array_equal(x, y)


def test_the_margin_is_the_sd_across_the_line_of_sight_for_a_diagonal_covariance():
    a, c = 0.09, 0.64  # var along x (forward) and y (right): SDs 0.3 and 0.8 m
    P = np.diag([a, c])
    # ahead: across is y; to the right: across is x; at 45 degrees: the mean of the two
    pos = np.array([[2.0, 0.0], [0.0, -1.5], [1.0, 1.0], [0.0, 0.0]])
    got = uncertainty_margin_m(pos, P, 2.0, 10.0)
    expected = [2 * 0.8, 2 * 0.3, 2 * math.sqrt(0.5 * (a + c)), 2 * 0.8]  # zero range: largest
    assert got == pytest.approx(expected, rel=1e-12)


def test_the_margin_matches_sampled_spread_for_a_correlated_covariance():
    rng = np.random.default_rng(5)
    L = np.array([[0.5, 0.0], [0.4, 0.3]])
    P = L @ L.T
    pos = np.array([1.2, -0.7])
    samples = rng.standard_normal((200_000, 2)) @ L.T
    across = np.array([-pos[1], pos[0]]) / np.hypot(*pos)
    assert uncertainty_margin_m(pos, P, 1.0, 10.0) == pytest.approx(
        np.std(samples @ across), rel=0.01
    )


def test_wider_for_a_larger_covariance_and_capped():
    pos = np.array([1.5, 0.5])
    sds = np.array([0.0, 0.1, 0.3, 0.6, 2.0, 20.0])
    P = sds[:, None, None] ** 2 * np.eye(2)
    margin = uncertainty_margin_m(pos, P, 1.5, 1.0)
    assert margin[0] == 0.0 and (np.diff(margin[:5]) > 0).all()
    assert margin[-2] == margin[-1] == 1.0  # the cap
    alpha = expansion_angle_rad(np.hypot(*pos), R, EPS, 1.0, margin)
    assert (np.diff(alpha[:5]) > 0).all() and (alpha < math.pi).all()


def test_bad_parameters_are_refused():
    with pytest.raises(ValueError, match="uncertainty_sigmas"):
        ConeParams(uncertainty_sigmas=-1.0)
    with pytest.raises(ValueError, match="uncertainty_cap_m"):
        ConeParams(uncertainty_cap_m=math.nan)


def _one_neighbour_state(sd_m: float):
    """A drone with one neighbour 1.5 m ahead, flying at it; filter x-y SD `sd_m`."""
    state = initial_state((), 1)
    x = state.x.copy()
    x[0, X], x[0, Y] = 1.5, 0.2
    x[0, VX_I] = 0.5
    x[0, VX_JRI] = -0.5
    x[0, Z_I] = x[0, Z_J] = 1.0
    P = state.P.copy()
    P[0, X : Y + 1, X : Y + 1] = sd_m**2 * np.eye(2)
    return state._replace(x=x, P=P, active=np.array([True]), last_rx_s=np.array([0.0]))


OWN = OwnArrays(0.5, 0.0, 0.0, 1.0, 1.0, 2.0)


@pytest.mark.parametrize("numpy_only", [False, True], ids=["compiled-if-any", "numpy"])
def test_the_brain_widens_the_cone_of_an_uncertain_neighbour(numpy_only):
    base = BrainParams(task=TaskParams(arena=Arena.square(4.0)), cones=ConeParams(radius_m=0.25))
    wide = dataclasses.replace(base, cones=dataclasses.replace(base.cones, uncertainty_sigmas=2.0))
    ctx = compiled.use_numpy() if numpy_only else _nothing()
    with ctx:
        plain, widened = select_backend(base), select_backend(wide)
    _, _, _, paper = plain.decide(_one_neighbour_state(0.5), 0.0, OWN)
    _, _, _, certain = widened.decide(_one_neighbour_state(0.0), 0.0, OWN)
    _, _, _, unsure = widened.decide(_one_neighbour_state(0.5), 0.0, OWN)
    assert widened.name == ("numpy" if numpy_only or not compiled.available() else "numba")
    assert certain["cone_alpha_rad"][0] == pytest.approx(paper["cone_alpha_rad"][0], abs=1e-12)
    rho = paper["range_m"][0]
    expected = expansion_angle_rad(rho, 0.25, base.epsilon_alpha_m, 1.0, 2.0 * 0.5)
    assert unsure["cone_alpha_rad"][0] == pytest.approx(float(expected), rel=1e-12)
    assert unsure["cone_alpha_rad"][0] > paper["cone_alpha_rad"][0] + 0.1


def _nothing():
    import contextlib

    return contextlib.nullcontext()


def _two_hypotheses_state(hll):
    """One neighbour, K = 2: the chosen estimate off to the right (clear of the own velocity),
    the other hypothesis dead ahead, with fading log-likelihoods `hll`."""
    state = initial_state((), 1, hypotheses=2)
    hx = state.hx.copy()
    hx[0, :, VX_I] = 0.5
    hx[0, :, Z_I] = hx[0, :, Z_J] = 1.0
    hx[0, 0, X], hx[0, 0, Y] = 1.0, 1.6
    hx[0, 1, X], hx[0, 1, Y] = 1.5, 0.3
    hP = np.zeros_like(state.hP)
    return state._replace(
        x=hx[:, 0].copy(),
        P=hP[:, 0].copy(),
        hx=hx,
        hP=hP,
        hll=np.array([hll], dtype=float),
        active=np.array([True]),
        last_rx_s=np.array([0.0]),
    )


@pytest.mark.parametrize(
    ("nats", "hll", "steers"),
    [(0.0, [0.0, -0.5], False), (1.0, [0.0, -0.5], True), (0.2, [0.0, -0.5], False)],
)
def test_cones_around_every_still_plausible_hypothesis(nats, hll, steers):
    params = BrainParams(
        task=TaskParams(arena=Arena.square(4.0)),
        cones=ConeParams(radius_m=0.25, plausible_nats=nats),
        hypotheses=2,
    )
    own = OwnArrays(0.5, 0.0, 0.0, 1.0, 2.0, 2.0)
    state = _two_hypotheses_state(hll)._replace(direction_ne=np.array([1.0, 0.0]))
    _, cmd, rule, info = decide_step(params, state, 0.0, own)
    assert bool(info["velocity_in_cones"]) is steers
    if steers:  # the escape turned the command away from straight ahead
        assert rule != 0 and abs(math.atan2(cmd[1], cmd[0])) > 0.2
    else:
        assert rule == 0 and cmd.tolist() == pytest.approx([0.5, 0.0])
