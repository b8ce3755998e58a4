"""The numpy reference of a Brain step: the EKF bank's ingest and the decision, for any batch of
drones, and `NumpyBackend`, the backend built on them.

Every model and policy runs here; the compiled kernels (`companion.core.compiled`) are the
same numbers for the models and policies they implement, and are tested against this code.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core import ekf
from companion.core.backend import ReceptionRow, SingleOut, step_by_rounds
from companion.core.brain_state import (
    SEQ_MODULUS,
    BrainState,
    OwnArrays,
    ReceptionArrays,
    seq_newer,
)
from companion.core.cones import Cones, expansion_angle_rad, uncertainty_margin_m
from companion.core.estimates import (
    command_direction_ne,
    cone_margin_m,
    extrapolated_position,
    own_arrays,
)
from companion.core.frames import ne_to_body
from companion.core.models import Models, TurningProcessModel
from companion.core.orca_task import decide_orca
from companion.core.state import N_STATE, VX_I, VX_JRI, Z_I, Z_J, X, Y
from companion.core.task import decide, towards_centre_ne, weave_direction_ne, weave_on

if TYPE_CHECKING:
    from companion.core.brain import BrainParams


def _turning_predict(
    x: NDArray[np.float64],
    P: NDArray[np.float64],
    dt: NDArray[np.float64],
    yaw_rate: NDArray[np.float64],
    models: Models,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """`ekf.predict` with `TurningProcessModel` (the neighbour's rate taken as 0: its yaw is
    measured in every message); same Q."""
    q = models.process
    turning = TurningProcessModel(q.sigma_qp, q.sigma_qv, q.sigma_qpsi, q.sigma_qz)
    F = turning.jacobian(x, dt, yaw_rate, 0.0)
    x_new = turning.function(x, dt, yaw_rate, 0.0)
    P_new = F @ P @ np.swapaxes(F, -1, -2)
    P_new = 0.5 * (P_new + np.swapaxes(P_new, -1, -2)) + np.diag(turning.noise_var)
    return x_new, P_new


def _flat(a: ArrayLike, shape: tuple[int, ...], dtype: type = float) -> NDArray:
    """`a` broadcast to `shape` and flattened (a view when it can be)."""
    a = np.asarray(a, dtype=dtype)
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    return a.reshape(-1)


def _initial_rows(
    params: BrainParams,
    state: BrainState,
    z_own: NDArray[np.float64],
    rssi: NDArray[np.float64],
    rng: NDArray[np.float64],
    drone: NDArray[np.intp],
    yaw: NDArray[np.float64],
    pos_ne: NDArray[np.float64],
    turn_rad: NDArray[np.float64] | None = None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A new filter for some flat rows: along the own flight direction, at the measured range.

    `z_own`, `rssi`, `rng` are the rows' `(k, ...)`; `drone` `(k,)` indexes the flattened
    drone arrays `yaw` `(D,)`, `pos_ne` `(D, 2)` and `state.direction_ne`. `turn_rad` `(k,)`
    turns each guess about the own drone (the hypotheses' spread).
    """
    models = params.models
    if params.init_guess == "one_metre":
        x0, P0 = ekf.initial_state(z_own, models.own, position_sd_m=params.init_position_sd_m)
        if turn_rad is not None:
            c, s = np.cos(turn_rad), np.sin(turn_rad)
            x0[..., X], x0[..., Y] = (
                c * x0[..., X] - s * x0[..., Y],
                s * x0[..., X] + c * x0[..., Y],
            )
        return x0, P0
    direction = state.direction_ne.reshape(-1, 2)[drone]
    centre = towards_centre_ne(params.task.arena, pos_ne[drone])
    direction = np.where(np.isnan(direction).any(axis=-1, keepdims=True), centre, direction)
    flight_b = ne_to_body(direction, yaw[drone])
    bearing = np.arctan2(flight_b[..., 1], flight_b[..., 0])
    if turn_rad is not None:
        bearing = bearing + turn_rad
    if params.init_distance_m is not None:
        dist = np.full(drone.shape, params.init_distance_m)
    else:
        has_rssi, has_rng = np.isfinite(rssi), np.isfinite(rng)
        with np.errstate(invalid="ignore"):
            inverted = models.rssi.invert(np.where(has_rssi, rssi, models.rssi.pn_dbm))
        measured = np.where(has_rng, rng, np.where(has_rssi, inverted, 1.0))
        diag = params.task.arena.side_m * math.sqrt(2.0)
        dist = np.clip(np.nan_to_num(measured, nan=1.0), 0.1, max(diag, 0.1))
    return ekf.initial_state(
        z_own,
        models.own,
        distance_m=dist,
        bearing_rad=bearing,
        position_sd_m=params.init_position_sd_m,
    )


def ingest(
    params: BrainParams,
    state: BrainState,
    own: OwnArrays,
    rx: ReceptionArrays,
    inplace: bool = False,
) -> tuple[BrainState, dict[str, NDArray]]:
    """EKF predict/update for the slots with an acceptable reception (see the module docstring).

    Only the accepted filters are worked: they are gathered into a flat batch, predicted and
    updated there, and scattered back; a filter is initialised only when its slot is new (or
    the health check resets it). `inplace` is the backends' common signature: numpy always
    returns new arrays.
    """
    shape = state.active.shape
    received = np.broadcast_to(np.asarray(rx.received, dtype=bool), shape)
    seq = np.asarray(rx.seq, dtype=np.int64)
    rx_t = np.asarray(rx.rx_time_s, dtype=float)
    fresh = seq_newer(seq, state.last_seq) & (rx_t >= state.last_rx_s)
    accepted = received & (~state.active | fresh)
    created = accepted & ~state.active
    ignored = received & ~accepted
    n_gated = np.zeros(shape, dtype=np.int64)
    reset = np.zeros(shape, dtype=bool)
    info = {
        "accepted": accepted,
        "ignored": ignored,
        "created": created,
        "n_gated": n_gated,
        "reset": reset,
    }
    rows = np.flatnonzero(accepted)
    if rows.size == 0:
        return state, info

    rows_in = _gather(params, state, own, rx, rows)
    seq_k = _flat(seq, shape, np.int64)[rows]
    rx_t_k = _flat(rx_t, shape)[rows]
    x = state.x.copy()
    P = state.P.copy()
    K = params.hypotheses
    if K == 1:
        x_k, P_k, gated_k, reset_k, _ = _filter_rows(
            params, state, state.x.reshape(-1, N_STATE)[rows],
            state.P.reshape(-1, N_STATE, N_STATE)[rows], rows_in,
        )  # fmt: skip
    else:
        x_k, P_k, gated_k, reset_k, state = _filter_hypotheses(params, state, rows, rows_in)
    x.reshape(-1, N_STATE)[rows] = x_k
    P.reshape(-1, N_STATE, N_STATE)[rows] = P_k
    active = state.active | accepted
    last_rx_s = state.last_rx_s.copy()
    last_rx_s.reshape(-1)[rows] = rx_t_k
    last_seq = state.last_seq.copy()
    last_seq.reshape(-1)[rows] = seq_k % SEQ_MODULUS
    n_gated.reshape(-1)[rows] = gated_k
    reset.reshape(-1)[rows] = reset_k
    new = state._replace(x=x, P=P, active=active, last_rx_s=last_rx_s, last_seq=last_seq)
    return new, info


class _RowsIn(NamedTuple):
    """What `ingest` gathered for its accepted flat rows `(k, ...)` (see `_initial_rows`)."""

    z_own: NDArray[np.float64]
    rssi: NDArray[np.float64]
    rng: NDArray[np.float64]
    drone: NDArray[np.intp]
    yaw: NDArray[np.float64]
    pos_ne: NDArray[np.float64] | None
    new: NDArray[np.bool_]  #: the slot is new: start its filter before the update
    dt: NDArray[np.float64]
    yaw_rate: NDArray[np.float64] | None = None  #: own yaw rate per row (yaw_rate_model)


def _gather(
    params: BrainParams, state: BrainState, own: OwnArrays, rx: ReceptionArrays, rows: NDArray
) -> _RowsIn:
    """The accepted flat `rows`' inputs to the filters: own state per drone, reception per
    slot, the own-state measurement rows, and each filter's dt since its last message."""
    shape = state.active.shape
    batch_shape, n_slots = shape[:-1], shape[-1]
    drone = rows // n_slots
    vx, vy, yaw, height, north, east = (_flat(a, batch_shape) for a in own[:6])
    rate = None
    if params.yaw_rate_model and own.yaw_rate_radps is not None:
        rate = _flat(own.yaw_rate_radps, batch_shape)[drone]
    rx_t_k = _flat(np.asarray(rx.rx_time_s, dtype=float), shape)[rows]
    rssi = _flat(rx.rssi_dbm, shape)[rows]
    rng = _flat(rx.range_m, shape)[rows]
    z_own = params.models.own.measure(
        np.stack([vx[drone], vy[drone]], axis=-1),
        np.stack([_flat(rx.vx_body_mps, shape)[rows], _flat(rx.vy_body_mps, shape)[rows]], -1),
        _flat(rx.yaw_rad, shape)[rows],
        yaw[drone],
        _flat(rx.height_m, shape)[rows],
        height[drone],
    )
    pos_ne = None
    if params.init_guess != "one_metre":
        pos_ne = np.stack([north, east], axis=-1)
    last_rx = state.last_rx_s.reshape(-1)[rows]
    was_active = state.active.reshape(-1)[rows]
    dt = np.clip(np.where(was_active, rx_t_k - last_rx, 0.0), 0.0, params.silence_timeout_s)
    return _RowsIn(z_own, rssi, rng, drone, yaw, pos_ne, ~was_active, dt, rate)


def _filter_rows(
    params: BrainParams,
    state: BrainState,
    x_rows: NDArray[np.float64],
    P_rows: NDArray[np.float64],
    r: _RowsIn,
    turn_rad: NDArray[np.float64] | None = None,
) -> tuple[NDArray, NDArray, NDArray, NDArray, NDArray | None]:
    """Predict, start new filters, update, health-check some flat rows of filters.

    Returns x, P, gated rows and resets per row, and (with `turn_rad`, for the hypotheses) the
    log-likelihood of each row's range measurement at its prediction (0 without one).
    """
    models = params.models
    if r.yaw_rate is None:
        x_prior, P_prior = ekf.predict(x_rows, P_rows, r.dt, models.process)
    else:
        x_prior, P_prior = _turning_predict(x_rows, P_rows, r.dt, r.yaw_rate, models)

    def start(idx: NDArray[np.intp]) -> tuple[NDArray, NDArray]:
        turn = None if turn_rad is None else turn_rad[idx]
        return _initial_rows(
            params, state, r.z_own[idx], r.rssi[idx], r.rng[idx], r.drone[idx], r.yaw, r.pos_ne,
            turn,
        )  # fmt: skip

    if r.new.any():
        c = np.flatnonzero(r.new)
        x_prior[c], P_prior[c] = start(c)
    obs = [ekf.Observation(models.own, r.z_own)]
    ranges = []
    for model, value, has in ((models.rssi, r.rssi, np.isfinite(r.rssi)),
                              (models.uwb, r.rng, np.isfinite(r.rng))):  # fmt: skip
        if has.any():  # a range row no accepted filter carries would change nothing
            z = np.where(has, value, 0.0)[:, None]
            ranges.append(ekf.Observation(model, z, None if has.all() else has, params.gate_chi2))
    loglik = None
    if turn_rad is not None:
        loglik = sum(
            (ekf.log_likelihood(x_prior, P_prior, o) for o in ranges), np.zeros(len(x_rows))
        )
    upd = ekf.update(x_prior, P_prior, obs + ranges)
    health = ekf.health_check(upd.x, upd.P, upd.x, upd.P)
    x_k, P_k = upd.x, upd.P
    if health.reset.any():
        b = np.flatnonzero(health.reset)
        x_k[b], P_k[b] = start(b)
    return x_k, P_k, upd.n_gated, health.reset, loglik


def _filter_hypotheses(
    params: BrainParams, state: BrainState, rows: NDArray[np.intp], r: _RowsIn
) -> tuple[NDArray, NDArray, NDArray, NDArray, BrainState]:
    """`_filter_rows` for all K hypotheses of each row; the best-fitting one is the estimate.

    Each hypothesis' log-likelihood fades by exp(-dt / hypothesis_memory_s) and adds this
    message's; a new or reset hypothesis starts at the row's worst, so it must earn its place.
    """
    K = params.hypotheses
    k = rows.size
    hx = state.hx.reshape(-1, K, N_STATE)
    hP = state.hP.reshape(-1, K, N_STATE, N_STATE)
    hll = state.hll.reshape(-1, K)
    tiled = _RowsIn(
        *(np.repeat(a, K, axis=0) for a in (r.z_own, r.rssi, r.rng, r.drone)),
        r.yaw, r.pos_ne, np.repeat(r.new, K), np.repeat(r.dt, K),
        None if r.yaw_rate is None else np.repeat(r.yaw_rate, K),
    )  # fmt: skip
    turn = np.tile(2.0 * np.pi * np.arange(K) / K, k)
    x_h, P_h, gated_h, reset_h, ll = _filter_rows(
        params, state, hx[rows].reshape(k * K, N_STATE),
        hP[rows].reshape(k * K, N_STATE, N_STATE), tiled, turn,
    )  # fmt: skip
    fade = np.exp(-r.dt / params.hypothesis_memory_s)[:, None]
    score = np.where(r.new[:, None], 0.0, hll[rows] * fade) + ll.reshape(k, K)
    reset_kk = reset_h.reshape(k, K)
    if reset_kk.any():
        score = np.where(reset_kk, score.min(axis=1, keepdims=True), score)
    best = np.argmax(score, axis=1)
    x_h = x_h.reshape(k, K, N_STATE)
    P_h = P_h.reshape(k, K, N_STATE, N_STATE)
    new_hx, new_hP, new_hll = state.hx.copy(), state.hP.copy(), state.hll.copy()
    new_hx.reshape(-1, K, N_STATE)[rows] = x_h
    new_hP.reshape(-1, K, N_STATE, N_STATE)[rows] = P_h
    new_hll.reshape(-1, K)[rows] = score
    pick = np.arange(k)
    return (
        x_h[pick, best],
        P_h[pick, best],
        gated_h.reshape(k, K)[pick, best],
        reset_kk.any(axis=1),
        state._replace(hx=new_hx, hP=new_hP, hll=new_hll),
    )


def _with_plausible_cones(
    params: BrainParams, state: BrainState, age: NDArray[np.float64], cones: Cones
) -> Cones:
    """The slots' cones followed by one per hypothesis `(..., S + S K)`; a hypothesis' cone is
    active when its fading log-likelihood is within `cones.plausible_nats` of its slot's best.

    Each is built like the chosen estimate's (extrapolated by the slot's age, eq. 8-12, with
    the uncertainty margin when that is on), from the hypothesis' own filter.
    """
    cp = params.cones
    hx, hll = state.hx, state.hll  # (..., S, K, 10), (..., S, K)
    vel = hx[..., VX_JRI : VX_JRI + 2]
    pos = hx[..., X : Y + 1] + (vel - hx[..., VX_I : VX_I + 2]) * age[..., None, None]
    dz = hx[..., Z_J] - hx[..., Z_I]
    rng = np.sqrt(pos[..., 0] ** 2 + pos[..., 1] ** 2 + dz**2)
    margin = None
    if cp.uncertainty_sigmas > 0:
        cov = state.hP[..., X : Y + 1, X : Y + 1]
        margin = uncertainty_margin_m(pos, cov, cp.uncertainty_sigmas, cp.uncertainty_cap_m)
    alpha = expansion_angle_rad(rng, cp.radius_m, params.epsilon_alpha_m, cp.kappa_alpha, margin)
    plausible = hll >= hll.max(axis=-1, keepdims=True) - cp.plausible_nats
    active = state.active[..., None] & plausible
    lead = active.shape[:-2]
    n = active.shape[-2] * active.shape[-1]
    axis = np.arctan2(pos[..., 1], pos[..., 0]).reshape(*lead, n)
    return Cones(
        np.concatenate([cones.apex_mps, vel.reshape(*lead, n, 2)], axis=-2),
        np.concatenate([cones.axis_rad, axis], axis=-1),
        np.concatenate([cones.half_angle_rad, 0.5 * alpha.reshape(*lead, n)], axis=-1),
        np.concatenate([np.asarray(cones.active, dtype=bool), active.reshape(*lead, n)], axis=-1),
    )


def decide_step(
    params: BrainParams, state: BrainState, t_s: float, own: OwnArrays
) -> tuple[BrainState, NDArray[np.float64], NDArray[np.int8], dict[str, NDArray]]:
    """Cones from the (extrapolated) estimates, the room task, the speed clamp.

    With `cones.uncertainty_sigmas` > 0 each neighbour's cone is widened by its own margin
    (`cones.uncertainty_margin_m`, from the filter's x-y covariance), computed here as a
    per-neighbour array before the cones are built.
    """
    cp = params.cones
    weave = weave_on(params.task)
    vx, vy, yaw, height, north, east = own_arrays(own)[:6]
    x = state.x
    age = np.clip(t_s - state.last_rx_s, 0.0, params.silence_timeout_s)
    age = np.where(state.active, age, 0.0)
    rel_vel = x[..., VX_JRI : VX_JRI + 2]
    rel_pos = extrapolated_position(state, age)
    dz = x[..., Z_J] - x[..., Z_I]
    rng = np.sqrt(rel_pos[..., 0] ** 2 + rel_pos[..., 1] ** 2 + dz**2)
    eps = params.epsilon_alpha_m
    margin = cone_margin_m(params, state, rel_pos) if cp.uncertainty_sigmas > 0 else None
    alpha = expansion_angle_rad(rng, cp.radius_m, eps, cp.kappa_alpha, margin)
    # the cones of `build_cones` (eq. 8-12), from arrays that already have the batch shape
    cones = Cones(rel_vel, np.arctan2(rel_pos[..., 1], rel_pos[..., 0]), 0.5 * alpha, state.active)
    if cp.plausible_nats > 0 and state.hx is not None:
        cones = _with_plausible_cones(params, state, age, cones)
    pos_ne = np.stack([north, east], axis=-1)
    prev_dir = command_direction_ne(params, state, pos_ne)
    if weave:
        prev_dir, clock = weave_direction_ne(params.task, prev_dir, t_s, state.clock_s)
        state = state._replace(clock_s=clock)
    own_vel = np.stack([vx, vy], -1)
    if params.task.policy == "orca":  # reciprocal velocity obstacles instead of the cones
        out = decide_orca(
            params.task, params.orca, 2 * cp.radius_m, rel_pos, rel_vel, state.active, own_vel,
            pos_ne, yaw, prev_dir,
        )  # fmt: skip
    else:
        out = decide(params.task, cp, cones, own_vel, pos_ne, yaw, prev_dir)
    cmd = out.command_body_mps
    speed = np.hypot(cmd[..., 0], cmd[..., 1])[..., None]
    limit = params.max_command_speed_mps
    cmd = np.where(speed > limit, cmd * (limit / np.maximum(speed, 1e-12)), cmd)
    info = {
        "rel_pos_body_m": rel_pos,
        "rel_vel_body_mps": rel_vel,
        "range_m": rng,
        "bearing_rad": cones.axis_rad,
        "cone_alpha_rad": alpha,
        "n_rejected": out.n_rejected,
        "wall_distance_m": out.wall.distance_m,
        "velocity_in_cones": out.velocity_in_cones,
    }
    return state._replace(direction_ne=out.direction_ne), cmd, out.rule, info


class NumpyBackend:
    """The reference backend: every model and policy, on numpy (see `backend.Backend`)."""

    name = "numpy"
    updates_in_place = False

    def __init__(self, params: BrainParams) -> None:
        self.params = params

    def ingest(
        self, state: BrainState, own: OwnArrays, rx: ReceptionArrays, inplace: bool = False
    ) -> tuple[BrainState, dict[str, NDArray]]:
        return ingest(self.params, state, own, rx)

    def decide(
        self, state: BrainState, t_s: float, own: OwnArrays
    ) -> tuple[BrainState, NDArray[np.float64], NDArray[np.int8], dict[str, NDArray]]:
        return decide_step(self.params, state, t_s, own)

    def step_single(
        self, state: BrainState, t_s: float, own: OwnArrays, rec: list[ReceptionRow]
    ) -> tuple[BrainState, SingleOut]:
        return step_by_rounds(self, self.params, state, t_s, own, rec)
