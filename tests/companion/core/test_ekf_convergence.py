"""The filter converges where the paper says it does (sec. 3.3-3.5), and fails where it must.

Scenario (sitl_harness.batch.circle): a MAV circles a receiver at 2.5 +- 1.2 m (so 1.3-3.7 m away,
starting ~2.6 m from the filter's x = y = 1 m guess), 60 s at 5 Hz, ground truth altered with
sigma_v = 0.2, sigma_z = 0.2, sigma_psi = 0.2 and RSSI with 5 dB noise. Thresholds, and why:

- a filter that ignores range, or mixes frames up, keeps a position error of about the initial
  2.6 m or worse; a working one settles at ~0.6 m (measured: mean 0.65 m after 20 s, 40 seeds).
  The threshold of 1.0 m sits between the two.
- inverting the log-distance model with 5 dB noise gives a range RMSE of ~2.2 m here; the EKF
  gives ~0.5 m. Requiring EKF < 0.5 x LD fails for any filter that merely tracks the raw RSSI.
- bearing away from the origin (range > 1 m): ~0.27 rad measured; a filter with no bearing
  information is uniform over the circle (RMSE ~1.8 rad). Threshold 0.5 rad.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from companion.core import ekf
from companion.core.models import Linearisation, Models, OwnStateModel, SparseRow
from companion.core.state import PSI_I, PSI_J
from sitl_harness.batch import circle

SEEDS = range(40)


def _late_mean_error(result: circle.CircleRun, after_s: float = 20.0) -> float:
    return float(circle.position_error_m(result)[:, result.truth.t_s >= after_s].mean())


def test_paper_circle_flight_converges_and_beats_ld_inversion():
    result = circle.run(circle.CircleScenario(), SEEDS)
    m = circle.metrics(result)
    assert result.n_reset == 0
    assert m["ekf_range_rmse_m"] < 0.5 * m["ld_inversion_range_rmse_m"]
    assert m["bearing_rmse_rad"] < 0.5
    assert _late_mean_error(result) < 1.0
    # "converges within seconds": the seed-averaged error is below 1 m for good within 20 s
    assert m["convergence_time_s"] is not None and m["convergence_time_s"] < 20.0
    # and it did start far off: the guess x = y = 1 m is > 2 m from the truth
    assert circle.position_error_m(result)[:, 0].mean() > 2.0


FRAMES = dict(
    mav_yaw_rad=1.0,
    mav_yaw_rate_rps=0.2,  # the MAV spins: its body velocity turns all the time
    receiver_yaw_rad=-2.0,
    receiver_yaw_rate_rps=0.03,
    receiver_circle_m=0.8,  # the receiver flies too, so v_i matters
)


@dataclasses.dataclass(frozen=True, slots=True)
class _WrongRotationOwnModel(OwnStateModel):
    """A deliberately broken model: rotates v_jRi the wrong way (R instead of R^T)."""

    def linearise(self, x):
        mirrored = x.copy()
        mirrored[..., PSI_J], mirrored[..., PSI_I] = x[..., PSI_I], x[..., PSI_J]
        lin = OwnStateModel.linearise(self, mirrored)
        rows = list(lin.rows)
        for r in (2, 3):  # swap the yaw columns back so the Jacobian matches this h
            c = rows[r].coefs
            rows[r] = SparseRow(rows[r].cols, (c[0], c[1], c[3], c[2]))
        rows[4], rows[5] = SparseRow((PSI_J,), None), SparseRow((PSI_I,), None)
        h = lin.h.copy()
        h[..., 4], h[..., 5] = x[..., PSI_J], x[..., PSI_I]
        return Linearisation(h, tuple(rows))


def test_frames_right_with_different_changing_headings_and_a_moving_receiver():
    result = circle.run(circle.CircleScenario(**FRAMES), SEEDS)
    assert result.n_reset == 0
    # the truth is expressed in the receiver's (turning) body frame, not in north-east
    assert _late_mean_error(result) < 1.0
    assert circle.metrics(result)["bearing_rmse_rad"] < 0.6
    # negative control: the same run with the neighbour's velocity rotated the wrong way
    broken = circle.CircleScenario(**FRAMES, models=Models(own=_WrongRotationOwnModel()))
    assert _late_mean_error(circle.run(broken, SEEDS)) > 1.5


def test_identical_motion_flip_ambiguity_stays_finite_and_bounded():
    """Sec. 3.3: when j moves exactly as i, range is constant and bearing unobservable."""
    rng = np.random.default_rng(11)
    n, steps, dt = 32, 600, 0.2
    own = OwnStateModel()
    models = Models()
    rel = rng.uniform(-3, 3, size=(n, 2))
    x_reset = None
    resets = 0
    for k in range(steps):
        t = k * dt
        v_body = np.array([0.8 * np.cos(0.3 * t), 0.8 * np.sin(0.3 * t)])  # same for both
        yaw = 0.4 + 0.05 * t
        noise = rng.normal(size=(n, 9))
        z_own = own.measure(
            v_body + 0.2 * noise[:, 0:2],
            v_body + 0.2 * noise[:, 2:4],
            yaw + 0.2 * noise[:, 4],
            yaw + 0.2 * noise[:, 5],
            1.5 + 0.2 * noise[:, 6],
            1.5 + 0.2 * noise[:, 7],
        )
        true_range = np.linalg.norm(rel, axis=-1)
        rssi = models.rssi.rssi_dbm(true_range) + 5.0 * noise[:, 8]
        if x_reset is None:
            x, P = ekf.initial_state(z_own)
            x_reset, P_reset = x, P
        else:
            x, P = ekf.predict(x, P, dt)
        obs = [ekf.Observation(own, z_own), ekf.Observation(models.rssi, rssi[:, None])]
        x, P, _ = ekf.update(x, P, obs)
        assert np.isfinite(x).all() and np.isfinite(P).all()
        x, P, reset = ekf.health_check(x, P, x_reset, P_reset)
        resets += int(reset.sum())
    assert resets == 0
    pos_var = np.diagonal(P, axis1=-2, axis2=-1)[:, :2]
    assert pos_var.max() < 100.0  # bounded: ~sigma_Qp^2 per step, pulled in by the range
    assert np.linalg.norm(x[:, :2], axis=-1).max() < 15.0
    # the range itself is still estimated (only the bearing is ambiguous)
    est_range = np.linalg.norm(x[:, :2], axis=-1)
    assert np.median(np.abs(est_range - np.linalg.norm(rel, axis=-1))) < 1.5


def test_uwb_converges_faster_and_ends_more_accurate_than_rssi():
    rssi = circle.run(circle.CircleScenario(range_source="rssi"), SEEDS)
    uwb = circle.run(circle.CircleScenario(range_source="uwb"), SEEDS)
    m_rssi, m_uwb = circle.metrics(rssi), circle.metrics(uwb)
    assert m_uwb["convergence_time_s"] < m_rssi["convergence_time_s"]
    assert m_uwb["ekf_range_rmse_m"] < 0.5 * m_rssi["ekf_range_rmse_m"]
    assert _late_mean_error(uwb) < _late_mean_error(rssi)
    both = circle.metrics(circle.run(circle.CircleScenario(range_source="both"), SEEDS))
    assert both["ekf_range_rmse_m"] < m_rssi["ekf_range_rmse_m"]
