"""A bank of relative-localization EKFs (Coppola et al. 2018, sec. 3.3): pure, batched functions.

One filter per neighbour; x is `(..., 10)` and P `(..., 10, 10)` with any leading batch shape,
and no function loops over filters. The state is eq. 4 (`companion.core.state`); the models
(`companion.core.models`) are passed in, so a filter takes RSSI, UWB range, or both.

Usage::

    from companion.core import ekf
    from companion.core.models import Models

    m = Models()                                        # the paper's tuning
    x, P = ekf.initial_state(z_own, m.own)              # z_own (n, 8): x = y = 1 m guess
    obs = [ekf.Observation(m.own, z_own, valid),        # valid (n,): who was heard
           ekf.Observation(m.rssi, rssi_dbm[:, None], valid & has_rssi, gate_chi2=None),
           ekf.Observation(m.uwb, range_m[:, None], valid & has_range)]
    x, P, n_gated = ekf.step(x, P, dt_s, obs, m.process)   # = update(*predict(...), obs)
    x, P, reset = ekf.health_check(x, P, x_reset, P_reset)  # resets broken filters

`predict`/`update` also exist apart (`step` fuses them and is faster). The update applies the
rows one scalar at a time (R is diagonal), all linearised at the prior, so it equals the batch
EKF update (filterpy's) to rounding. A filter whose `valid` is False for an observation (or
whose range residual fails that observation's chi-square gate) ignores it. Large batches are
worked in chunks of `CHUNK` filters so the work arrays stay in cache.

How it is fast (numpy only): the work is batch-last (filters contiguous); each row carries
u = P h, its innovation and its projections on the few non-unit rows, so every h . (.) is one
component; the sequential rows need one einsum and three ufuncs each; P and x take all rank-one
terms in one small batched matmul at the end; big work arrays are reused between calls.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Sequence
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core import compiled
from companion.core.frames import rotate, wrap_angle
from companion.core.models import (
    MeasurementModel,
    OwnStateModel,
    ProcessModel,
    RssiModel,
    UwbRangeModel,
)
from companion.core.state import (
    M_PSI_I,
    M_PSI_J,
    M_VX_I,
    M_VX_J,
    M_Z_I,
    M_Z_J,
    N_OWN_MEAS,
    N_STATE,
    PSI_I,
    PSI_J,
    VX_I,
    VX_JRI,
    VY_I,
    VY_JRI,
    Z_I,
    Z_J,
    X,
    Y,
)

#: chi-square, 1 degree of freedom: 99 % and 99.9 % quantiles, for the innovation gate
CHI2_1DOF_99 = 6.634896601021213
CHI2_1DOF_999 = 10.827566170662733

_DIAG = np.arange(N_STATE)
#: the paper's tuning, used when no model is passed
DEFAULT_OWN = OwnStateModel()
DEFAULT_PROCESS = ProcessModel()


class Observation(NamedTuple):
    """One measurement model's data for the whole bank.

    `z` is `(..., m)`; `valid` `(...,)` says which filters carry it this step (None: all);
    `gate_chi2`, when set, drops a row whose squared normalised innovation exceeds it.
    """

    model: MeasurementModel
    z: ArrayLike
    valid: ArrayLike | None = None
    gate_chi2: float | None = None


class UpdateResult(NamedTuple):
    """Posterior of `update`, and how many rows the gate dropped per filter `(...,)`."""

    x: NDArray[np.float64]
    P: NDArray[np.float64]
    n_gated: NDArray[np.int64]


class HealthResult(NamedTuple):
    """State after `health_check`, and which filters it reset `(...,)`."""

    x: NDArray[np.float64]
    P: NDArray[np.float64]
    reset: NDArray[np.bool_]


def initial_state(
    z_own: ArrayLike,
    own: OwnStateModel = DEFAULT_OWN,
    *,
    distance_m: ArrayLike | None = None,
    bearing_rad: ArrayLike | None = None,
    position_sd_m: float = 5.0,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Start filters from an own-state measurement `(..., 8)` and a position guess.

    No distance: the paper's x = y = 1 m. A distance alone: the guess lies along the own flight
    direction (atan2 of the own body velocity); with `bearing_rad`, along that body bearing.
    The position gets a large SD (`position_sd_m`); the other states the measurement noise.
    """
    z = np.asarray(z_own, dtype=float)
    if z.shape[-1:] != (N_OWN_MEAS,):
        raise ValueError(f"own-state measurement must end in {N_OWN_MEAS}, got shape {z.shape}")
    if not position_sd_m > 0:
        raise ValueError(f"position_sd_m must be > 0, got {position_sd_m}")
    x = np.zeros(z.shape[:-1] + (N_STATE,))
    x[..., VX_I] = z[..., M_VX_I]
    x[..., VY_I] = z[..., M_VX_I + 1]
    v_jri = rotate(z[..., M_VX_J : M_VX_J + 2], z[..., M_PSI_J] - z[..., M_PSI_I])
    x[..., VX_JRI] = v_jri[..., 0]
    x[..., VY_JRI] = v_jri[..., 1]
    x[..., PSI_J] = z[..., M_PSI_J]
    x[..., PSI_I] = z[..., M_PSI_I]
    x[..., Z_J] = z[..., M_Z_J]
    x[..., Z_I] = z[..., M_Z_I]
    if distance_m is None:
        x[..., X] = 1.0
        x[..., Y] = 1.0
    else:
        d = np.asarray(distance_m, dtype=float)
        b = (
            np.arctan2(z[..., M_VX_I + 1], z[..., M_VX_I])
            if bearing_rad is None
            else np.asarray(bearing_rad, dtype=float)
        )
        x[..., X] = d * np.cos(b)
        x[..., Y] = d * np.sin(b)
    var = np.empty(N_STATE)
    var[[X, Y]] = position_sd_m**2
    r = own.noise_var
    var[[VX_I, VY_I, VX_JRI, VY_JRI]] = r[M_VX_I]
    var[[PSI_J, PSI_I]] = r[[M_PSI_J, M_PSI_I]]
    var[[Z_J, Z_I]] = r[[M_Z_J, M_Z_I]]
    P = np.zeros(z.shape[:-1] + (N_STATE, N_STATE))
    P[..., _DIAG, _DIAG] = var
    return x, P


def predict(
    x: ArrayLike, P: ArrayLike, dt_s: ArrayLike, process: ProcessModel = DEFAULT_PROCESS
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Eq. 4 prediction by per-filter `dt_s` (batch shape or scalar): x = F x, P = F P F^T + Q.

    F differs from the identity only in rows x, y: with A = F P (two rows change), F P F^T has
    rows x, y of A, their transpose as columns, and a 2x2 corner; P is taken as symmetric, and
    so is the result (to rounding in the corner).
    """
    x = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    dt = np.asarray(dt_s, dtype=float)[..., None]
    x_new = x.copy()
    x_new[..., X : Y + 1] += (x[..., VX_JRI : VY_JRI + 1] - x[..., VX_I : VY_I + 1]) * dt
    dt = dt[..., None]
    rows = P[..., X : Y + 1, :] + (P[..., VX_JRI : VY_JRI + 1, :] - P[..., VX_I : VY_I + 1, :]) * dt
    corner = (
        rows[..., X : Y + 1] + (rows[..., VX_JRI : VY_JRI + 1] - rows[..., VX_I : VY_I + 1]) * dt
    )
    rows[..., X : Y + 1] = corner
    P_new = P.copy()
    P_new[..., X : Y + 1, :] = rows
    P_new[..., Y + 1 :, X : Y + 1] = np.swapaxes(rows[..., Y + 1 :], -1, -2)
    flat = P_new.reshape(P_new.shape[:-2] + (N_STATE * N_STATE,))
    flat[..., :: N_STATE + 1] += process.noise_var
    return x_new, P_new


def _noise_var(model: MeasurementModel | ProcessModel) -> NDArray[np.float64]:
    """A model's noise variances, computed once per hashable (frozen) model; read-only."""
    try:
        return _cached_noise_var(model)
    except TypeError:  # an unhashable model: no cache
        return np.asarray(model.noise_var, dtype=float)


@functools.lru_cache(maxsize=64)
def _cached_noise_var(model: MeasurementModel | ProcessModel) -> NDArray[np.float64]:
    var = np.array(model.noise_var, dtype=float)
    var.flags.writeable = False
    return var


#: large batches are updated in chunks of this many filters, so the work arrays stay in cache
CHUNK = 512

# einsum without the Python wrapper's dispatch (a few us per call on small arrays)
try:
    from numpy._core.multiarray import c_einsum as _einsum
except ImportError:  # numpy < 2
    _einsum = np.einsum


def update(x: ArrayLike, P: ArrayLike, observations: Sequence[Observation]) -> UpdateResult:
    """EKF update with every observation, one scalar row at a time, linearised at the prior.

    Rows are applied in the order given (put range models last so their gate sees the
    own-state-conditioned innovation). Angle rows get wrapped residuals. Large batches are
    worked in chunks of `CHUNK` filters (same numbers, fewer cache misses).
    """
    return _predict_update(x, P, observations, None, DEFAULT_PROCESS)


def step(
    x: ArrayLike,
    P: ArrayLike,
    dt_s: ArrayLike,
    observations: Sequence[Observation],
    process: ProcessModel = DEFAULT_PROCESS,
) -> UpdateResult:
    """`predict` by `dt_s` then `update`, fused (one pass over the work arrays): the same
    numbers as `update(*predict(x, P, dt_s, process), observations)` to rounding, faster.
    """
    return _predict_update(x, P, observations, dt_s, process)


def _predict_update(
    x: ArrayLike,
    P: ArrayLike,
    observations: Sequence[Observation],
    dt_s: ArrayLike | None,
    process: ProcessModel,
) -> UpdateResult:
    """Validate and flatten the inputs, then predict (when `dt_s` is given) and update by chunks."""
    x = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    if x.shape[-1:] != (N_STATE,) or P.shape != x.shape + (N_STATE,):
        raise ValueError(
            f"need x (..., {N_STATE}) and P (..., {N_STATE}, {N_STATE}), got {x.shape} and "
            f"{P.shape}"
        )
    batch = x.shape[:-1]
    n = math.prod(batch)
    xf = x.reshape(n, N_STATE)
    Pf = P.reshape(n, N_STATE, N_STATE)
    dt = None
    if dt_s is not None:
        dt = np.asarray(dt_s, dtype=float)
        dt = (dt if dt.shape == batch else np.broadcast_to(dt, batch)).reshape(n)
    flat = []  # (model, z (n, m), mask (n,) or None, gate)
    for obs in observations:
        model = obs.model
        z = np.asarray(obs.z, dtype=float)
        if z.shape != batch + (model.ndim_meas,):
            raise ValueError(
                f"{type(model).__name__} takes z of shape {batch + (model.ndim_meas,)}, "
                f"got {z.shape}"
            )
        mask = None
        if obs.valid is not None:
            mask = np.asarray(obs.valid, dtype=bool)
            mask = (mask if mask.shape == batch else np.broadcast_to(mask, batch)).reshape(n)
        flat.append((model, z.reshape(n, -1), mask, obs.gate_chi2))
    n_gated = np.zeros(n, dtype=np.int64)
    x_new = np.empty((n, N_STATE))
    P_new = np.empty((n, N_STATE, N_STATE))
    kern = _kernels()
    enc = None if kern is None else encode(flat, n)
    if enc is not None:  # every observation of a kind the kernels know
        kern.step_bank(
            np.ascontiguousarray(xf), np.ascontiguousarray(Pf),
            _EMPTY if dt is None else np.ascontiguousarray(dt), dt is not None,
            _noise_var(process), *enc, x_new, P_new, n_gated,
        )  # fmt: skip
        return UpdateResult(x_new.reshape(x.shape), P_new.reshape(P.shape), n_gated.reshape(batch))
    q = _noise_var(process)[:, None]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        for start in range(0, n, CHUNK):
            sl = slice(start, start + CHUNK)
            dt_sl = None if dt is None else dt[sl]
            _chunk(xf[sl], Pf[sl], flat, sl, dt_sl, q, n_gated[sl], x_new[sl], P_new[sl])
    return UpdateResult(x_new.reshape(x.shape), P_new.reshape(P.shape), n_gated.reshape(batch))


_EMPTY = np.empty(0)


def _kernels():
    """The compiled EKF kernels when they are to be used now (`compiled.enabled()`: numba
    there, no `use_numpy` in force), else None: the numpy code here, the reference."""
    if not compiled.enabled():
        return None
    from companion.core.compiled import ekf_kernels

    return ekf_kernels


#: observation kinds the compiled kernels know (exact types: a subclass may change the maths)
_KINDS = {OwnStateModel: 0, RssiModel: 1, UwbRangeModel: 2}


def encode(flat: list, n: int) -> tuple[NDArray, ...] | None:
    """The observations as the compiled kernels take them, or None if one is of a kind they do
    not know (the numpy path then runs): kinds `(o,)`, z padded `(o, n, 8)`, masks `(o, n)`,
    gates `(o,)` (inf: none), RSSI (Pn, gamma) `(o, 2)`, noise variances `(o, 8)`.
    """
    n_obs = len(flat)
    kinds = np.empty(n_obs, dtype=np.int64)
    zs = np.zeros((n_obs, n, N_OWN_MEAS))
    masks = np.ones((n_obs, n), dtype=bool)
    gates = np.full(n_obs, np.inf)
    pars = np.zeros((n_obs, 2))
    rvars = np.zeros((n_obs, N_OWN_MEAS))
    for o, (model, z, mask, gate) in enumerate(flat):
        kind = _KINDS.get(type(model))
        if kind is None:
            return None
        kinds[o] = kind
        zs[o, :, : z.shape[1]] = z
        if mask is not None:
            masks[o] = mask
        if gate is not None:
            gates[o] = gate
        if kind == 1:
            pars[o] = model.pn_dbm, model.gamma
        var = _noise_var(model)
        rvars[o, : var.size] = var
    return kinds, zs, masks, gates, pars, rvars


def _chunk(
    xf: NDArray[np.float64],
    Pf: NDArray[np.float64],
    flat: list,
    sl: slice,
    dt: NDArray[np.float64] | None,
    q: NDArray[np.float64],
    n_gated: NDArray[np.int64],
    x_out: NDArray[np.float64],
    P_out: NDArray[np.float64],
) -> None:
    """Predict (optional) and update one chunk of filters into `x_out`, `P_out`.

    Worked batch-last, so every elementwise operation runs over contiguous filters:
    b[a] = [row a of P, x_a, (P h_g)_a for each general row g] `(10, width, n)`.
    """
    n = xf.shape[0]
    width = N_STATE + 1 + sum(model.ndim_meas for model, *_ in flat)
    b = _work((N_STATE, width, n))
    b[:, :N_STATE] = Pf.transpose(1, 2, 0)
    b[:, N_STATE] = xf.T
    if dt is not None:  # [P x] <- F [P x], then P <- P F^T, then + Q: two rows, two columns
        bx = b[:, : N_STATE + 1]
        bx[X : Y + 1] += (bx[VX_JRI : VY_JRI + 1] - bx[VX_I : VY_I + 1]) * dt
        b[:, X : Y + 1] += (b[:, VX_JRI : VY_JRI + 1] - b[:, VX_I : VY_I + 1]) * dt
        b.reshape(N_STATE * width, n)[:: width + 1] += q
    rows = _rows(b, flat, sl)
    if rows is None:
        P_out[...] = b[:, :N_STATE].transpose(2, 0, 1)
        x_out[...] = b[:, N_STATE].T
        _release(b)
        return
    v, gain = _update_rows(rows, n_gated)
    # [P x] - U^T [K_P K_x]: every row's rank-one term at once (strided: numpy's own small loop)
    ub = v[:, :N_STATE].transpose(2, 1, 0)  # (n, 10, rows)
    corr = np.matmul(ub, gain[:, : N_STATE + 1].transpose(2, 0, 1), out=_work((n, N_STATE, 11)))
    np.subtract(b[:, :N_STATE].transpose(2, 0, 1), corr[..., :N_STATE], out=P_out)
    np.subtract(b[:, N_STATE].T, corr[..., N_STATE], out=x_out)
    _release(b, rows.v, gain, corr)


#: work arrays of large chunks, kept for the next call: once glibc's malloc hands freed big
#: blocks back to the system, allocating them again costs a page fault per 4 KiB (measured:
#: 1.8x slower at 512 filters). A call pops what it uses, so concurrent calls never share one.
_SCRATCH: dict[tuple[int, ...], list[NDArray[np.float64]]] = {}
#: arrays smaller than this many elements (64 KiB) come cheaply from malloc's heap: well under
#: its initial 128 KiB threshold for handing blocks back
_SCRATCH_MIN_SIZE = 8192


def _work(shape: tuple[int, ...]) -> NDArray[np.float64]:
    """An uninitialised float work array of `shape` (from `_SCRATCH` when large)."""
    if math.prod(shape) >= _SCRATCH_MIN_SIZE:
        try:
            return _SCRATCH[shape].pop()
        except (KeyError, IndexError):  # none kept (or another thread took the last)
            pass
    return np.empty(shape)


def _release(*arrays: NDArray[np.float64]) -> None:
    """Give large work arrays back to `_SCRATCH` (a few per shape, a few shapes)."""
    for a in arrays:
        if a.size >= _SCRATCH_MIN_SIZE:
            if len(_SCRATCH) > 16 and a.shape not in _SCRATCH:
                _SCRATCH.clear()
            free = _SCRATCH.setdefault(a.shape, [])
            if len(free) < 2:
                free.append(a)


@functools.lru_cache(maxsize=256)
def _span(cols: tuple[int, ...]) -> slice | tuple[int, ...]:
    """A slice for ascending consecutive indices (a view, not a copy), else the indices."""
    c0 = cols[0]
    if cols == tuple(range(c0, c0 + len(cols))):
        return slice(c0, c0 + len(cols))
    return cols


def _gather(a: NDArray[np.float64], cols: tuple[int, ...], axis: int) -> NDArray[np.float64]:
    """`a`'s entries `cols` along `axis`: a view for consecutive ones, else `np.take`."""
    span = _span(cols)
    if isinstance(span, slice):
        return a[(slice(None),) * axis + (span,)]
    if axis == 0:  # faster than np.take on a strided array
        return a[list(span)]
    return np.take(a, span, axis=axis)


class _RowSet(NamedTuple):
    """Every scalar row of a chunk, linearised at the prior, in an augmented batch-last layout.

    `v[k]` `(11 + G, n)` is row k's u = [P h_k, -y_k, H_g P h_k for each general row g]; `idx[k]`
    the component holding h_k . (.) (the state itself for a unit row, else 11 + g); `r[k]` the
    noise variance, a float or per filter `(n,)` with inf where a filter does not carry the row
    (its gain is then 0); `gate[k]` the chi-square threshold or None.
    """

    v: NDArray[np.float64]
    idx: list[int]
    r: list
    gate: list


def _rows(b: NDArray[np.float64], flat: list, sl: slice) -> _RowSet | None:
    """Linearise every observation's model at the prior (filters `sl`) and build its rows."""
    n = b.shape[2]
    xv = b[:, N_STATE].T  # (n, 10) view: a model's x[..., c] is then a contiguous row
    lins, idx, r, gates, groups = [], [], [], [], {}
    for model, z, mask, gate in flat:
        lin = model.linearise(xv)
        lins.append((lin, z[sl], mask if mask is None else mask[sl], _angle_span(model)))
        r_var = _noise_var(model)
        if mask is None:
            r.extend(r_var.tolist())
        else:
            r.extend(np.where(mask[sl], r_var[:, None], np.inf))
        for row in lin.rows:
            gates.append(gate)
            if row.coefs is None:
                idx.append(row.cols[0])
            else:  # general rows that touch the same states are worked together
                grp = groups.setdefault(row.cols, ([], []))
                grp[0].append(len(idx))
                grp[1].extend(row.coefs)
                idx.append(-1)
    n_rows = len(idx)
    if not n_rows:
        return None
    width = N_STATE + 1 + sum(len(g[0]) for g in groups.values())
    v = _work((n_rows, width, n))
    comp = N_STATE + 1
    general = []
    for cols, (pos, coefs) in groups.items():  # b gets P h_g for the group's rows g
        c = np.array(coefs).reshape(len(pos), len(cols), n)
        _einsum("ajb,gjb->agb", _gather(b, cols, 1), c, out=b[:, comp : comp + len(pos)])
        for p in pos:
            idx[p] = comp
            comp += 1
        general.append((_span(tuple(pos)), cols, c))
    k = 0
    while k < n_rows:  # unit rows: rows of b, consecutive ones in one copy
        if idx[k] >= N_STATE:
            k += 1
            continue
        end = k + 1
        while end < n_rows and idx[end] == idx[end - 1] + 1 and idx[end] < N_STATE:
            end += 1
        v[k:end] = b[idx[k] : idx[end - 1] + 1, :width]
        k = end
    for pos, cols, c in general:
        rows_b = _gather(b[:, :width], cols, 0)
        if isinstance(pos, slice):
            _einsum("jcb,gjb->gcb", rows_b, c, out=v[pos])
        else:
            v[list(pos)] = _einsum("jcb,gjb->gcb", rows_b, c)
    k = 0
    for lin, z, mask, angle in lins:  # the last: -y = h - z, angles wrapped to [-pi, pi]
        m = z.shape[1]
        neg_y = v[k : k + m, N_STATE]
        np.subtract(lin.h.T, z.T, out=neg_y)
        if angle is not None:
            ang = neg_y[angle]
            ang -= _TWO_PI * np.rint(ang * (1.0 / _TWO_PI))
        if mask is not None:  # what a filter does not carry cannot poison it
            np.copyto(neg_y, 0.0, where=~mask)
        k += m
    return _RowSet(v, idx, r, gates)


_TWO_PI = 2.0 * np.pi


def _angle_span(model: MeasurementModel) -> slice | list[int] | None:
    """The model's angle rows as an index (a slice when consecutive), or None."""
    try:
        return _cached_angle_span(model)
    except TypeError:  # an unhashable model: no cache
        return _cached_angle_span.__wrapped__(model)


@functools.lru_cache(maxsize=64)
def _cached_angle_span(model: MeasurementModel) -> slice | list[int] | None:
    angle = model.angle_rows
    return _span(angle) if angle else None


def _update_rows(
    rows: _RowSet, n_gated: NDArray[np.int64]
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Apply the scalar rows in order, all linearised at the prior: every row's u and gain.

    Row l (u_l = P_{l-1} h_l, s_l = h_l . u_l + r_l, gain K_l = u_l / s_l) changes P by
    -K_l u_l^T, so u_k = P h_k - sum_l K_l (u_l . h_k) needs only the earlier rows, and
    u_l . h_k is component idx_k of u_l. P itself is corrected once at the end.
    """
    v, idx, r, gates = rows
    gain = _work(v.shape)
    for k in range(v.shape[0]):
        u, c = v[k], idx[k]
        if k > 1:
            u -= _einsum("kab,kb->ab", gain[:k], v[:k, c])
        elif k:
            u -= gain[0] * v[0, c]
        s = u[c] + r[k]
        gate = gates[k]
        if gate is not None:
            y = u[N_STATE]
            passed = y * y <= gate * s
            np.add(n_gated, ~passed, out=n_gated, casting="unsafe")
            s = np.where(passed, s, np.inf)
        np.divide(u, s, out=gain[k])
    return v, gain


def log_likelihood(x: ArrayLike, P: ArrayLike, obs: Observation) -> NDArray[np.float64]:
    """Gaussian log-density of `obs.z` at the prediction (x, P), per filter `(...,)`.

    ln N(z; h(x), H P H^T + R), angle residuals wrapped; 0 where `obs.valid` is False. The
    filterpy EKF's `log_likelihood` after an update with the same prior; used to weigh
    competing hypotheses of one neighbour.
    """
    x = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    model = obs.model
    kind = _KINDS.get(type(model), 0)
    kern = _kernels() if kind and x.shape[-1:] == (N_STATE,) else None
    if kern is not None:
        batch = x.shape[:-1]
        n = math.prod(batch)
        z = np.broadcast_to(np.asarray(obs.z, dtype=float), batch + (1,)).reshape(n)
        valid = np.ones(n, dtype=bool) if obs.valid is None else obs.valid
        valid = np.broadcast_to(np.asarray(valid, dtype=bool), batch).reshape(n)
        pn, gamma = (model.pn_dbm, model.gamma) if kind == 1 else (0.0, 0.0)
        out = np.empty(n)
        kern.loglik_bank(
            np.ascontiguousarray(x.reshape(n, N_STATE)),
            np.ascontiguousarray(P.reshape(n, N_STATE, N_STATE)),
            kind, pn, gamma, float(_noise_var(model)[0]), np.ascontiguousarray(z),
            np.ascontiguousarray(valid), out,
        )  # fmt: skip
        return out.reshape(batch)
    lin = model.linearise(x)
    H = model.jacobian(x)  # (..., m, 10)
    S = H @ P @ np.swapaxes(H, -1, -2) + np.diag(model.noise_var)
    y = np.asarray(obs.z, dtype=float) - lin.h
    for row in model.angle_rows:
        y[..., row] = wrap_angle(y[..., row])
    sol = np.linalg.solve(S, y[..., None])[..., 0]
    _, logdet = np.linalg.slogdet(S)
    ll = -0.5 * (np.sum(y * sol, axis=-1) + logdet + model.ndim_meas * math.log(2.0 * math.pi))
    if obs.valid is not None:
        ll = np.where(np.asarray(obs.valid, dtype=bool), ll, 0.0)
    return ll


def health_check(
    x: ArrayLike,
    P: ArrayLike,
    x_reset: ArrayLike,
    P_reset: ArrayLike,
    *,
    max_var: float = 1e4,
    sym_rtol: float = 1e-6,
) -> HealthResult:
    """Reset filters whose x or P is not finite, P not symmetric, not positive or exploded.

    Positive means a positive diagonal and every |P_ab| <= sqrt(P_aa P_bb) (2x2 minors);
    exploded means a variance above `max_var`. Reset filters take `x_reset`, `P_reset`.
    """
    x = np.asarray(x, dtype=float)
    P = np.asarray(P, dtype=float)
    batch = x.shape[:-1]
    n = math.prod(batch)
    xf, Pf = x.reshape(n, N_STATE), P.reshape(n, N_STATE, N_STATE)
    good = np.empty(n, dtype=bool)
    kern = _kernels()
    if kern is not None:
        kern.healthy_bank(
            np.ascontiguousarray(xf), np.ascontiguousarray(Pf), float(max_var), float(sym_rtol),
            good,
        )  # fmt: skip
    else:
        with np.errstate(invalid="ignore", over="ignore"):
            for start in range(0, n, CHUNK):  # chunks stay in cache across the passes over P
                sl = slice(start, start + CHUNK)
                good[sl] = _healthy(xf[sl], Pf[sl], max_var, sym_rtol)
    good = good.reshape(batch)
    bad = ~good
    if bad.any():
        x = np.where(bad[..., None], x_reset, x)
        P = np.where(bad[..., None, None], P_reset, P)
    return HealthResult(x, P, bad)


def _healthy(
    x: NDArray[np.float64], P: NDArray[np.float64], max_var: float, sym_rtol: float
) -> NDArray[np.bool_]:
    """Per filter of a flat batch: are x and P usable (see `health_check`)?"""
    # every comparison with a NaN is False, so NaN or inf anywhere in P fails a test below
    diag = np.diagonal(P, axis1=-2, axis2=-1)
    good = np.isfinite(x).all(-1) & (diag > 0).all(-1) & (diag <= max_var).all(-1)
    sd = np.sqrt(diag) * np.sqrt(1.0 + sym_rtol)
    good &= (np.abs(P) <= sd[:, :, None] * sd[:, None, :]).all((-2, -1))
    asym = np.abs(P - P.transpose(0, 2, 1)).max((-2, -1))
    good &= asym <= sym_rtol * diag.max(-1)
    return good
