"""The posterior Cramer-Rao bound of the relative position, along a run's true trajectory.

For x_{k+1} = f(x_k) + w_k (w ~ N(0, Q)) and z_k = h(x_k) + v_k (v ~ N(0, R)), the Fisher
information of the whole state obeys (Tichavsky, Muravchik, Nehorai 1998, additive Gaussian
noise) J_{k+1} = (Q + F J_k^-1 F^T)^-1 + H^T R^-1 H, with the Jacobians F, H evaluated on the
true states; steps without a message keep only the prediction. Its inverse bounds the mean
square error of any estimator: [J^-1]_{xy} for the relative position, whose trace's square root
is the RMSE bound compared with the filters' errors.

The models are the filter's (`companion.core.models`: the process model of eq. 4, the own-state
rows and the RSSI or UWB range of eq. 5 with the simulator's noises), the prior is the filter's
start covariance, but the process noise is the truth's (`true_process`): how much the true
velocities and yaws change between two messages along this run, with positions integrating them
exactly. The filter's Q of eq. 7 (0.5 m/s per message) is a tuning, far above what the vehicles
do; a bound built on it would be no bound (the filter beats it). The
state along a batch run is rebuilt from its recorded true trajectory (`simulate(...,
with_series=True)`: positions and yaws; velocities by differences of positions).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.frames import ne_to_body
from companion.core.models import Models, OwnStateModel, ProcessModel, RssiModel, UwbRangeModel
from companion.core.state import N_STATE, PSI_I, PSI_J, VX_I, VX_JRI, VY_I, VY_JRI, Z_I, Z_J, X, Y
from sitl_harness.batch.simulator import Cell, simulate

Radio = Literal["rssi", "uwb"]
DEFAULT_MODELS = Models()  #: the paper's models and noises


def information_step(
    J: NDArray[np.float64],
    F: NDArray[np.float64],
    Q: NDArray[np.float64],
    H: NDArray[np.float64] | None,
    R: NDArray[np.float64] | None,
) -> NDArray[np.float64]:
    """One step of the recursion for a batch `(..., n, n)`; `H`, `R` None: no measurement."""
    P_pred = F @ np.linalg.inv(J) @ np.swapaxes(F, -1, -2) + Q
    J_new = np.linalg.inv(P_pred)
    if H is not None and R is not None:
        J_new = J_new + np.swapaxes(H, -1, -2) @ np.linalg.solve(R, H)
    return 0.5 * (J_new + np.swapaxes(J_new, -1, -2))


def information_recursion(
    J0: ArrayLike,
    F: ArrayLike,
    Q: ArrayLike,
    H: ArrayLike,
    R: ArrayLike,
    measured: ArrayLike,
) -> NDArray[np.float64]:
    """J_k for k = 0..T (J_0 = `J0`) from per-step F `(T, ..., n, n)`, H `(T, ..., m, n)`, R
    `(m, m)` or per step, Q `(n, n)`, and which steps carried a measurement `(T, ...)`."""
    J = np.asarray(J0, dtype=float)
    F, H = np.asarray(F, dtype=float), np.asarray(H, dtype=float)
    Q, R = np.asarray(Q, dtype=float), np.asarray(R, dtype=float)
    meas = np.asarray(measured, dtype=bool)
    out = [J]
    for k in range(F.shape[0]):
        Rk = R[k] if R.ndim > 2 else R
        with_meas = information_step(J, F[k], Q, H[k], Rk)
        without = information_step(J, F[k], Q, None, None)
        J = np.where(meas[k][..., None, None], with_meas, without)
        out.append(J)
    return np.stack(out)


def position_bound_m(J: ArrayLike) -> NDArray[np.float64]:
    """sqrt(trace of the relative position block of J^-1) `(...,)`: the position RMSE bound."""
    cov = np.linalg.inv(np.asarray(J, dtype=float))
    return np.sqrt(cov[..., X, X] + cov[..., Y, Y])


def true_states(
    t_s: ArrayLike, pos_ne_m: ArrayLike, yaw_rad: ArrayLike, height_m: float, rx: int, tx: int
) -> NDArray[np.float64]:
    """The 10-state of neighbour `tx` in drone `rx`'s filter at every recorded tick `(T, 10)`."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(pos_ne_m, dtype=float)
    yaw = np.asarray(yaw_rad, dtype=float)
    vel = np.gradient(p, t, axis=0)  # (T, N, 2) true velocities, by differences
    x = np.zeros((t.size, N_STATE))
    x[:, X : Y + 1] = ne_to_body(p[:, tx] - p[:, rx], yaw[:, rx])
    x[:, VX_I : VX_I + 2] = ne_to_body(vel[:, rx], yaw[:, rx])
    x[:, VX_JRI : VX_JRI + 2] = ne_to_body(vel[:, tx], yaw[:, rx])
    x[:, PSI_J], x[:, PSI_I] = yaw[:, tx], yaw[:, rx]
    x[:, Z_J] = x[:, Z_I] = height_m
    return x


def true_process(x_true: NDArray[np.float64], ticks_per_message: int) -> ProcessModel:
    """Process noise SDs of the truth: RMS change of velocity and yaw states over one message
    interval along `x_true` `(T, 10)` (position and height SDs ~0: they follow exactly)."""
    step = x_true[ticks_per_message:] - x_true[:-ticks_per_message]
    if step.shape[0] == 0:
        return ProcessModel(1e-4, 1e-3, 1e-3, 1e-4)
    vel = step[:, [VX_I, VY_I, VX_JRI, VY_JRI]]
    yaw = np.angle(np.exp(1j * step[:, [PSI_J, PSI_I]]))
    floor = 1e-3
    return ProcessModel(
        sigma_qp=1e-4,
        sigma_qv=max(float(np.sqrt(np.mean(vel**2))), floor),
        sigma_qpsi=max(float(np.sqrt(np.mean(yaw**2))), floor),
        sigma_qz=1e-4,
    )


def pair_bound_m(
    x_true: NDArray[np.float64],
    message_ticks: NDArray[np.bool_],
    dt_s: float,
    radio: Radio,
    models: Models = DEFAULT_MODELS,
    position_sd_m: float = 5.0,
    process: ProcessModel | None = None,
) -> NDArray[np.float64]:
    """The position RMSE bound `(T,)` of one pair along `x_true` `(T, 10)`, messages on the ticks
    `message_ticks` `(T,)` (tick 0 starts the filter with the filter's own prior); `process`:
    the process noise (default: the filter's own Q, eq. 7)."""
    T = x_true.shape[0]
    own = models.own
    var0 = np.empty(N_STATE)
    var0[[X, Y]] = position_sd_m**2
    r_own = own.noise_var
    var0[[VX_I, VY_I, VX_JRI, VY_JRI]] = r_own[0]
    var0[[PSI_J, PSI_I]] = r_own[4:6]
    var0[[Z_J, Z_I]] = r_own[6:8]
    J0 = np.diag(1.0 / var0)
    rng_model = models.rssi if radio == "rssi" else models.uwb
    H = np.concatenate([own.jacobian(x_true[1:]), rng_model.jacobian(x_true[1:])], axis=-2)
    R = np.diag(np.concatenate([own.noise_var, rng_model.noise_var]))
    # the process model by message intervals: F accumulates dt over the ticks since the last one
    proc = process or models.process
    F = proc.jacobian(x_true[1:], dt_s)
    Q_tick = np.diag(proc.noise_var)
    Js = [J0]
    J = J0
    pending_F = np.eye(N_STATE)
    for k in range(1, T):
        pending_F = F[k - 1] @ pending_F
        if message_ticks[k]:  # one predict (Q once, as the filter) and one update per message
            J = information_step(J, pending_F, Q_tick, H[k - 1], R)
            pending_F = np.eye(N_STATE)
        Js.append(J)  # held between messages
    return position_bound_m(np.stack(Js))


def position_errors_m(run: dict, rx: int, tx: int) -> NDArray[np.float64]:
    """|estimated - true| relative position `(T,)` of one pair of a `with_series` run (NaN where
    there was no estimate), from its range and bearing error series."""
    p = np.asarray(run["pos_ne_m"], dtype=float)
    r_true = np.linalg.norm(p[:, tx] - p[:, rx], axis=-1)
    pair = next(q for q in run["pairs"] if q["rx"] == rx and q["tx"] == tx)
    r_est = r_true + np.asarray(pair["range_err_m"], dtype=float)
    db = np.asarray(pair["bearing_err_rad"], dtype=float)
    return np.sqrt(np.maximum(r_est**2 + r_true**2 - 2 * r_est * r_true * np.cos(db), 0.0))


def run_bounds(
    run: dict,
    height_m: float,
    dt_s: float,
    ticks_per_message: int,
    radio: Radio,
    models: Models = DEFAULT_MODELS,
) -> dict[tuple[int, int], tuple[NDArray[np.float64], NDArray[np.float64]]]:
    """Per ordered pair (rx, tx) of a `with_series` batch run: (filter position error, bound),
    both `(T,)`; drone tx transmits on ticks k with k % P == tx % P (the simulator's phases;
    every message assumed delivered, so the bound is if anything too low)."""
    t = np.asarray(run["t_s"], dtype=float)
    n = np.asarray(run["pos_ne_m"]).shape[1]
    ticks = np.arange(t.size)
    out = {}
    for rx in range(n):
        for tx in range(n):
            if rx == tx:
                continue
            x = true_states(t, run["pos_ne_m"], run["yaw_rad"], height_m, rx, tx)
            sends = ticks % ticks_per_message == tx % ticks_per_message
            proc = true_process(x, ticks_per_message)
            bound = pair_bound_m(x, sends, dt_s, radio, models, process=proc)
            out[(rx, tx)] = (position_errors_m(run, rx, tx), bound)
    return out


class BoundRatio(NamedTuple):
    """Localization RMSE over the bound, pooled over every ordered pair and run after `after_s`."""

    samples: int
    rmse_m: float
    pcrb_m: float

    @property
    def ratio(self) -> float:
        return self.rmse_m / self.pcrb_m if self.pcrb_m > 0 else float("nan")


def rmse_over_bound(
    runs: list[dict], height_m: float, dt_s: float, ticks_per_message: int, radio: Radio,
    after_s: float, models: Models = DEFAULT_MODELS,
) -> BoundRatio:  # fmt: skip
    """sqrt(mean err^2) and sqrt(mean bound^2) of `with_series` runs after `after_s` (converged):
    the samples where a filter had an estimate, of every ordered pair."""
    err2, bound2 = [np.empty(0)], [np.empty(0)]
    for run in runs:
        t = np.asarray(run["t_s"])
        bounds = run_bounds(run, height_m, dt_s, ticks_per_message, radio, models)
        for err, bound in bounds.values():
            late = (t > after_s) & np.isfinite(err)
            err2.append(err[late] ** 2)
            bound2.append(bound[late] ** 2)
    e, b = np.concatenate(err2), np.concatenate(bound2)
    if e.size == 0:
        return BoundRatio(0, float("nan"), float("nan"))
    return BoundRatio(int(e.size), float(np.sqrt(e.mean())), float(np.sqrt(b.mean())))


def cell_models(cell: Cell) -> Models | None:
    """The models with the cell's true noises (own state, RSSI or UWB), or None where the bound
    does not apply: a radio measuring both, or a noise of zero (infinite information)."""
    sim, ch = cell.sim, cell.channel
    noises = (sim.sigma_v_mps, sim.sigma_psi_rad, sim.sigma_z_m)
    noises += (ch.rssi_noise_db,) if ch.measure == "rssi" else (ch.uwb_noise_m,)
    if ch.measure not in ("rssi", "uwb") or min(noises) <= 0:
        return None
    return Models(
        own=OwnStateModel(sim.sigma_v_mps, sim.sigma_psi_rad, sim.sigma_z_m),
        rssi=RssiModel(ch.pn_dbm, ch.gamma, ch.rssi_noise_db),
        uwb=UwbRangeModel(ch.uwb_noise_m),
    )


def cell_bound_ratio(cell: Cell, seeds: list[int], seconds: float, after_s: float) -> BoundRatio:
    """Fly the first `seconds` of the cell's runs of `seeds` again with series (the same seeds
    fly the same first seconds) and compare their localization error with the bound built on
    the cell's true noises (`cell_models`; NaN where it does not apply)."""
    models = cell_models(cell)
    if models is None:
        return BoundRatio(0, float("nan"), float("nan"))
    sim = dataclasses.replace(cell.sim, duration_s=min(seconds, cell.sim.duration_s))
    runs = simulate(dataclasses.replace(cell, sim=sim), seeds, with_series=True)
    return rmse_over_bound(
        runs, sim.height_m, sim.control_dt_s, sim.ticks_per_message, cell.channel.measure,
        after_s, models,
    )  # fmt: skip
