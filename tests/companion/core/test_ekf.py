"""The EKF bank: equal to filterpy's EKF, batch-shape agnostic, gate and health check count.

Every test runs twice: on the compiled kernels (when numba is there) and on the numpy reference.
"""

from __future__ import annotations

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter

from companion.core import compiled, ekf
from companion.core.frames import rotate, wrap_angle
from companion.core.models import OwnStateModel, ProcessModel, RssiModel, UwbRangeModel
from companion.core.state import N_STATE

OWN, RSSI, UWB, PROC = OwnStateModel(), RssiModel(), UwbRangeModel(), ProcessModel()


@pytest.fixture(autouse=True, params=["compiled", "numpy"])
def backend(request):
    """Run the test on the compiled kernels, then on the numpy reference."""
    if request.param == "numpy":
        with compiled.use_numpy():
            yield request.param
    else:
        if not compiled.available():
            pytest.skip(f"compiled kernels unavailable: {compiled.unavailable_reason()}")
        yield request.param


def _random_step_inputs(rng, truth, n):
    """Noisy measurements of `truth` (n, 10) for each model, and per-model validity masks."""
    z_own = OWN.function(truth) + rng.normal(scale=0.2, size=(n, 8))
    z_rssi = RSSI.function(truth) + rng.normal(scale=5.0, size=(n, 1))
    z_uwb = UWB.function(truth) + rng.normal(scale=0.1, size=(n, 1))
    valid = rng.random((3, n)) < [[0.9], [0.7], [0.5]]
    return (z_own, z_rssi, z_uwb), valid


def _random_truth(rng, n):
    truth = np.zeros((n, N_STATE))
    truth[:, :2] = rng.uniform(-5, 5, size=(n, 2))
    truth[:, 2:6] = rng.normal(scale=0.7, size=(n, 4))
    truth[:, 6:8] = rng.uniform(-np.pi, np.pi, size=(n, 2))
    truth[:, 8:] = rng.uniform(0.5, 2.5, size=(n, 2))
    return truth


def _wrapping_residual(angle_rows):
    def residual(a, b):
        y = np.subtract(a, b)
        y[angle_rows, 0] = wrap_angle(y[angle_rows, 0])
        return y

    return residual


def test_bank_equals_filterpy_over_200_steps_with_masks_and_per_filter_dt():
    rng = np.random.default_rng(42)
    n = 16
    truth = _random_truth(rng, n)
    (z_own, _, _), _ = _random_step_inputs(rng, truth, n)
    x, P = ekf.initial_state(z_own, distance_m=2.0)
    refs = []
    for i in range(n):
        f = ExtendedKalmanFilter(dim_x=N_STATE, dim_z=10)
        f.x = x[i].reshape(-1, 1).copy()
        f.P = P[i].copy()
        f.Q = np.diag(PROC.noise_var)
        refs.append(f)
    models = (OWN, RSSI, UWB)
    for _ in range(200):
        dt = rng.uniform(0.1, 0.35, size=n)
        truth = PROC.function(truth, dt)
        truth[:, 2:8] += rng.normal(scale=0.05, size=(n, 6))
        zs, valid = _random_step_inputs(rng, truth, n)
        x, P = ekf.predict(x, P, dt, PROC)
        obs = [ekf.Observation(m, z, v) for m, z, v in zip(models, zs, valid, strict=True)]
        x, P, n_gated = ekf.update(x, P, obs)
        assert not n_gated.any()
        for i, f in enumerate(refs):
            f.F = PROC.jacobian(f.x[:, 0], dt[i])
            f.predict()
            use = [k for k in range(3) if valid[k, i]]
            if not use:
                continue
            ms = [models[k] for k in use]
            z = np.concatenate([zs[k][i] for k in use]).reshape(-1, 1)
            f.update(
                z,
                lambda xc, ms=ms: np.vstack([m.jacobian(xc[:, 0]) for m in ms]),
                lambda xc, ms=ms: np.concatenate([m.function(xc[:, 0]) for m in ms])[:, None],
                R=np.diag(np.concatenate([m.noise_var for m in ms])),
                residual=_wrapping_residual([4, 5] if 0 in use else []),
            )
    x_ref = np.stack([f.x[:, 0] for f in refs])
    P_ref = np.stack([f.P for f in refs])
    np.testing.assert_allclose(x, x_ref, rtol=0, atol=1e-9)
    np.testing.assert_allclose(P, P_ref, rtol=0, atol=1e-9)
    # and the run was not trivial: the filters moved far from their start
    assert np.abs(x[:, :2] - 2.0).max() > 1.0


def test_any_leading_shape_gives_the_same_answer_as_the_flat_batch():
    rng = np.random.default_rng(7)
    truth = _random_truth(rng, 12)
    zs, valid = _random_step_inputs(rng, truth, 12)
    x, P = ekf.initial_state(zs[0])
    dt = rng.uniform(0.1, 0.3, size=12)
    xf, Pf = ekf.predict(x, P, dt)
    flat = ekf.update(
        xf,
        Pf,
        [ekf.Observation(m, z, v) for m, z, v in zip((OWN, RSSI, UWB), zs, valid, strict=True)],
    )
    xs, Ps = ekf.predict(x.reshape(3, 4, 10), P.reshape(3, 4, 10, 10), dt.reshape(3, 4))
    obs = [
        ekf.Observation(m, z.reshape(3, 4, -1), v.reshape(3, 4))
        for m, z, v in zip((OWN, RSSI, UWB), zs, valid, strict=True)
    ]
    shaped = ekf.update(xs, Ps, obs)
    np.testing.assert_array_equal(shaped.x.reshape(12, 10), flat.x)
    np.testing.assert_array_equal(shaped.P.reshape(12, 10, 10), flat.P)
    # one filter alone (no batch dimension) agrees too
    single = ekf.update(
        xf[5],
        Pf[5],
        [
            ekf.Observation(m, z[5], v[5])
            for m, z, v in zip((OWN, RSSI, UWB), zs, valid, strict=True)
        ],
    )
    np.testing.assert_allclose(single.x, flat.x[5], atol=1e-14)


def test_invalid_filters_are_untouched_and_predict_uses_each_dt():
    rng = np.random.default_rng(3)
    truth = _random_truth(rng, 6)
    zs, _ = _random_step_inputs(rng, truth, 6)
    x, P = ekf.initial_state(zs[0])
    valid = np.array([True, False, True, False, True, False])
    res = ekf.update(
        x, P, [ekf.Observation(OWN, zs[0], valid), ekf.Observation(RSSI, zs[1], valid)]
    )
    np.testing.assert_array_equal(res.x[~valid], x[~valid])
    np.testing.assert_array_equal(res.P[~valid], P[~valid])
    assert (np.abs(res.x[valid] - x[valid]).max(-1) > 0).all()
    dt = np.array([0.0, 0.1, 0.2, 0.3, 0.4, 0.5])
    xp, Pp = ekf.predict(x, P, dt)
    np.testing.assert_allclose(xp[:, 0], x[:, 0] + (x[:, 4] - x[:, 2]) * dt)
    F = PROC.jacobian(x, dt)
    np.testing.assert_allclose(Pp, F @ P @ np.swapaxes(F, -1, -2) + np.diag(PROC.noise_var))


def test_chunked_large_batch_equals_small_batches_with_masks_and_gates():
    rng = np.random.default_rng(21)
    n = 2 * ekf.CHUNK + 77  # three chunks, the last one partial
    truth = _random_truth(rng, n)
    zs, valid = _random_step_inputs(rng, truth, n)
    x, P = ekf.initial_state(zs[0], distance_m=3.0)
    x, P = ekf.predict(x, P, 0.2)
    z_rssi = zs[1].copy()
    z_rssi[::3] += 25.0  # some outliers for the gate

    def observations(sl):
        return [
            ekf.Observation(OWN, zs[0][sl], valid[0][sl]),
            ekf.Observation(RSSI, z_rssi[sl], valid[1][sl], gate_chi2=ekf.CHI2_1DOF_99),
            ekf.Observation(UWB, zs[2][sl], None, gate_chi2=ekf.CHI2_1DOF_99),
        ]

    big = ekf.update(x, P, observations(slice(None)))
    for start in range(0, n, 100):
        sl = slice(start, start + 100)
        small = ekf.update(x[sl], P[sl], observations(sl))
        np.testing.assert_allclose(big.x[sl], small.x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(big.P[sl], small.P, rtol=0, atol=1e-12)
        np.testing.assert_array_equal(big.n_gated[sl], small.n_gated)
    assert 0 < big.n_gated.sum() < n


@pytest.mark.parametrize("shape", [(3,), (2, 5), (2 * ekf.CHUNK + 9,)])
def test_fused_step_equals_predict_then_update(shape):
    rng = np.random.default_rng(13)
    n = int(np.prod(shape))
    truth = _random_truth(rng, n)
    zs, valid = _random_step_inputs(rng, truth, n)
    x, P = ekf.initial_state(zs[0], distance_m=2.5)
    x, P, _ = ekf.update(x, P, [ekf.Observation(OWN, zs[0])])  # a P with correlations
    dt = rng.uniform(0.05, 0.4, size=n)
    obs = [
        ekf.Observation(OWN, zs[0].reshape(shape + (8,)), valid[0].reshape(shape)),
        ekf.Observation(RSSI, zs[1].reshape(shape + (1,)), None, gate_chi2=ekf.CHI2_1DOF_99),
    ]
    xs, Ps, dts = x.reshape(shape + (10,)), P.reshape(shape + (10, 10)), dt.reshape(shape)
    fused = ekf.step(xs, Ps, dts, obs, PROC)
    two = ekf.update(*ekf.predict(xs, Ps, dts, PROC), obs)
    np.testing.assert_allclose(fused.x, two.x, rtol=0, atol=1e-12)
    np.testing.assert_allclose(fused.P, two.P, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(fused.n_gated, two.n_gated)
    only_predict = ekf.step(xs, Ps, dts, [], PROC)
    np.testing.assert_allclose(only_predict.x, ekf.predict(xs, Ps, dts, PROC)[0], atol=1e-15)
    np.testing.assert_allclose(only_predict.P, ekf.predict(xs, Ps, dts, PROC)[1], atol=1e-13)


def test_gate_is_off_by_default_and_drops_and_counts_outliers_when_on():
    rng = np.random.default_rng(5)
    n = 40
    truth = _random_truth(rng, n)
    zs, _ = _random_step_inputs(rng, truth, n)
    x, P = ekf.initial_state(OWN.function(truth))
    x[:, :2] = truth[:, :2]
    P[:, 0, 0] = P[:, 1, 1] = 0.05
    z_rssi = RSSI.function(truth)
    z_rssi[::2] -= 60.0  # 12 sigma outliers on every other filter
    own = ekf.Observation(OWN, zs[0])
    plain = ekf.update(x, P, [own, ekf.Observation(RSSI, z_rssi)])
    assert not plain.n_gated.any()
    gated = ekf.update(x, P, [own, ekf.Observation(RSSI, z_rssi, gate_chi2=ekf.CHI2_1DOF_999)])
    np.testing.assert_array_equal(gated.n_gated, np.tile([1, 0], n // 2))
    own_only = ekf.update(x, P, [own])
    np.testing.assert_allclose(gated.x[::2], own_only.x[::2])
    np.testing.assert_allclose(gated.x[1::2], plain.x[1::2])


def test_health_check_resets_only_broken_filters_and_says_which():
    rng = np.random.default_rng(9)
    truth = _random_truth(rng, 6)
    x, P = ekf.initial_state(OWN.function(truth))
    x_reset, P_reset = ekf.initial_state(OWN.function(truth))
    x[:, :2] = 3.0
    P[1, 0, 0] = np.nan  # not finite
    P[2, 0, 3] = 0.01  # not symmetric
    P[3, 4, 4] = -1.0  # not positive
    P[4, 2, 2] = 1e9  # exploded
    P[5, 0, 1] = P[5, 1, 0] = 30.0  # |P01| > sqrt(P00 P11): not positive definite
    res = ekf.health_check(x, P, x_reset, P_reset)
    np.testing.assert_array_equal(res.reset, [False, True, True, True, True, True])
    np.testing.assert_array_equal(res.x[0], x[0])
    np.testing.assert_array_equal(res.x[1:], x_reset[1:])
    np.testing.assert_array_equal(res.P[1:], P_reset[1:])


def test_initial_state_guesses():
    z = OWN.measure(
        [1.0, 1.0], [0.5, 0.0], yaw_j_rad=np.pi / 2, yaw_i_rad=0.0, height_j_m=2.0, height_i_m=1.0
    )
    x, P = ekf.initial_state(z)
    np.testing.assert_allclose(x[:2], [1.0, 1.0])
    np.testing.assert_allclose(x[4:6], rotate([0.5, 0.0], np.pi / 2), atol=1e-15)
    np.testing.assert_allclose(x[6:], [np.pi / 2, 0.0, 2.0, 1.0])
    assert P[0, 0] == P[1, 1] == 25.0 and P[2, 2] == pytest.approx(0.04)
    x, _ = ekf.initial_state(z, distance_m=2.0)  # along the own flight direction (45 deg)
    np.testing.assert_allclose(x[:2], [np.sqrt(2), np.sqrt(2)])
    x, _ = ekf.initial_state(z, distance_m=3.0, bearing_rad=-np.pi / 2)
    np.testing.assert_allclose(x[:2], [0.0, -3.0], atol=1e-15)
    with pytest.raises(ValueError, match="must end in 8"):
        ekf.initial_state(np.zeros(7))
    with pytest.raises(ValueError, match="RssiModel takes z"):
        ekf.update(x, P, [ekf.Observation(RSSI, np.zeros(2))])


def test_garbage_in_what_a_filter_does_not_carry_cannot_poison_it():
    rng = np.random.default_rng(17)
    n = 8
    truth = _random_truth(rng, n)
    zs, _ = _random_step_inputs(rng, truth, n)
    x, P = ekf.initial_state(zs[0], distance_m=2.0)
    valid = np.arange(n) % 2 == 0
    z_rssi = zs[1].copy()
    z_rssi[~valid] = np.nan  # e.g. no RSSI measured: whatever is there must be ignored
    obs = [ekf.Observation(OWN, zs[0]), ekf.Observation(RSSI, z_rssi, valid, ekf.CHI2_1DOF_99)]
    res = ekf.step(x, P, 0.2, obs, PROC)
    assert np.isfinite(res.x).all() and np.isfinite(res.P).all()
    assert not res.n_gated[~valid].any()
    own_only = ekf.step(x, P, 0.2, obs[:1], PROC)
    np.testing.assert_allclose(res.x[~valid], own_only.x[~valid], rtol=0, atol=1e-12)
    np.testing.assert_allclose(res.P[~valid], own_only.P[~valid], rtol=0, atol=1e-12)
    assert (np.abs(res.x[valid] - own_only.x[valid]).max(-1) > 0).all()
