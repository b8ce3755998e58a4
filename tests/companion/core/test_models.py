"""Models: analytic Jacobians equal finite-difference ones; functions match their definitions."""

from __future__ import annotations

import numpy as np
import pytest

from companion.core.frames import rotate
from companion.core.models import OwnStateModel, ProcessModel, RssiModel, UwbRangeModel, range_m
from companion.core.state import N_STATE


def _random_states(rng: np.random.Generator, n: int) -> np.ndarray:
    x = rng.normal(size=(n, N_STATE))
    x[:, :2] = rng.uniform(-6, 6, size=(n, 2))
    x[:, 6:8] = rng.uniform(-np.pi, np.pi, size=(n, 2))
    x[:, 8:] = rng.uniform(0.5, 3.0, size=(n, 2))
    return x


def _numerical_jacobian(fun, x: np.ndarray, eps: float = 1e-6) -> np.ndarray:
    """Central differences of fun (..., 10) -> (..., m), giving (..., m, 10)."""
    cols = []
    for k in range(N_STATE):
        dx = np.zeros(N_STATE)
        dx[k] = eps
        cols.append((fun(x + dx) - fun(x - dx)) / (2 * eps))
    return np.stack(cols, axis=-1)


@pytest.mark.parametrize(
    "model", [OwnStateModel(), RssiModel(), RssiModel(-55, 3.1), UwbRangeModel()]
)
def test_measurement_jacobian_matches_finite_differences(model):
    x = _random_states(np.random.default_rng(1), 200)
    analytic = model.jacobian(x)
    numeric = _numerical_jacobian(model.function, x)
    assert analytic.shape == (200, model.ndim_meas, N_STATE)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-6, atol=1e-7)


def test_process_jacobian_matches_finite_differences_per_filter_dt():
    rng = np.random.default_rng(2)
    x = _random_states(rng, 50)
    dt = rng.uniform(0.05, 0.5, size=50)
    proc = ProcessModel()
    analytic = proc.jacobian(x, dt)
    numeric = _numerical_jacobian(lambda s: proc.function(s, dt), x)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-7, atol=1e-8)
    # the model is linear: f(x) = F x
    np.testing.assert_allclose(proc.function(x, dt), (analytic @ x[..., None])[..., 0], atol=1e-12)


def test_own_state_model_rotates_neighbour_velocity_back_into_its_body_frame():
    rng = np.random.default_rng(3)
    v_j = rng.normal(size=(20, 2))
    psi_j, psi_i = rng.uniform(-np.pi, np.pi, size=(2, 20))
    x = _random_states(rng, 20)
    x[:, 4:6] = rotate(v_j, psi_j - psi_i)  # v_jRi as defined by the state
    x[:, 6], x[:, 7] = psi_j, psi_i
    h = OwnStateModel().function(x)
    np.testing.assert_allclose(h[:, 2:4], v_j, atol=1e-12)
    np.testing.assert_allclose(h[:, :2], x[:, 2:4])
    np.testing.assert_allclose(h[:, 4:], x[:, 6:])


def test_rssi_model_is_log_distance_and_inverts():
    model = RssiModel(pn_dbm=-63.0, gamma=2.0)
    np.testing.assert_allclose(model.rssi_dbm([1.0, 10.0, 100.0]), [-63.0, -83.0, -103.0])
    d = np.array([0.3, 1.0, 7.5])
    np.testing.assert_allclose(model.invert(model.rssi_dbm(d)), d)
    x = np.zeros(N_STATE)
    x[:2] = [3.0, 4.0]
    x[8:] = [2.0, 2.0]
    np.testing.assert_allclose(range_m(x), 5.0, rtol=1e-7)
    np.testing.assert_allclose(model.function(x), [-63.0 - 20 * np.log10(5.0)], rtol=1e-7)


def test_noise_defaults_are_the_papers():
    assert ProcessModel().noise_var.tolist() == pytest.approx([0.01] * 2 + [0.25] * 8)
    assert OwnStateModel().noise_var.tolist() == pytest.approx([0.04] * 8)
    assert RssiModel().noise_var.tolist() == [25.0]
    assert UwbRangeModel().noise_var.tolist() == pytest.approx([0.01])


@pytest.mark.parametrize(
    "build",
    [
        lambda: RssiModel(gamma=0),
        lambda: RssiModel(sigma_dbm=-1),
        lambda: UwbRangeModel(0.0),
        lambda: OwnStateModel(sigma_z_m=0),
        lambda: ProcessModel(sigma_qp=-0.1),
    ],
)
def test_bad_parameters_raise(build):
    with pytest.raises(ValueError):
        build()


# -- the yaw-rate-aware process model --------------------------------------------------------


def test_turning_process_jacobian_matches_finite_differences():
    from companion.core.models import TurningProcessModel

    rng = np.random.default_rng(3)
    x = _random_states(rng, 60)
    dt = rng.uniform(0.05, 0.5, size=60)
    w_i, w_j = rng.uniform(-0.5, 0.5, size=(2, 60))
    proc = TurningProcessModel()
    analytic = proc.jacobian(x, dt, w_i, w_j)
    numeric = _numerical_jacobian(lambda s: proc.function(s, dt, w_i, w_j), x)
    np.testing.assert_allclose(analytic, numeric, rtol=1e-7, atol=1e-8)
    np.testing.assert_allclose(proc.noise_var, ProcessModel().noise_var)


def test_turning_process_without_rates_is_the_papers_bit_for_bit():
    from companion.core.models import TurningProcessModel

    rng = np.random.default_rng(4)
    x = _random_states(rng, 40)
    dt = rng.uniform(0.05, 0.5, size=40)
    turning = TurningProcessModel().function(x, dt, 0.0, 0.0)
    np.testing.assert_allclose(turning, ProcessModel().function(x, dt), rtol=0, atol=1e-15)
    np.testing.assert_array_equal(
        TurningProcessModel().jacobian(x, dt, 0.0, 0.0), ProcessModel().jacobian(x, dt)
    )


def test_turning_process_is_exact_for_constant_velocities_and_yaw_rates():
    # two drones flying straight over ground while yawing at constant rates: the model maps the
    # true state at t to the true state at t + dt (the paper's model misses by the rotation)
    from companion.core.frames import ne_to_body
    from companion.core.models import TurningProcessModel
    from companion.core.state import PSI_I, PSI_J, VX_I, VX_JRI, Z_I, Z_J, X

    p_i, p_j = np.array([0.0, 0.0]), np.array([2.0, 1.0])
    v_i, v_j = np.array([0.5, 0.1]), np.array([-0.3, 0.4])
    psi_i, psi_j, w_i, w_j = 0.3, -1.0, 0.3, -0.2

    def state(t):
        yi, yj = psi_i + w_i * t, psi_j + w_j * t
        x = np.zeros(N_STATE)
        x[X : X + 2] = ne_to_body((p_j + v_j * t) - (p_i + v_i * t), yi)
        x[VX_I : VX_I + 2] = ne_to_body(v_i, yi)
        x[VX_JRI : VX_JRI + 2] = ne_to_body(v_j, yi)
        x[PSI_J], x[PSI_I], x[Z_J], x[Z_I] = yj, yi, 1.0, 1.2
        return x

    dt = 0.2
    moved = TurningProcessModel().function(state(1.0), dt, w_i, w_j)
    np.testing.assert_allclose(moved, state(1.0 + dt), atol=1e-12)
    paper = ProcessModel().function(state(1.0), dt)
    assert np.abs(paper[X : X + 2] - state(1.0 + dt)[X : X + 2]).max() > 0.05
