"""The Brain: one drone's decision-maker, (time, own state, receptions) -> velocity command.

Both the daemon and the batch simulator drive exactly this code:

- `BatchBrain(params, batch_shape, n_slots)` steps many drones at once (e.g. R runs x N drones),
  with slot indices chosen by the caller (the batch simulator puts neighbour j in slot j; its
  `n_slots` overrides `params.n_slots`, and `select(rows)` drops finished runs):
  `.step(t_s, OwnArrays, ReceptionArrays) -> BatchOutput` (command `(..., 2)` in the body frame,
  rule codes `(...,)`, diagnostics). At most one reception per slot per step.
- `Brain(params, own_id)` is one drone: a thin sender-id -> slot mapping over the same batched
  kernel (batch shape `()`), so the two cannot diverge. `.step(t_s, own, receptions)` returns a
  `VelocityCommand` and `BrainDiagnostics`. Several receptions from one sender in one step are
  fed to the kernel in rounds, oldest first.

One step, per drone (all batched, no loop over drones or slots):

1. expire: a slot whose last accepted message is older than `silence_timeout_s` is freed;
2. ingest: a reception is accepted if its slot is free (a new neighbour: the filter starts with
   the position guess along the own flight direction, at the measured range) or if its sequence
   number is newer (RFC 1982 serial arithmetic on uint32, as the wire format) and its receive
   time not older than the last one; duplicates and older messages are ignored and counted.
   Accepted slots predict by their own dt (time since that neighbour's previous message, not a
   fixed 0.2 s), then update with the own-state rows and whatever range the reception carries
   (RSSI and/or UWB, NaN = absent), then the health check resets broken filters. The own
   state given to this step stands for the own state at every reception time in it. With
   `hypotheses` K > 1 each slot runs K such filters and the best-fitting one is the estimate;
3. decide: the estimates are extrapolated to `t_s` with the estimated relative velocity, the
   cones are built (eq. 8-12), the room task picks the command (sec. 5.1, `companion.core.task`)
   and its speed is clamped to `max_command_speed_mps` (2 m/s, as the paper's implementation).
   The first command, before any rule, is towards the arena centre.

Own-state fields: velocity in the body frame (x fwd, y right), NED yaw, height up, and local
north/east position (for the wall rule). Estimates are in the own body frame at reception time.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core import compiled, ekf
from companion.core.cones import ConeParams, Cones, expansion_angle_rad, uncertainty_margin_m
from companion.core.frames import ne_to_body
from companion.core.models import Models, TurningProcessModel
from companion.core.orca import OrcaParams
from companion.core.orca_task import decide_orca
from companion.core.state import N_STATE, VX_I, VX_JRI, Z_I, Z_J, X, Y
from companion.core.task import (
    TaskParams,
    decide,
    towards_centre_ne,
    weave_direction_ne,
    weave_on,
)
from companion.core.types import OwnState, Reception, Rule, VelocityCommand

SEQ_MODULUS = 2**32


@dataclass(frozen=True)
class BrainParams:
    """Everything one Brain needs: EKF models, cones, task, slots and limits (paper defaults).

    `init_guess`: "flight_direction" (sec. 6.1: the first position guess lies along the own
    flight direction, at `init_distance_m` or, when None, at the measured range - UWB, else the
    RSSI inverted through the log-distance model - clipped to [0.1 m, the arena's diagonal]) or
    "one_metre" (x = y = 1 m, sec. 3.5). `gate_chi2` turns on the range innovation gate.

    `hypotheses` (beyond the paper, default 1 = the paper's single filter): K > 1 runs K EKFs per
    neighbour, started at the first guess turned by 2 pi k / K, all fed the same messages; the
    one whose ranges fitted best (log-likelihood, forgetting over `hypothesis_memory_s`) is the
    estimate the cones use. Range-only estimates are ambiguous until the drones turn (the mirror
    image fits as well): K filters keep the right answer in play instead of one wrong guess.
    """

    models: Models = field(default_factory=Models)
    gate_chi2: float | None = None
    init_guess: Literal["flight_direction", "one_metre"] = "flight_direction"
    init_distance_m: float | None = None
    init_position_sd_m: float = 5.0
    cones: ConeParams = field(default_factory=ConeParams)
    task: TaskParams = field(default_factory=TaskParams)
    orca: OrcaParams = field(default_factory=OrcaParams)  #: with task.policy = "orca"
    n_slots: int = 8
    silence_timeout_s: float = 2.0
    max_command_speed_mps: float = 2.0
    hypotheses: int = 1
    hypothesis_memory_s: float = 5.0
    #: predict with the own yaw rate (`models.TurningProcessModel`: the own body frame turns)
    #: instead of eq. 4's constant headings; needs `OwnArrays.yaw_rate_radps`
    yaw_rate_model: bool = False

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.hypotheses, int) and 1 <= self.hypotheses <= 16):
            problems.append(f"hypotheses must be an integer 1..16, got {self.hypotheses!r}")
        if not self.hypothesis_memory_s > 0:
            problems.append(f"hypothesis_memory_s must be > 0, got {self.hypothesis_memory_s}")
        if not (isinstance(self.n_slots, int) and self.n_slots >= 1):
            problems.append(f"n_slots must be an integer >= 1, got {self.n_slots!r}")
        if not self.silence_timeout_s > 0:
            problems.append(f"silence_timeout_s must be > 0, got {self.silence_timeout_s}")
        if not self.max_command_speed_mps > 0:
            problems.append(f"max_command_speed_mps must be > 0, got {self.max_command_speed_mps}")
        if self.init_guess not in ("flight_direction", "one_metre"):
            problems.append(f"init_guess must be flight_direction|one_metre: {self.init_guess!r}")
        if self.init_distance_m is not None and not self.init_distance_m > 0:
            problems.append(f"init_distance_m must be > 0, got {self.init_distance_m}")
        if self.gate_chi2 is not None and not self.gate_chi2 > 0:
            problems.append(f"gate_chi2 must be > 0, got {self.gate_chi2}")
        if problems:
            raise ValueError("bad Brain parameters: " + "; ".join(problems))

    @functools.cached_property
    def epsilon_alpha_m(self) -> float:
        """The cone margin in use (eq. 14 at half the arena side unless given)."""
        return self.cones.resolve_epsilon(self.task.arena.side_m)


class OwnArrays(NamedTuple):
    """Own state of every drone in the batch, each `(...)` (see the module docstring)."""

    vx_body_mps: ArrayLike
    vy_body_mps: ArrayLike
    yaw_rad: ArrayLike
    height_m: ArrayLike
    north_m: ArrayLike
    east_m: ArrayLike
    #: the autopilot's yaw rate (rad/s); used by the filter only with `yaw_rate_model`
    yaw_rate_radps: ArrayLike | None = None


class ReceptionArrays(NamedTuple):
    """At most one reception per drone and slot, each `(..., n_slots)`; `received` masks them."""

    received: ArrayLike  #: bool
    seq: ArrayLike  #: sender's sequence number (uint32 serial arithmetic)
    vx_body_mps: ArrayLike  #: the neighbour's own body-frame velocity, as it sent it
    vy_body_mps: ArrayLike
    yaw_rad: ArrayLike
    height_m: ArrayLike
    rx_time_s: ArrayLike
    rssi_dbm: ArrayLike  #: NaN when not measured
    range_m: ArrayLike  #: NaN when not measured

    @classmethod
    def empty(cls, batch_shape: tuple[int, ...], n_slots: int) -> ReceptionArrays:
        """Nothing received: all masks False, ranges NaN."""
        shape = (*batch_shape, n_slots)
        z = np.zeros(shape)
        nan = np.full(shape, np.nan)
        return cls(np.zeros(shape, bool), np.zeros(shape, np.int64), z, z, z, z, z, nan, nan)


class BrainState(NamedTuple):
    """The whole memory of a batch of Brains."""

    x: NDArray[np.float64]  #: (..., S, 10) filter states
    P: NDArray[np.float64]  #: (..., S, 10, 10)
    active: NDArray[np.bool_]  #: (..., S) slot holds a neighbour
    last_rx_s: NDArray[np.float64]  #: (..., S) receive time of the last accepted message
    last_seq: NDArray[np.int64]  #: (..., S)
    direction_ne: NDArray[np.float64]  #: (..., 2) remembered command direction (NaN: none yet)
    #: with `hypotheses` K > 1: every hypothesis' filter (..., S, K, 10) and (..., S, K, 10, 10),
    #: and its fading range log-likelihood (..., S, K); x and P above are the chosen one's
    hx: NDArray[np.float64] | None = None
    hP: NDArray[np.float64] | None = None
    hll: NDArray[np.float64] | None = None
    #: with the start manoeuvre (`TaskParams.start_weave_s`): each drone's first and previous
    #: decision times (..., 2); None otherwise
    clock_s: NDArray[np.float64] | None = None


class BatchDiagnostics(NamedTuple):
    """What one step did, for logs and plots (per drone `(...)`, per slot `(..., S)`)."""

    x: NDArray[np.float64]  #: (..., S, 10) estimates after this step's updates
    P: NDArray[np.float64]  #: (..., S, 10, 10)
    active: NDArray[np.bool_]  #: (..., S)
    rel_pos_body_m: NDArray[np.float64]  #: (..., S, 2) estimate extrapolated to t_s
    rel_vel_body_mps: NDArray[np.float64]  #: (..., S, 2) neighbour velocity in the own frame
    range_m: NDArray[np.float64]  #: (..., S) estimated range (eq. 1)
    bearing_rad: NDArray[np.float64]  #: (..., S) estimated bearing (eq. 2) = cone axis
    cone_alpha_rad: NDArray[np.float64]  #: (..., S) expansion angle (eq. 12)
    accepted: NDArray[np.bool_]  #: (..., S) receptions used this step
    ignored: NDArray[np.bool_]  #: (..., S) receptions dropped (duplicate / older)
    created: NDArray[np.bool_]  #: (..., S) slots started this step
    freed: NDArray[np.bool_]  #: (..., S) slots freed by silence this step
    n_gated: NDArray[np.int64]  #: (..., S) range rows dropped by the gate this step
    reset: NDArray[np.bool_]  #: (..., S) filters reset by the health check this step
    rule: NDArray[np.int8]  #: (...,) `Rule` code
    n_rejected: NDArray[np.int64]  #: (...,) escape candidates rejected
    wall_distance_m: NDArray[np.float64]  #: (...,)
    velocity_in_cones: NDArray[np.bool_]  #: (...,)


class BatchOutput(NamedTuple):
    command_body_mps: NDArray[np.float64]  #: (..., 2)
    rule: NDArray[np.int8]  #: (...,)
    diagnostics: BatchDiagnostics


def initial_state(batch_shape: tuple[int, ...], n_slots: int, hypotheses: int = 1) -> BrainState:
    """Empty slots and no command direction yet."""
    shape = (*batch_shape, n_slots)
    state = BrainState(
        x=np.zeros((*shape, N_STATE)),
        P=np.broadcast_to(np.eye(N_STATE), (*shape, N_STATE, N_STATE)).copy(),
        active=np.zeros(shape, bool),
        last_rx_s=np.full(shape, -np.inf),
        last_seq=np.zeros(shape, np.int64),
        direction_ne=np.full((*batch_shape, 2), np.nan),
    )
    if hypotheses > 1:
        k = (*shape, hypotheses)
        state = state._replace(
            hx=np.zeros((*k, N_STATE)),
            hP=np.broadcast_to(np.eye(N_STATE), (*k, N_STATE, N_STATE)).copy(),
            hll=np.zeros(k),
        )
    return state


def seq_newer(a: ArrayLike, b: ArrayLike) -> NDArray[np.bool_]:
    """`a` comes after `b` in uint32 serial-number arithmetic (RFC 1982)."""
    d = (np.asarray(a, dtype=np.int64) - np.asarray(b, dtype=np.int64)) % SEQ_MODULUS
    return (d > 0) & (d < SEQ_MODULUS // 2)


def _own_arrays(own: OwnArrays) -> tuple[NDArray[np.float64], ...]:
    return tuple(np.asarray(a, dtype=float) for a in own[:6])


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


def _command_direction_ne(
    params: BrainParams, state: BrainState, pos_ne: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The remembered command direction, or towards the arena centre before the first one."""
    d = state.direction_ne
    if d.shape != pos_ne.shape:
        d = np.broadcast_to(d, np.broadcast_shapes(d.shape, pos_ne.shape))
    missing = np.isnan(d).any(axis=-1, keepdims=True)
    if not missing.any():
        return d
    return np.where(missing, towards_centre_ne(params.task.arena, pos_ne), d)


def expire(params: BrainParams, state: BrainState, t_s: float) -> tuple[BrainState, NDArray]:
    """Free the slots silent for longer than the timeout; returns the new state and the mask."""
    freed = state.active & ((t_s - state.last_rx_s) > params.silence_timeout_s)
    return state._replace(active=state.active & ~freed), freed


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
    the health check resets it). With the compiled kernels in use the same is done in one call;
    `inplace` lets it update the arrays of `state` where they stand (the caller owns them).
    """
    if compiled.enabled():
        from companion.core.compiled import brain_glue

        if brain_glue.supported(params):
            return brain_glue.ingest(params, state, own, rx, inplace=inplace)
    models = params.models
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

    # the accepted rows, flat: own state per drone, reception per slot
    batch_shape, n_slots = shape[:-1], shape[-1]
    drone = rows // n_slots
    vx, vy, yaw, height, north, east = (_flat(a, batch_shape) for a in own[:6])
    rate = None
    if params.yaw_rate_model and own.yaw_rate_radps is not None:
        rate = _flat(own.yaw_rate_radps, batch_shape)[drone]
    seq_k = _flat(seq, shape, np.int64)[rows]
    rx_t_k = _flat(rx_t, shape)[rows]
    rssi = _flat(rx.rssi_dbm, shape)[rows]
    rng = _flat(rx.range_m, shape)[rows]
    z_own = models.own.measure(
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
    rows_in = _RowsIn(z_own, rssi, rng, drone, yaw, pos_ne, ~was_active, dt, rate)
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


def compiled_decision(params: BrainParams) -> bool:
    """Do the decision kernels serve these params' decision? The paper and combined rules, with
    the uncertainty margins and the start weave computed before them (`decide_step`); the cones
    of plausible hypotheses are numpy's alone."""
    return params.task.policy in ("paper", "combined") and params.cones.plausible_nats == 0


def _extrapolated_position(state: BrainState, age_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each estimate's relative position moved on by its relative velocity over `age_s`."""
    x = state.x
    return (
        x[..., X : Y + 1]
        + (x[..., VX_JRI : VX_JRI + 2] - x[..., VX_I : VX_I + 2]) * age_s[..., None]
    )


def _cone_margin_m(
    params: BrainParams, state: BrainState, rel_pos: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The uncertainty-aware cones' per-neighbour margin (`cones.uncertainty_margin_m`)."""
    cp = params.cones
    cov = state.P[..., X : Y + 1, X : Y + 1]
    return uncertainty_margin_m(rel_pos, cov, cp.uncertainty_sigmas, cp.uncertainty_cap_m)


def decide_step(
    params: BrainParams, state: BrainState, t_s: float, own: OwnArrays
) -> tuple[BrainState, NDArray[np.float64], NDArray[np.int8], dict[str, NDArray]]:
    """Cones from the (extrapolated) estimates, the room task, the speed clamp.

    The paper and combined policies run on the compiled kernels when they are in use (the
    same numbers), the uncertainty margins and the start manoeuvre computed before them here;
    the cones of plausible hypotheses run on numpy. With `cones.uncertainty_sigmas` > 0 each
    neighbour's cone is widened by its own margin (`cones.uncertainty_margin_m`, from the
    filter's x-y covariance), computed here as a per-neighbour array before the cones are built.
    """
    cp = params.cones
    weave = weave_on(params.task)
    if compiled.enabled() and compiled_decision(params):
        from companion.core.compiled import brain_glue

        margin = None
        if cp.uncertainty_sigmas > 0:
            age = np.where(
                state.active, np.clip(t_s - state.last_rx_s, 0.0, params.silence_timeout_s), 0.0
            )
            margin = _cone_margin_m(params, state, _extrapolated_position(state, age))
        if weave:  # the kernels take the direction the task keeps: turn it here
            north, east = _own_arrays(own)[4:6]
            prev_dir = _command_direction_ne(params, state, np.stack([north, east], axis=-1))
            prev_dir, clock = weave_direction_ne(params.task, prev_dir, t_s, state.clock_s)
            state = state._replace(direction_ne=prev_dir, clock_s=clock)
        return brain_glue.decide_step(params, state, t_s, own, margin)
    vx, vy, yaw, height, north, east = _own_arrays(own)[:6]
    x = state.x
    age = np.clip(t_s - state.last_rx_s, 0.0, params.silence_timeout_s)
    age = np.where(state.active, age, 0.0)
    rel_vel = x[..., VX_JRI : VX_JRI + 2]
    rel_pos = _extrapolated_position(state, age)
    dz = x[..., Z_J] - x[..., Z_I]
    rng = np.sqrt(rel_pos[..., 0] ** 2 + rel_pos[..., 1] ** 2 + dz**2)
    eps = params.epsilon_alpha_m
    margin = _cone_margin_m(params, state, rel_pos) if cp.uncertainty_sigmas > 0 else None
    alpha = expansion_angle_rad(rng, cp.radius_m, eps, cp.kappa_alpha, margin)
    # the cones of `build_cones` (eq. 8-12), from arrays that already have the batch shape
    cones = Cones(rel_vel, np.arctan2(rel_pos[..., 1], rel_pos[..., 0]), 0.5 * alpha, state.active)
    if cp.plausible_nats > 0 and state.hx is not None:
        cones = _with_plausible_cones(params, state, age, cones)
    pos_ne = np.stack([north, east], axis=-1)
    prev_dir = _command_direction_ne(params, state, pos_ne)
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


class BatchBrain:
    """Many Brains stepped together; slot indices are the caller's (see the module docstring).

    On the compiled path a step updates the filters of its state in place (no copy of every
    filter per step) while the BatchBrain owns them: from its own start or `select` until
    someone reads or sets `state`, after which the next step works on copies and owns those.
    The diagnostics' `x`, `P`, `active` and `rel_vel_body_mps` are views of the state: valid
    until the next step (copy them to keep them).
    """

    def __init__(self, params: BrainParams, batch_shape: tuple[int, ...], n_slots: int) -> None:
        if not n_slots >= 1:
            raise ValueError(f"n_slots must be >= 1, got {n_slots}")
        self.params = params
        self.batch_shape = tuple(batch_shape)
        self.n_slots = int(n_slots)
        self._state = initial_state(self.batch_shape, self.n_slots, params.hypotheses)
        self._owned = True  #: no one else holds the state's arrays: a step may update them

    @property
    def state(self) -> BrainState:
        """The whole memory (the caller may keep it: the next step then works on copies)."""
        self._owned = False
        return self._state

    @state.setter
    def state(self, state: BrainState) -> None:
        self._state = state
        self._owned = False

    def step(self, t_s: float, own: OwnArrays, rx: ReceptionArrays) -> BatchOutput:
        """Expire, ingest this step's receptions, decide; returns command, rule, diagnostics."""
        p = self.params
        state, freed = expire(p, self._state, t_s)
        state, ing = ingest(p, state, own, rx, inplace=self._owned)
        state, cmd, rule, dec = decide_step(p, state, t_s, own)
        self._state = state
        # the compiled ingest worked on fresh copies (or in place on owned arrays)
        self._owned = _compiled_glue(p) is not None
        diag = BatchDiagnostics(
            x=state.x, P=state.P, active=state.active, freed=freed, rule=rule, **ing, **dec
        )
        return BatchOutput(cmd, rule, diag)

    def select(self, index: ArrayLike) -> None:
        """Keep only some rows of the first batch axis (e.g. drop finished runs)."""
        idx = np.asarray(index)
        self._state = BrainState(*(None if a is None else a[idx] for a in self._state))
        self._owned = True
        self.batch_shape = self._state.active.shape[:-1]


@dataclass(frozen=True, slots=True)
class NeighbourDiagnostics:
    """One neighbour slot as the Brain sees it after a step (own body frame)."""

    sender_id: int
    slot: int
    x: NDArray[np.float64]  #: (10,) filter state (eq. 4)
    P: NDArray[np.float64]  #: (10, 10)
    rel_pos_body_m: tuple[float, float]  #: extrapolated to the step time
    rel_vel_body_mps: tuple[float, float]
    range_m: float
    bearing_rad: float
    cone_alpha_rad: float
    last_rx_s: float


@dataclass(frozen=True, slots=True)
class BrainDiagnostics:
    """What one step of a single Brain did."""

    t_s: float
    rule: Rule
    n_rejected: int  #: escape candidates rejected
    wall_distance_m: float
    velocity_in_cones: bool
    neighbours: tuple[NeighbourDiagnostics, ...]
    created: tuple[int, ...] = ()  #: sender ids that got a slot this step
    freed: tuple[int, ...] = ()  #: sender ids dropped after silence this step
    n_accepted: int = 0
    n_ignored: int = 0  #: duplicate or older sequence numbers (and own echoes)
    n_no_slot: int = 0  #: receptions dropped because every slot was taken
    n_gated: int = 0
    n_reset: int = 0


class Brain:
    """One drone's Brain: sender ids mapped to slots of a `BatchBrain` kernel of batch shape ().

    The Brain owns the arrays of `state`: on the compiled path a step updates them in place
    (no per-step copy of every filter). To start another Brain from this one's state, give it
    a copy (`BrainState(*(None if a is None else a.copy() for a in brain.state))`).
    """

    def __init__(self, params: BrainParams, own_id: int) -> None:
        self.params = params
        self.own_id = int(own_id)
        self.state = initial_state((), params.n_slots, params.hypotheses)
        self._slot_of: dict[int, int] = {}
        self._single = None  #: the compiled step's arrays (`brain_glue.SingleStep`), made once

    @property
    def neighbour_ids(self) -> tuple[int, ...]:
        """Sender ids currently holding a slot, in slot order."""
        return tuple(sorted(self._slot_of, key=self._slot_of.__getitem__))

    def step(
        self, t_s: float, own: OwnState, receptions: Sequence[Reception]
    ) -> tuple[VelocityCommand, BrainDiagnostics]:
        """Take the receptions since the last step and return the command to fly now.

        A non-finite own state raises ValueError (nothing is stepped); a reception with a
        non-finite field is ignored and counted in `n_ignored`.
        """
        bad = [f for f in _OWN_FIELDS if not math.isfinite(getattr(own, f))]
        if bad or not math.isfinite(t_s):
            raise ValueError(
                f"Brain {self.own_id}: own state at t = {t_s} has non-finite "
                f"{', '.join(bad) or 't_s'}; not stepping (fix the autopilot state source)"
            )
        rate = own.yaw_rate_radps if self.params.yaw_rate_model else None
        own_a = OwnArrays(
            own.vx_body_mps, own.vy_body_mps, own.yaw_rad, own.height_m, own.north_m, own.east_m,
            rate,
        )  # fmt: skip
        return self._step(t_s, own_a, receptions)

    def _step(
        self, t_s: float, own_a: OwnArrays, receptions: Sequence[Reception]
    ) -> tuple[VelocityCommand, BrainDiagnostics]:
        """`step` from the own state as the kernels take it (checked finite by the caller)."""
        p = self.params
        fused = _fused_glue(p)
        if fused is not None:
            return self._step_fused(fused, t_s, own_a, receptions)
        state, freed_mask = expire(p, self.state, t_s)
        by_slot = {s: i for i, s in self._slot_of.items()}
        freed_ids = tuple(by_slot[s] for s in np.flatnonzero(freed_mask))
        for sid in freed_ids:
            del self._slot_of[sid]

        # group this step's receptions into rounds of at most one per slot, oldest first
        rounds: list[dict[int, Reception]] = []
        n_ignored = n_no_slot = 0
        for r in sorted(receptions, key=lambda r: r.rx_time_s):
            sid = r.message.sender_id
            if sid == self.own_id or not _finite_reception(r):
                n_ignored += 1
                continue
            slot = self._slot_of.get(sid)
            if slot is None:
                used = set(self._slot_of.values())
                free = [s for s in range(p.n_slots) if s not in used]
                if not free:
                    n_no_slot += 1
                    continue
                slot = self._slot_of[sid] = free[0]
            k = next((k for k, rd in enumerate(rounds) if slot not in rd), len(rounds))
            if k == len(rounds):
                rounds.append({})
            rounds[k][slot] = r

        n_acc = n_gated = n_reset = 0
        created: list[int] = []
        glue = _compiled_glue(p)
        for rd in rounds:
            rx_a = _reception_arrays(rd, p.n_slots)
            if glue is not None:  # this Brain owns its arrays: the kernel updates them in place
                state, ing = glue.ingest(p, state, own_a, rx_a, inplace=True)
            else:
                state, ing = ingest(p, state, own_a, rx_a)
            count = np.count_nonzero  # a single Brain's few slots: C counts, not ndarray.sum
            n_acc += count(ing["accepted"])
            n_ignored += count(ing["ignored"])
            n_gated += sum(ing["n_gated"].tolist())
            n_reset += count(ing["reset"])
            if count(ing["created"]):
                by_slot = {s: i for i, s in self._slot_of.items()}
                created += [by_slot[s] for s in np.flatnonzero(ing["created"])]
        # a sender whose first message was dropped holds no slot
        active = state.active.tolist()
        for sid in [i for i, s in self._slot_of.items() if not active[s]]:
            del self._slot_of[sid]

        state, cmd, rule, dec = decide_step(p, state, t_s, own_a)
        self.state = state
        # plain floats in one conversion per array (cheaper than a float() per element)
        rel_pos, rel_vel = dec["rel_pos_body_m"].tolist(), dec["rel_vel_body_mps"].tolist()
        rng_m, bearing = dec["range_m"].tolist(), dec["bearing_rad"].tolist()
        alpha, last_rx = dec["cone_alpha_rad"].tolist(), state.last_rx_s.tolist()
        x_all, P_all = state.x.copy(), state.P.copy()  # the diagnostics' own copy (two, not 2 S)
        # positional, from a list comprehension: built for every neighbour at every step
        neighbours = tuple([
            NeighbourDiagnostics(
                sid, s, x_all[s], P_all[s], tuple(rel_pos[s]), tuple(rel_vel[s]), rng_m[s],
                bearing[s], alpha[s], last_rx[s],
            )
            for sid, s in sorted(self._slot_of.items(), key=_by_slot)
        ])  # fmt: skip
        rule_e = Rule(int(rule))
        diag = BrainDiagnostics(
            t_s=float(t_s),
            rule=rule_e,
            n_rejected=int(dec["n_rejected"]),
            wall_distance_m=float(dec["wall_distance_m"]),
            velocity_in_cones=bool(dec["velocity_in_cones"]),
            neighbours=neighbours,
            created=tuple(created),
            freed=freed_ids,
            n_accepted=n_acc,
            n_ignored=n_ignored,
            n_no_slot=n_no_slot,
            n_gated=n_gated,
            n_reset=n_reset,
        )
        return VelocityCommand(float(cmd[0]), float(cmd[1]), rule_e), diag

    def _step_fused(
        self, glue, t_s: float, own_a: OwnArrays, receptions: Sequence[Reception]
    ) -> tuple[VelocityCommand, BrainDiagnostics]:
        """`_step` in one kernel call (`brain_glue.SingleStep`): the same bookkeeping of sender
        ids and slots as the numpy path, the receptions in time order (the rounds' order for
        each slot), the state updated in place, the diagnostics from one list per output."""
        p = self.params
        n_slots = p.n_slots
        single = self._single
        if single is None or single.n_slots != n_slots:
            single = self._single = glue.SingleStep(n_slots)
        state = self.state = glue.owned_state(self.state, n_slots, p.hypotheses)
        slot_of = self._slot_of
        # expire as the kernel will (the same comparison), to free the ids before assigning
        timeout = p.silence_timeout_s
        freed_ids: tuple[int, ...] = ()
        if slot_of:
            last = state.last_rx_s.tolist()
            active = state.active.tolist()
            freed_slots = [s for s in range(n_slots) if active[s] and t_s - last[s] > timeout]
            if freed_slots:
                by_slot = {s: i for i, s in slot_of.items()}
                freed_ids = tuple(by_slot[s] for s in freed_slots if s in by_slot)
                for sid in freed_ids:
                    del slot_of[sid]
        rec: list[float] = []  # 9 numbers per reception (seq < 2**32: exact in a float)
        n_ignored = n_no_slot = 0
        nan = math.nan
        for r in sorted(receptions, key=_rx_time) if len(receptions) > 1 else receptions:
            m = r.message
            sid = m.sender_id
            if sid == self.own_id or not _finite_reception(r):
                n_ignored += 1
                continue
            slot = slot_of.get(sid)
            if slot is None:
                used = set(slot_of.values())
                slot = next((s for s in range(n_slots) if s not in used), None)
                if slot is None:
                    n_no_slot += 1
                    continue
                slot_of[sid] = slot
            rssi, rng = r.rssi_dbm, r.range_m
            rec += (
                slot, m.seq, m.vx_body_mps, m.vy_body_mps, m.yaw_rad, m.height_m, r.rx_time_s,
                nan if rssi is None else rssi, nan if rng is None else rng,
            )  # fmt: skip
        rec_a = np.array(rec, dtype=float).reshape(-1, 9) if rec else _NO_REC
        slots, out_f, out_i, created_mask = single.run(p, state, t_s, own_a, rec_a)
        by_slot = {s: i for i, s in slot_of.items()}
        created = tuple(by_slot[s] for s in range(n_slots) if created_mask[s])
        active = state.active.tolist()
        for sid in [i for i, s in slot_of.items() if not active[s]]:
            del slot_of[sid]  # a sender whose first message was dropped holds no slot
        x_all, P_all = state.x.copy(), state.P.copy()  # the diagnostics' own copy
        neighbours = tuple([
            _neighbour(
                sid, s, x_all[s], P_all[s], (row[0], row[1]), (row[5], row[6]), row[2], row[3],
                row[4], row[7],
            )
            for sid, s in sorted(slot_of.items(), key=_by_slot)
            for row in (slots[s],)
        ])  # fmt: skip
        rule_e = _RULES[out_i[0]]
        diag = _brain_diagnostics(
            float(t_s), rule_e, out_i[1], out_f[2], bool(out_i[2]), neighbours, created,
            freed_ids, out_i[3], n_ignored + out_i[4], n_no_slot, out_i[5], out_i[6],
        )  # fmt: skip
        return VelocityCommand(out_f[0], out_f[1], rule_e), diag


_by_slot = operator.itemgetter(1)  #: sort (sender id, slot) pairs by slot
_NO_REC = np.empty((0, 9))
_RULES = tuple(Rule(i) for i in range(len(Rule)))


def _slot_constructor(cls: type) -> Callable[..., object]:
    """A positional constructor of a frozen slots dataclass that sets its slots directly.

    The dataclass's own `__init__` sets every field through `object.__setattr__` (it must
    get past the frozen `__setattr__`); setting the slot descriptors is the same object at
    about a third of the cost, which counts for the diagnostics built at every step (one per
    neighbour). Every field is given (no defaults, no `__post_init__`: these have none)."""
    names = [f.name for f in dataclasses.fields(cls)]
    env: dict[str, object] = {"new": object.__new__, "cls": cls}
    env.update({f"set_{n}": cls.__dict__[n].__set__ for n in names})
    body = "".join(f"    set_{n}(obj, {n})\n" for n in names)  # unrolled, as dataclasses does
    exec(f"def make({', '.join(names)}):\n    obj = new(cls)\n{body}    return obj\n", env)
    return env["make"]  # type: ignore[return-value]


_neighbour = _slot_constructor(NeighbourDiagnostics)
_brain_diagnostics = _slot_constructor(BrainDiagnostics)


def _rx_time(r: Reception) -> float:
    return r.rx_time_s


def _fused_glue(params: BrainParams):
    """The compiled glue module when its fused single-Brain step serves these params, else
    None (numpy, or a model or policy the kernels do not implement)."""
    if not compiled.enabled():
        return None
    from companion.core.compiled import brain_glue

    plain = params.cones.uncertainty_sigmas == 0 and not weave_on(params.task)
    ok = plain and brain_glue.fused_supported(params) and compiled_decision(params)
    return brain_glue if ok else None


def _compiled_glue(params: BrainParams):
    """The compiled glue module when it serves these params right now, else None."""
    if not compiled.enabled():
        return None
    from companion.core.compiled import brain_glue

    return brain_glue if brain_glue.supported(params) else None


_OWN_FIELDS = (
    "vx_body_mps", "vy_body_mps", "yaw_rad", "height_m", "north_m", "east_m", "yaw_rate_radps",
)  # fmt: skip


def _finite_reception(r: Reception) -> bool:
    m = r.message
    total = m.vx_body_mps + m.vy_body_mps + m.yaw_rad + m.height_m + r.rx_time_s
    if r.rssi_dbm is not None:
        total += r.rssi_dbm
    if r.range_m is not None:
        total += r.range_m
    if math.isfinite(total):  # the usual case: a finite sum has only finite terms
        return True
    values = [m.vx_body_mps, m.vy_body_mps, m.yaw_rad, m.height_m, r.rx_time_s]
    values += [v for v in (r.rssi_dbm, r.range_m) if v is not None]
    return all(math.isfinite(v) for v in values)


def _reception_arrays(by_slot: dict[int, Reception], n_slots: int) -> ReceptionArrays:
    """One round of receptions (at most one per slot) as the kernel's arrays."""
    received = np.zeros(n_slots, dtype=bool)
    seq = np.zeros(n_slots, dtype=np.int64)
    nan = math.nan
    cols = [[0.0] * n_slots for _ in range(5)] + [[nan] * n_slots for _ in range(2)]
    for s, r in by_slot.items():
        m = r.message
        received[s] = True
        seq[s] = m.seq
        cols[0][s], cols[1][s], cols[2][s] = m.vx_body_mps, m.vy_body_mps, m.yaw_rad
        cols[3][s], cols[4][s] = m.height_m, r.rx_time_s
        if r.rssi_dbm is not None:
            cols[5][s] = r.rssi_dbm
        if r.range_m is not None:
            cols[6][s] = r.range_m
    f = np.array(cols, dtype=float)  # vx, vy, yaw, height, rx time, rssi, range: contiguous rows
    return ReceptionArrays(received, seq, *f)
