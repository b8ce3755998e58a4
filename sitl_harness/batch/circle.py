"""The paper's preliminary localization test (sec. 3.5) in simulation: a MAV circles a receiver.

MAV j flies circles (radius swinging slowly, so the range changes) around receiver i; ground
truth is altered with Gaussian noise (sigma_v = 0.2 m/s, sigma_z = 0.2 m, sigma_psi = 0.2 rad),
the range is RSSI from the log-distance model with 5 dB noise (or a UWB range), messages arrive
at 5 Hz, and the EKF bank starts at x = y = 1 m. All seeds run at once as one batch of filters.
By default the receiver stands still facing north as in the paper; it can also move and turn,
and both yaws can change over time (the frames test).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.core import ekf
from companion.core.frames import ne_to_body, wrap_angle
from companion.core.models import Models
from sitl_harness.errors import ParameterError

RangeSource = Literal["rssi", "uwb", "both"]


@dataclass(frozen=True, slots=True)
class CircleScenario:
    """Where both drones are over time, how noisy the reports are, and what the filter hears."""

    duration_s: float = 60.0
    rate_hz: float = 5.0  #: message rate (paper: 5 Hz)
    centre_ne_m: tuple[float, float] = (0.6, -0.4)  #: circle centre, off the receiver
    radius_m: float = 2.5  #: mean circle radius
    radius_swing_m: float = 1.2  #: the radius swings by this much ...
    radius_period_s: float = 37.0  #: ... with this period
    speed_mps: float = 0.8  #: MAV speed along the circle
    mav_height_m: float = 1.5
    mav_yaw_rad: float = 0.0
    mav_yaw_rate_rps: float = 0.0
    receiver_height_m: float = 1.0
    receiver_yaw_rad: float = 0.0
    receiver_yaw_rate_rps: float = 0.0
    receiver_circle_m: float = 0.0  #: the receiver flies a circle of this radius (0: fixed)
    receiver_circle_period_s: float = 23.0
    sigma_v_mps: float = 0.2  #: noise added to the reported velocities ...
    sigma_z_m: float = 0.2  #: ... heights ...
    sigma_psi_rad: float = 0.2  #: ... and yaws
    range_source: RangeSource = "rssi"
    models: Models = field(default_factory=Models)

    def __post_init__(self) -> None:
        checks = {
            "duration_s": self.duration_s > 0,
            "rate_hz": self.rate_hz > 0,
            "radius_m": self.radius_m > abs(self.radius_swing_m),
            "radius_period_s": self.radius_period_s > 0,
            "speed_mps": self.speed_mps >= 0,
            "receiver_circle_period_s": self.receiver_circle_period_s > 0,
            "sigma_v_mps": self.sigma_v_mps >= 0,
            "sigma_z_m": self.sigma_z_m >= 0,
            "sigma_psi_rad": self.sigma_psi_rad >= 0,
            "range_source": self.range_source in ("rssi", "uwb", "both"),
        }
        bad = [name for name, ok in checks.items() if not ok]
        if bad:
            raise ParameterError(
                f"circle scenario: invalid {', '.join(bad)} (durations, rates and periods > 0, "
                f"radius > |radius_swing|, SDs >= 0, range_source rssi|uwb|both)"
            )

    @property
    def times_s(self) -> NDArray[np.float64]:
        """Message times, one per 1/rate from 0 to the duration."""
        return np.arange(int(round(self.duration_s * self.rate_hz)) + 1) / self.rate_hz


class Truth(NamedTuple):
    """Ground truth over time `(T,)`: positions/velocities NE, yaws, heights, relative position."""

    t_s: NDArray[np.float64]
    pos_j_ne: NDArray[np.float64]
    vel_j_ne: NDArray[np.float64]
    pos_i_ne: NDArray[np.float64]
    vel_i_ne: NDArray[np.float64]
    yaw_j: NDArray[np.float64]
    yaw_i: NDArray[np.float64]
    z_j: NDArray[np.float64]
    z_i: NDArray[np.float64]
    rel_body: NDArray[np.float64]  #: (T, 2): j in i's body frame (x forward, y right)
    range_m: NDArray[np.float64]  #: (T,): 3-D range


def truth(scn: CircleScenario) -> Truth:
    """Analytic trajectories of the scenario (positions and exact velocities)."""
    t = scn.times_s
    r_mean, swing = scn.radius_m, scn.radius_swing_m
    w_r = 2 * math.pi / scn.radius_period_s
    omega = scn.speed_mps / r_mean
    theta = omega * t
    r = r_mean + swing * np.sin(w_r * t)
    dr = swing * w_r * np.cos(w_r * t)
    u = np.stack([np.cos(theta), np.sin(theta)], axis=-1)
    u_perp = np.stack([-np.sin(theta), np.cos(theta)], axis=-1)
    pos_j = np.asarray(scn.centre_ne_m) + r[:, None] * u
    vel_j = dr[:, None] * u + (r * omega)[:, None] * u_perp
    a_i, w_i = scn.receiver_circle_m, 2 * math.pi / scn.receiver_circle_period_s
    pos_i = a_i * np.stack([np.cos(w_i * t) - 1.0, np.sin(w_i * t)], axis=-1)
    vel_i = a_i * w_i * np.stack([-np.sin(w_i * t), np.cos(w_i * t)], axis=-1)
    yaw_j = wrap_angle(scn.mav_yaw_rad + scn.mav_yaw_rate_rps * t)
    yaw_i = wrap_angle(scn.receiver_yaw_rad + scn.receiver_yaw_rate_rps * t)
    z_j = np.full_like(t, scn.mav_height_m)
    z_i = np.full_like(t, scn.receiver_height_m)
    rel = ne_to_body(pos_j - pos_i, yaw_i)
    rng = np.sqrt((rel**2).sum(-1) + (z_j - z_i) ** 2)
    return Truth(t, pos_j, vel_j, pos_i, vel_i, yaw_j, yaw_i, z_j, z_i, rel, rng)


class CircleRun(NamedTuple):
    """One scenario run over S seeds: the truth, the EKF estimates `(S, T, 10)`, the raw ranges."""

    scenario: CircleScenario
    seeds: tuple[int, ...]
    truth: Truth
    x_est: NDArray[np.float64]  #: (S, T, 10) posterior after each message
    ld_range_m: NDArray[np.float64]  #: (S, T): inverted log-distance model (NaN without RSSI)
    n_reset: int  #: health-check resets over the whole run


def run(
    scn: CircleScenario,
    seeds: Sequence[int],
    progress: Callable[[float], None] | None = None,
) -> CircleRun:
    """Fly the scenario once per seed, all seeds as one bank of filters, and record estimates."""
    seeds = tuple(int(s) for s in seeds)
    if not seeds:
        raise ParameterError("circle run: give at least one seed")
    tr = truth(scn)
    models = scn.models
    n_s, n_t = len(seeds), tr.t_s.size
    rngs = [np.random.default_rng(s) for s in seeds]
    # noise draws: per seed, in a fixed order, so a seed means the same run whatever else runs
    noise = np.stack([g.standard_normal((n_t, 10)) for g in rngs])  # (S, T, 10)
    v_i_b = ne_to_body(tr.vel_i_ne, tr.yaw_i)
    v_j_b = ne_to_body(tr.vel_j_ne, tr.yaw_j)
    z_own = models.own.measure(
        v_i_b + scn.sigma_v_mps * noise[..., 0:2],
        v_j_b + scn.sigma_v_mps * noise[..., 2:4],
        tr.yaw_j + scn.sigma_psi_rad * noise[..., 4],
        tr.yaw_i + scn.sigma_psi_rad * noise[..., 5],
        tr.z_j + scn.sigma_z_m * noise[..., 6],
        tr.z_i + scn.sigma_z_m * noise[..., 7],
    )  # (S, T, 8)
    rssi = models.rssi.rssi_dbm(tr.range_m) + models.rssi.sigma_dbm * noise[..., 8]
    uwb = tr.range_m + models.uwb.sigma_m * noise[..., 9]
    use_rssi = scn.range_source in ("rssi", "both")
    use_uwb = scn.range_source in ("uwb", "both")

    x_est = np.empty((n_s, n_t, 10))
    x, P = ekf.initial_state(z_own[:, 0], models.own)
    x_reset, P_reset = x, P
    dt = 1.0 / scn.rate_hz
    n_reset = 0
    for k in range(n_t):
        obs = [ekf.Observation(models.own, z_own[:, k])]
        if use_rssi:
            obs.append(ekf.Observation(models.rssi, rssi[:, k, None]))
        if use_uwb:
            obs.append(ekf.Observation(models.uwb, uwb[:, k, None]))
        if k == 0:  # the first message updates the initial state it was built from
            x, P, _ = ekf.update(x, P, obs)
        else:
            x, P, _ = ekf.step(x, P, dt, obs, models.process)
        x, P, reset = ekf.health_check(x, P, x_reset, P_reset)
        n_reset += int(reset.sum())
        x_est[:, k] = x
        if progress is not None and (k % 50 == 0 or k == n_t - 1):
            progress((k + 1) / n_t)
    ld = models.rssi.invert(rssi) if use_rssi else np.full((n_s, n_t), np.nan)
    return CircleRun(scn, seeds, tr, x_est, ld, n_reset)


def position_error_m(result: CircleRun) -> NDArray[np.float64]:
    """Horizontal position error of the EKF `(S, T)`, in the receiver's body frame."""
    return np.linalg.norm(result.x_est[..., :2] - result.truth.rel_body, axis=-1)


def bearing_error_rad(result: CircleRun) -> NDArray[np.float64]:
    """Wrapped bearing error of the EKF `(S, T)` (estimated minus true atan2(y, x))."""
    est = np.arctan2(result.x_est[..., 1], result.x_est[..., 0])
    tru = np.arctan2(result.truth.rel_body[:, 1], result.truth.rel_body[:, 0])
    return wrap_angle(est - tru)


def ekf_range_m(result: CircleRun) -> NDArray[np.float64]:
    """The EKF's 3-D range estimate `(S, T)`."""
    x = result.x_est
    return np.sqrt(x[..., 0] ** 2 + x[..., 1] ** 2 + (x[..., 8] - x[..., 9]) ** 2)


def convergence_time_s(result: CircleRun, threshold_m: float = 1.0) -> float | None:
    """When the filter has converged: the first time after which the position error, averaged
    over the seeds (as the paper's figure averages its noise runs), stays below `threshold_m`.

    None when the averaged error is above the threshold at the last message.
    """
    err = position_error_m(result).mean(axis=0)
    above = np.flatnonzero(err >= threshold_m)
    if above.size == 0:
        return 0.0
    if above[-1] == err.size - 1:
        return None
    return float(result.truth.t_s[above[-1] + 1])


def _finite_or_none(value: float) -> float | None:
    """JSON has no NaN: a metric that does not apply (no RSSI heard) is None."""
    return float(value) if np.isfinite(value) else None


def metrics(
    result: CircleRun, warmup_s: float = 5.0, bearing_min_range_m: float = 1.0
) -> dict[str, object]:
    """The summary the experiment reports: RMSEs after `warmup_s` (bearing: range > 1 m too)."""
    t = result.truth.t_s
    after = t >= warmup_s
    true_rng = result.truth.range_m
    rng_err = ekf_range_m(result)[:, after] - true_rng[after]
    ld_err = result.ld_range_m[:, after] - true_rng[after]
    far = after & (np.linalg.norm(result.truth.rel_body, axis=-1) > bearing_min_range_m)
    b_err = bearing_error_rad(result)[:, far]
    return {
        "ekf_range_rmse_m": float(np.sqrt(np.mean(rng_err**2))),
        "ld_inversion_range_rmse_m": _finite_or_none(np.sqrt(np.mean(ld_err**2))),
        "bearing_rmse_rad": float(np.sqrt(np.mean(b_err**2))),
        "convergence_time_s": convergence_time_s(result),
        "position_rmse_m": float(np.sqrt(np.mean(position_error_m(result)[:, after] ** 2))),
        "health_resets": result.n_reset,
        "warmup_s": warmup_s,
        "range_source": result.scenario.range_source,
        "seeds": list(result.seeds),
    }
