"""The own yaw rate in the filter's prediction (BrainParams.yaw_rate_model)."""

import numpy as np
import pytest

from companion.core import ekf
from companion.core.brain import BrainParams
from companion.core.models import Models
from companion.core.reference import _turning_predict
from companion.core.state import N_STATE
from sitl_harness.batch.simulator import Cell, SimParams, simulate
from sitl_harness.channel import ChannelParams


def test_turning_predict_without_rate_is_the_papers_predict():
    rng = np.random.default_rng(5)
    x = rng.normal(size=(20, N_STATE))
    A = rng.normal(size=(20, N_STATE, N_STATE))
    P = A @ np.swapaxes(A, -1, -2) + np.eye(N_STATE)
    dt = rng.uniform(0.1, 0.4, size=20)
    x_t, P_t = _turning_predict(x, P, dt, np.zeros(20), Models())
    x_p, P_p = ekf.predict(x, P, dt, Models().process)
    np.testing.assert_allclose(x_t, x_p, atol=1e-12)
    np.testing.assert_allclose(P_t, P_p, rtol=1e-10, atol=1e-10)


def test_turning_drones_no_longer_collide_with_the_yaw_rate_model():
    # config 11, 3 MAVs turning at 0.2, -0.2, 0.15 rad/s, UWB, 8 hypotheses: the paper's
    # constant-heading prediction loses most of these runs; with the own yaw rate none
    sim = SimParams(duration_s=40.0, yaw_rad=(0.0, 1.0, 2.0), yaw_rate_radps=(0.2, -0.2, 0.15))
    uwb = ChannelParams(measure="uwb", uwb_noise_m=0.1)
    seeds = list(range(101, 107))
    runs = {}
    for model in (False, True):
        brain = {"method": "paper", "hypotheses": 8, "yaw_rate_model": model}
        cell = Cell(4.0, 0.5, 3, sim=sim, channel=uwb, brain=brain)
        runs[model] = simulate(cell, seeds)
    assert sum(m["collided"] for m in runs[False]) >= 4
    assert not any(m["collided"] for m in runs[True])
    bearing = {k: np.mean([m["bearing_rmse_rad"] for m in v]) for k, v in runs.items()}
    assert bearing[True] < 0.6 * bearing[False]


def test_yaw_rate_model_is_off_by_default():
    assert BrainParams().yaw_rate_model is False
    with pytest.raises(TypeError):
        BrainParams(yaw_rate_modle=True)  # type: ignore[call-arg]
