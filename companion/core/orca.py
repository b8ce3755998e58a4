"""ORCA: optimal reciprocal collision avoidance (van den Berg, Guy, Lin, Manocha 2011), batched.

For every neighbour j of a drone, with relative position p = p_j - p_i, relative velocity
v = v_i - v_j, combined radius R and time horizon tau, the velocity obstacle's boundary point
closest to v gives u (the smallest change of v that leaves it) and its outward normal n; the
drone takes half the responsibility: the half-plane {v' : (v' - (v_i + u / 2)) . n >= 0}. The new
velocity is the one closest to the preferred velocity inside every half-plane and the max-speed
disc (a 2-D linear program, solved incrementally); when the half-planes leave nothing, the one
that least violates the worst of them (the 3-D program of the paper). Hard constraints (the
arena's walls here, RVO2's obstacle lines) come first and are never relaxed.

This follows the RVO2 library's reference implementation (`Agent::computeNewVelocity`,
`linearProgram1/2/3`) step for step, with every branch turned into masks over the batch: arrays
have a leading batch `(B,)` and lines an axis `(B, L)` with a mask of valid lines; loops run over
line indices (at most the number of neighbours), never over drones. Pure maths: frames are the
caller's (any right- or left-handed 2-D frame gives the mirrored answer).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

RVO_EPSILON = 1e-5  #: RVO2's tolerance for parallel lines


@dataclass(frozen=True, slots=True)
class OrcaParams:
    """ORCA's settings (RVO2's names in brackets)."""

    time_horizon_s: float = 4.0  #: [timeHorizon] how far ahead collisions with drones count
    time_step_s: float = 0.1  #: [timeStep] the control period (used once drones overlap)
    max_speed_mps: float = 2.0  #: [maxSpeed] radius of the admissible velocity disc
    #: added to the combined radius by callers that fly real (lagging, noisy) vehicles: ORCA
    #: alone lets drones graze at exactly the combined radius (RVO2 has no such margin); 0.25 m
    #: and a 4 s horizon: the oracle never collides in config 11 (a 2 s horizon with 0.1 m does)
    margin_m: float = 0.25

    def __post_init__(self) -> None:
        if not (self.time_horizon_s > 0 and self.time_step_s > 0 and self.max_speed_mps > 0):
            raise ValueError(f"ORCA parameters must be positive: {self}")
        if not self.margin_m >= 0:
            raise ValueError(f"ORCA margin_m must be >= 0, got {self.margin_m}")


class Lines(NamedTuple):
    """Directed lines (B, L, 2); the admissible side is the left of `direction` (det >= 0)."""

    point: NDArray[np.float64]
    direction: NDArray[np.float64]
    valid: NDArray[np.bool_]  #: (B, L)


def _det(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def orca_lines(
    rel_pos_m: ArrayLike,
    own_vel_mps: ArrayLike,
    other_vel_mps: ArrayLike,
    combined_radius_m: ArrayLike,
    active: ArrayLike,
    params: OrcaParams,
) -> Lines:
    """ORCA half-planes `(B, n)` from neighbours' relative positions `(B, n, 2)` (p_j - p_i),
    the own velocity `(B, 2)` and theirs `(B, n, 2)`, all in one frame."""
    p = np.asarray(rel_pos_m, dtype=float)
    v_own = np.asarray(own_vel_mps, dtype=float)
    rel_v = v_own[..., None, :] - np.asarray(other_vel_mps, dtype=float)
    r = np.broadcast_to(np.asarray(combined_radius_m, dtype=float), p.shape[:-1])
    dist_sq = _dot(p, p)
    r_sq = r * r
    inv_tau = 1.0 / params.time_horizon_s
    apart = dist_sq > r_sq
    # not colliding: the cut-off circle (centre p / tau, radius R / tau) or one of the legs
    w = rel_v - inv_tau * p
    w_sq = _dot(w, w)
    dot1 = _dot(w, p)
    on_circle = (dot1 < 0) & (dot1 * dot1 > r_sq * w_sq)
    w_len = np.sqrt(np.maximum(w_sq, 1e-300))
    unit_w = w / w_len[..., None]
    circle_dir = np.stack([unit_w[..., 1], -unit_w[..., 0]], axis=-1)
    circle_u = (r * inv_tau - w_len)[..., None] * unit_w
    leg = np.sqrt(np.maximum(dist_sq - r_sq, 0.0))
    px, py = p[..., 0], p[..., 1]
    safe_sq = np.maximum(dist_sq, 1e-300)
    left = np.stack([px * leg - py * r, px * r + py * leg], axis=-1) / safe_sq[..., None]
    right = -np.stack([px * leg + py * r, -px * r + py * leg], axis=-1) / safe_sq[..., None]
    leg_dir = np.where((_det(p, w) > 0)[..., None], left, right)
    leg_u = _dot(rel_v, leg_dir)[..., None] * leg_dir - rel_v
    # colliding already: the cut-off circle of one time step
    inv_dt = 1.0 / params.time_step_s
    wc = rel_v - inv_dt * p
    wc_len = np.sqrt(np.maximum(_dot(wc, wc), 1e-300))
    unit_wc = wc / wc_len[..., None]
    hit_dir = np.stack([unit_wc[..., 1], -unit_wc[..., 0]], axis=-1)
    hit_u = (r * inv_dt - wc_len)[..., None] * unit_wc

    circ = (apart & on_circle)[..., None]
    legs = (apart & ~on_circle)[..., None]
    direction = np.where(circ, circle_dir, np.where(legs, leg_dir, hit_dir))
    u = np.where(circ, circle_u, np.where(legs, leg_u, hit_u))
    point = v_own[..., None, :] + 0.5 * u
    valid = np.asarray(active, dtype=bool) & np.isfinite(point).all(-1)
    valid &= np.isfinite(direction).all(-1)
    point = np.where(valid[..., None], point, 0.0)
    direction = np.where(valid[..., None], direction, np.array([1.0, 0.0]))
    return Lines(point, direction, valid)


def _lp1(
    lines: Lines,
    i: int,
    radius: NDArray[np.float64],
    opt: NDArray[np.float64],
    direction_opt: bool,
) -> tuple[NDArray[np.bool_], NDArray[np.float64]]:
    """RVO2 `linearProgram1` for line `i` of every row: the best point on it that satisfies
    the lines before it and the disc; (feasible (B,), result (B, 2))."""
    p_i, d_i = lines.point[:, i], lines.direction[:, i]
    dot = _dot(p_i, d_i)
    disc = dot * dot + radius * radius - _dot(p_i, p_i)
    ok = disc >= 0
    sq = np.sqrt(np.maximum(disc, 0.0))
    t_left, t_right = -dot - sq, -dot + sq
    if i:
        p_j, d_j = lines.point[:, :i], lines.direction[:, :i]
        valid = lines.valid[:, :i]
        denom = _det(d_i[:, None], d_j)
        numer = _det(d_j, p_i[:, None] - p_j)
        parallel = np.abs(denom) <= RVO_EPSILON
        ok &= ~(valid & parallel & (numer < 0)).any(axis=1)
        t = numer / np.where(parallel, 1.0, denom)
        use = valid & ~parallel
        t_right = np.minimum(t_right, np.where(use & (denom >= 0), t, np.inf).min(axis=1))
        t_left = np.maximum(t_left, np.where(use & (denom < 0), t, -np.inf).max(axis=1))
        ok &= t_left <= t_right
    if direction_opt:
        t = np.where(_dot(opt, d_i) > 0, t_right, t_left)
    else:
        t = np.clip(_dot(d_i, opt - p_i), t_left, np.maximum(t_left, t_right))
    return ok, p_i + t[:, None] * d_i


def _lp2(
    lines: Lines,
    radius: NDArray[np.float64],
    opt: NDArray[np.float64],
    direction_opt: bool,
) -> tuple[NDArray[np.int64], NDArray[np.float64]]:
    """RVO2 `linearProgram2`: (index of the first line that could not be met, L if none; the
    result so far)."""
    b, n_lines = lines.valid.shape
    if direction_opt:
        res = opt * radius[:, None]
    else:
        norm_sq = _dot(opt, opt)
        over = norm_sq > radius * radius
        scale = np.where(over, radius / np.sqrt(np.maximum(norm_sq, 1e-300)), 1.0)
        res = opt * scale[:, None]
    fail = np.full(b, n_lines, dtype=np.int64)
    alive = np.ones(b, dtype=bool)
    for i in range(n_lines):
        viol = alive & lines.valid[:, i]
        viol &= _det(lines.direction[:, i], lines.point[:, i] - res) > 0
        if not viol.any():
            continue
        ok, cand = _lp1(lines, i, radius, opt, direction_opt)
        good = viol & ok
        res = np.where(good[:, None], cand, res)
        bad = viol & ~ok
        fail[bad] = i
        alive &= ~bad
    return fail, res


def _lp3(
    lines: Lines,
    n_hard: int,
    begin: NDArray[np.int64],
    radius: NDArray[np.float64],
    result: NDArray[np.float64],
) -> NDArray[np.float64]:
    """RVO2 `linearProgram3`: minimise the largest violation of the soft lines (from `n_hard`
    on), keeping the hard ones, for the rows whose 2-D program failed at `begin`."""
    b, n_lines = lines.valid.shape
    res = result.copy()
    distance = np.zeros(b)
    for i in range(n_lines):
        p_i, d_i = lines.point[:, i], lines.direction[:, i]
        act = (begin <= i) & lines.valid[:, i] & (_det(d_i, p_i - res) > distance)
        if not act.any():
            continue
        rows = np.flatnonzero(act)
        pi, di = p_i[rows], d_i[rows]
        pj = lines.point[rows, :i]
        dj = lines.direction[rows, :i]
        vj = lines.valid[rows, :i]
        det = _det(di[:, None], dj)
        parallel = np.abs(det) <= RVO_EPSILON
        same = parallel & (_dot(di[:, None], dj) > 0)
        cross = (
            pi[:, None]
            + (_det(dj, pi[:, None] - pj) / np.where(parallel, 1.0, det))[..., None] * di[:, None]
        )
        proj_point = np.where(parallel[..., None], 0.5 * (pi[:, None] + pj), cross)
        diff = dj - di[:, None]
        diff_len = np.sqrt(np.maximum(_dot(diff, diff), 1e-300))
        proj_dir = diff / diff_len[..., None]
        soft = np.arange(i) >= n_hard
        proj_point = np.where(soft[None, :, None], proj_point, pj)
        proj_dir = np.where(soft[None, :, None], proj_dir, dj)
        proj_valid = vj & ~(soft[None, :] & same)
        proj = Lines(proj_point, proj_dir, proj_valid)
        opt = np.stack([-di[:, 1], di[:, 0]], axis=-1)
        fail, cand = _lp2(proj, radius[rows], opt, True)
        keep = fail >= i  # success: every projected line met
        res[rows] = np.where(keep[:, None], cand, res[rows])
        distance[rows] = _det(di, pi - res[rows])
    return res


def solve(
    lines: Lines, pref_vel_mps: ArrayLike, max_speed_mps: ArrayLike, n_hard: int = 0
) -> NDArray[np.float64]:
    """The velocity `(B, 2)` closest to `pref_vel_mps` in every half-plane and the disc (or the
    least-bad one); the first `n_hard` lines of each row are hard (never relaxed)."""
    pref = np.asarray(pref_vel_mps, dtype=float)
    radius = np.broadcast_to(np.asarray(max_speed_mps, dtype=float), pref.shape[:-1]).copy()
    fail, res = _lp2(lines, radius, pref, False)
    failed = fail < lines.valid.shape[1]
    if failed.any():
        rows = np.flatnonzero(failed)
        sub = Lines(lines.point[rows], lines.direction[rows], lines.valid[rows])
        res[rows] = _lp3(sub, n_hard, fail[rows], radius[rows], res[rows])
    return res


def feasible(lines: Lines, pref_vel_mps: ArrayLike, max_speed_mps: ArrayLike) -> NDArray[np.bool_]:
    """Rows `(B,)` whose half-planes and disc leave room (the 2-D program succeeds; the others
    take the least-bad velocity of the 3-D program)."""
    pref = np.asarray(pref_vel_mps, dtype=float)
    radius = np.broadcast_to(np.asarray(max_speed_mps, dtype=float), pref.shape[:-1]).copy()
    fail, _ = _lp2(lines, radius, pref, False)
    return fail >= lines.valid.shape[1]


def new_velocity(
    rel_pos_m: ArrayLike,
    own_vel_mps: ArrayLike,
    other_vel_mps: ArrayLike,
    combined_radius_m: ArrayLike,
    active: ArrayLike,
    pref_vel_mps: ArrayLike,
    params: OrcaParams,
    hard: Lines | None = None,
) -> NDArray[np.float64]:
    """ORCA for a batch of drones with any leading shape `(...)` and neighbours `(..., n)`:
    the new velocity `(..., 2)` (RVO2 `computeNewVelocity` without obstacles, or with the hard
    lines `hard` of shape `(..., m)` first)."""
    p = np.asarray(rel_pos_m, dtype=float)
    shape = p.shape[:-2]
    n = p.shape[-2]
    flat = int(np.prod(shape, dtype=np.int64))
    lines = orca_lines(
        p.reshape(flat, n, 2),
        np.broadcast_to(np.asarray(own_vel_mps, dtype=float), (*shape, 2)).reshape(flat, 2),
        np.broadcast_to(np.asarray(other_vel_mps, dtype=float), p.shape).reshape(flat, n, 2),
        np.broadcast_to(np.asarray(combined_radius_m, dtype=float), (*shape, n)).reshape(flat, n),
        np.broadcast_to(np.asarray(active, dtype=bool), (*shape, n)).reshape(flat, n),
        params,
    )
    n_hard = 0
    if hard is not None:
        m = hard.valid.shape[-1]
        n_hard = m
        lines = Lines(
            np.concatenate([hard.point.reshape(flat, m, 2), lines.point], axis=1),
            np.concatenate([hard.direction.reshape(flat, m, 2), lines.direction], axis=1),
            np.concatenate([hard.valid.reshape(flat, m), lines.valid], axis=1),
        )
    pref = np.broadcast_to(np.asarray(pref_vel_mps, dtype=float), (*shape, 2)).reshape(flat, 2)
    out = solve(lines, pref, params.max_speed_mps, n_hard)
    return out.reshape(*shape, 2)
