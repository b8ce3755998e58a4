"""numba kernels of the EKF bank: fused predict + sequential update, health check, likelihood.

Same maths as `companion.core.ekf` (the reference), one filter at a time in machine code:
predict by eq. 4 (F differs from I in rows x, y), then every scalar measurement row in order,
all linearised at the prior, each applied to the current (x, P) (sequential scalar updates with
a diagonal R equal the batch update); angle residuals wrapped at the prior, the range rows'
chi-square gate on the current innovation. Observations arrive encoded by `encode` in
`companion.core.ekf`: a kind per observation (OWN, RSSI, UWB), measurements padded to 8 columns,
masks, gates (inf = none), model parameters and noise variances.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.core.compiled.layout import N_STATE
from companion.core.models import RANGE_EPS_M
from companion.core.state import PSI_I, PSI_J, VX_I, VX_JRI, VY_I, VY_JRI, Z_I, Z_J, X, Y

KIND_OWN, KIND_RSSI, KIND_UWB = 0, 1, 2
_TWO_PI = 2.0 * math.pi
_LN10 = math.log(10.0)
_EPS2 = RANGE_EPS_M**2
_LOG_2PI = math.log(2.0 * math.pi)
#: the state column of each unit own-state row (rows 2, 3 are the rotated neighbour velocity)
_OWN_UNIT_COL = np.array([VX_I, VY_I, -1, -1, PSI_J, PSI_I, Z_J, Z_I], dtype=np.int64)

_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def predict_one(xp, Pc, dt, q):
    """In place: [P x] <- F [P x], P <- P F^T, then P += Q (the fused path's order)."""
    xp[X] += (xp[VX_JRI] - xp[VX_I]) * dt
    xp[Y] += (xp[VY_JRI] - xp[VY_I]) * dt
    for b in range(N_STATE):
        Pc[X, b] += (Pc[VX_JRI, b] - Pc[VX_I, b]) * dt
        Pc[Y, b] += (Pc[VY_JRI, b] - Pc[VY_I, b]) * dt
    for a in range(N_STATE):
        Pc[a, X] += (Pc[a, VX_JRI] - Pc[a, VX_I]) * dt
        Pc[a, Y] += (Pc[a, VY_JRI] - Pc[a, VY_I]) * dt
    for a in range(N_STATE):
        Pc[a, a] += q[a]


@njit(**_JIT)
def predict_turning_one(xp, Pc, dt, omega, q, F, A):
    """In place: `models.TurningProcessModel` by dt with the own yaw rate `omega` (the
    neighbour's taken as 0): x <- F x, psi_i += omega dt; P <- F P F^T, symmetrised, + Q.

    The operations of `reference._turning_predict` (F built as `TurningProcessModel.jacobian`);
    `F` and `A` are (10, 10) scratch."""
    th = omega * dt
    c, s = math.cos(th), math.sin(th)
    for a in range(N_STATE):
        for b in range(N_STATE):
            F[a, b] = 0.0
        F[a, a] = 1.0
    for a, b in ((X, Y), (VX_I, VY_I), (VX_JRI, VY_JRI)):
        F[a, a], F[a, b], F[b, a], F[b, b] = c, s, -s, c
    F[X, VX_I], F[X, VY_I] = -1.0 * dt * c, -1.0 * dt * s
    F[Y, VX_I], F[Y, VY_I] = 1.0 * dt * s, -1.0 * dt * c
    F[X, VX_JRI], F[X, VY_JRI] = dt * c, dt * s
    F[Y, VX_JRI], F[Y, VY_JRI] = -dt * s, dt * c
    for a in range(N_STATE):  # x <- F x (A's first row as the scratch vector)
        acc = 0.0
        for b in range(N_STATE):
            acc += F[a, b] * xp[b]
        A[0, a] = acc
    for a in range(N_STATE):
        xp[a] = A[0, a]
    xp[PSI_I] += omega * dt
    for a in range(N_STATE):  # A = F P
        for b in range(N_STATE):
            acc = 0.0
            for k in range(N_STATE):
                acc += F[a, k] * Pc[k, b]
            A[a, b] = acc
    for a in range(N_STATE):  # P = A F^T
        for b in range(N_STATE):
            acc = 0.0
            for k in range(N_STATE):
                acc += A[a, k] * F[b, k]
            Pc[a, b] = acc
    for a in range(N_STATE):
        for b in range(a + 1, N_STATE):
            m = 0.5 * (Pc[a, b] + Pc[b, a])
            Pc[a, b] = m
            Pc[b, a] = m
        Pc[a, a] = 0.5 * (Pc[a, a] + Pc[a, a]) + q[a]


@njit(**_JIT)
def _apply(xc, Pc, u, neg_y, s, gate):
    """The update by one scalar row, given u = P h^T, the negated innovation and its variance
    s = h P h^T + r: 1 if the gate drops it, else 0 (applied in place)."""
    if gate < math.inf and not (neg_y * neg_y <= gate * s):
        return 1
    for a in range(N_STATE):
        k = u[a] / s
        xc[a] -= k * neg_y
        for b in range(N_STATE):
            Pc[a, b] -= k * u[b]
    return 0


@njit(**_JIT)
def _apply_unit(xc, xp, Pc, u, col, e, r, gate):
    """One unit row (h = e_col): returns 1 if the gate dropped it, else applies it."""
    for a in range(N_STATE):
        u[a] = Pc[a, col]
    neg_y = e + (xc[col] - xp[col])
    s = u[col] + r
    return _apply(xc, Pc, u, neg_y, s, gate)


@njit(**_JIT)
def _apply_general(xc, xp, Pc, u, c0, c1, c2, c3, h0, h1, h2, h3, e, r, gate):
    """One row touching four columns with coefficients h0..h3: 1 if gated, else applies it."""
    for a in range(N_STATE):
        u[a] = h0 * Pc[a, c0] + h1 * Pc[a, c1] + h2 * Pc[a, c2] + h3 * Pc[a, c3]
    hu = h0 * u[c0] + h1 * u[c1] + h2 * u[c2] + h3 * u[c3]
    dx = (
        h0 * (xc[c0] - xp[c0])
        + h1 * (xc[c1] - xp[c1])
        + h2 * (xc[c2] - xp[c2])
        + h3 * (xc[c3] - xp[c3])
    )
    neg_y = e + dx
    s = hu + r
    return _apply(xc, Pc, u, neg_y, s, gate)


@njit(**_JIT)
def _wrap(e):
    return e - _TWO_PI * np.rint(e * (1.0 / _TWO_PI))


@njit(**_JIT)
def own_rows(xc, xp, Pc, u, z, rvar, gate):
    """The 8 own-state rows (eq. 5) of one filter, measurements `z` (8,): rows gated."""
    n_gated = 0
    ang = xp[PSI_J] - xp[PSI_I]
    c, s = math.cos(ang), math.sin(ang)
    vx, vy = xp[VX_JRI], xp[VY_JRI]
    h_x = c * vx + s * vy
    h_y = c * vy - s * vx
    for row in range(8):
        r = rvar[row]
        if row == 2:
            e = h_x - z[row]
            n_gated += _apply_general(
                xc, xp, Pc, u, VX_JRI, VY_JRI, PSI_J, PSI_I, c, s, h_y, -h_y, e, r, gate
            )
        elif row == 3:
            e = h_y - z[row]
            n_gated += _apply_general(
                xc, xp, Pc, u, VX_JRI, VY_JRI, PSI_J, PSI_I, -s, c, -h_x, h_x, e, r, gate
            )
        else:
            col = _OWN_UNIT_COL[row]
            e = xp[col] - z[row]
            if row == 4 or row == 5:
                e = _wrap(e)
            n_gated += _apply_unit(xc, xp, Pc, u, col, e, r, gate)
    return n_gated


@njit(**_JIT)
def _range_h(x, kind, pn, gamma):
    """A range row at `x`: (px, py, dz, h, k), h the predicted RSSI (eq. 3) or range (eq. 1)
    and k the factor of its Jacobian (dh/dp = k * (px, py, dz, -dz))."""
    px, py = x[X], x[Y]
    dz = x[Z_J] - x[Z_I]
    rho2 = px * px + py * py + dz * dz + _EPS2
    rho = math.sqrt(rho2)
    if kind == KIND_RSSI:
        return px, py, dz, pn - 10.0 * gamma * math.log10(rho), (-10.0 * gamma / _LN10) / rho2
    return px, py, dz, rho, 1.0 / rho


@njit(**_JIT)
def range_row(xc, xp, Pc, u, kind, pn, gamma, r, z, gate):
    """One RSSI (eq. 3) or UWB range row of one filter: 1 if gated, else applies it."""
    px, py, dz, h, k = _range_h(xp, kind, pn, gamma)
    kdz = k * dz
    return _apply_general(xc, xp, Pc, u, X, Y, Z_J, Z_I, k * px, k * py, kdz, -kdz, h - z, r, gate)


@njit(**_JIT)
def update_one(xc, xp, Pc, u, i, kinds, zs, masks, gates, pars, rvars):
    """All observations' rows for filter `i`, linearised at `xp`; returns the rows gated."""
    n_gated = 0
    for o in range(kinds.shape[0]):
        if not masks[o, i]:
            continue
        if kinds[o] == KIND_OWN:
            n_gated += own_rows(xc, xp, Pc, u, zs[o, i], rvars[o], gates[o])
        else:
            n_gated += range_row(
                xc, xp, Pc, u, kinds[o], pars[o, 0], pars[o, 1], rvars[o, 0], zs[o, i, 0], gates[o]
            )
    return n_gated


@njit(**_JIT)
def step_bank(x, P, dt, has_dt, q, kinds, zs, masks, gates, pars, rvars, x_out, P_out, n_gated):
    """Predict (when `has_dt`) and update every filter of a flat bank into the outputs."""
    xp = np.empty(N_STATE)
    xc = np.empty(N_STATE)
    u = np.empty(N_STATE)
    Pc = np.empty((N_STATE, N_STATE))
    for i in range(x.shape[0]):
        for a in range(N_STATE):
            xp[a] = x[i, a]
            for b in range(N_STATE):
                Pc[a, b] = P[i, a, b]
        if has_dt:
            predict_one(xp, Pc, dt[i], q)
        for a in range(N_STATE):
            xc[a] = xp[a]
        n_gated[i] = update_one(xc, xp, Pc, u, i, kinds, zs, masks, gates, pars, rvars)
        for a in range(N_STATE):
            x_out[i, a] = xc[a]
            for b in range(N_STATE):
                P_out[i, a, b] = Pc[a, b]


@njit(**_JIT)
def healthy_one(x, P, max_var, sym_rtol):
    """`ekf._healthy` for one filter (same operations, so the same verdict to the bit)."""
    for a in range(N_STATE):
        if not math.isfinite(x[a]):
            return False
    dmax = -math.inf
    sd = np.empty(N_STATE)
    root = math.sqrt(1.0 + sym_rtol)
    for a in range(N_STATE):
        d = P[a, a]
        if not (d > 0 and d <= max_var):
            return False
        sd[a] = math.sqrt(d) * root
        if d > dmax:
            dmax = d
    asym = 0.0
    for a in range(N_STATE):
        for b in range(N_STATE):
            if not (abs(P[a, b]) <= sd[a] * sd[b]):
                return False
            g = abs(P[a, b] - P[b, a])
            if not (g <= asym):  # NaN-safe max, as numpy's
                asym = g
    return asym <= sym_rtol * dmax


@njit(**_JIT)
def healthy_bank(x, P, max_var, sym_rtol, good):
    for i in range(x.shape[0]):
        good[i] = healthy_one(x[i], P[i], max_var, sym_rtol)


@njit(**_JIT)
def range_loglik_one(x, P, kind, pn, gamma, r, z):
    """ln N(z; h(x), h P h^T + r) of one scalar range row (RSSI or UWB) at (x, P)."""
    px, py, dz, h, k = _range_h(x, kind, pn, gamma)
    g0, g1, g2, g3 = k * px, k * py, k * dz, -k * dz
    c = (X, Y, Z_J, Z_I)
    g = (g0, g1, g2, g3)
    s = r
    for a in range(4):
        for b in range(4):
            s += g[a] * P[c[a], c[b]] * g[b]
    y = z - h
    return -0.5 * (y * y / s + math.log(abs(s)) + _LOG_2PI)


@njit(**_JIT)
def loglik_bank(x, P, kind, pn, gamma, r, z, valid, out):
    for i in range(x.shape[0]):
        out[i] = range_loglik_one(x[i], P[i], kind, pn, gamma, r, z[i]) if valid[i] else 0.0
