"""Collision cones (Coppola et al. 2018, sec. 4, eq. 8-14) and the clockwise escape search.

A cone lives in the own drone's velocity space, body frame (x forward, y right). The cone of
neighbour j has its apex at j's estimated velocity expressed in the own frame (eq. 10), its axis
along the estimated bearing to j (eq. 9) and a full expansion angle alpha from eq. 12. A velocity
v is inside when the angle between (v - apex) and the axis is at most alpha / 2 (the apex itself
counts as inside). The union over neighbours (eq. 11) is "inside any active cone".

Beyond the paper (off by default): `ConeParams.uncertainty_sigmas` widens each neighbour's cone
by a margin added to the combined radius in eq. 12, n sigma of the estimate's spread across the
line of sight (`uncertainty_margin_m`), capped: a neighbour the filter is unsure of gets a wider
cone. `ConeParams.plausible_nats` (with several hypotheses per neighbour) adds a cone around
every hypothesis still nearly as likely as the best one (the Brain builds those, see
`reference.decide_step`).

The escape search (sec. 4.1) starts from the desired direction and turns clockwise seen from
above (heading increases: `frames.rotate` by +angle) in fixed steps, over a whole turn, at the
first speed level; if every candidate is inside the union it repeats at the next (higher) speed
level. Candidates are therefore ordered level-major, angle-minor, and the first admissible one
wins. When none is admissible the result says `found = False` and carries a zero velocity: the
documented fallback is to stop (the caller may relax its constraints first).

Every function takes any leading batch shape; neighbours are axis -1 (with a mask of active
slots), candidates axis -2 of velocity arrays. Nothing loops over drones or neighbours.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.frames import rotate

#: ranges below this are treated as this (the expansion angle tends to pi as range -> 0)
MIN_RANGE_M = 1e-6


@dataclass(frozen=True, slots=True)
class ConeParams:
    """Cone shape and escape-search settings.

    `epsilon_alpha_m` (eq. 12's margin) may be given directly; when it is None it is derived
    from the intuitive pair (`rho_eq_m`, `alpha_eq_rad`) by eq. 14, with `rho_eq_m` = None meaning
    half the arena side (the paper's choice; the caller supplies the side, see `resolve_epsilon`).
    `escape_speeds_mps` are the speed levels tried after the desired speed, in order; levels not
    above the desired speed are skipped, and all are capped by `max_escape_speed_mps`.
    """

    radius_m: float = 0.1  #: MAV radius r (MAVs modelled as circles; 2r = r_i + r_j)
    kappa_alpha: float = 1.0  #: estimate quality coefficient (asymptote 2 atan(1/kappa))
    rho_eq_m: float | None = None  #: range at which the cone is alpha_eq wide; None: half side
    alpha_eq_rad: float = 1.7  #: expansion angle wanted at rho_eq
    epsilon_alpha_m: float | None = None  #: explicit margin; overrides (rho_eq, alpha_eq)
    step_deg: float = 15.0  #: clockwise search step
    escape_speeds_mps: tuple[float, ...] = (1.0, 1.5, 2.0)  #: higher speed levels, in order
    max_escape_speed_mps: float = 2.0  #: no escape candidate is faster than this
    #: beyond the paper (0 = the paper's cones): a neighbour's cone widens by this many standard
    #: deviations of its estimated position across the line of sight (`uncertainty_margin_m`)
    uncertainty_sigmas: float = 0.0
    #: the widening never exceeds this (one diverged filter must not fill the velocity space)
    uncertainty_cap_m: float = 1.0
    #: beyond the paper, with several hypotheses per neighbour (0 = only the chosen estimate's
    #: cone): also a cone around every hypothesis whose fading log-likelihood is within this many
    #: nats of the best one's (a still-plausible mirror image is avoided too)
    plausible_nats: float = 0.0

    def __post_init__(self) -> None:
        problems = []
        if not self.radius_m >= 0:
            problems.append(f"radius_m must be >= 0, got {self.radius_m}")
        if not self.kappa_alpha > 0:
            problems.append(f"kappa_alpha must be > 0, got {self.kappa_alpha}")
        if self.rho_eq_m is not None and not self.rho_eq_m > 0:
            problems.append(f"rho_eq_m must be > 0, got {self.rho_eq_m}")
        if not 0 < self.alpha_eq_rad < math.pi:
            problems.append(f"alpha_eq_rad must be in (0, pi), got {self.alpha_eq_rad}")
        elif self.kappa_alpha > 0 and self.alpha_eq_rad <= asymptote_angle_rad(self.kappa_alpha):
            problems.append(
                f"alpha_eq_rad {self.alpha_eq_rad} must exceed the asymptote "
                f"2 atan(1/kappa) = {float(asymptote_angle_rad(self.kappa_alpha)):.3f} rad"
            )
        if self.epsilon_alpha_m is not None and not math.isfinite(self.epsilon_alpha_m):
            problems.append(f"epsilon_alpha_m must be finite, got {self.epsilon_alpha_m}")
        if not 0 < self.step_deg <= 180:
            problems.append(f"step_deg must be in (0, 180], got {self.step_deg}")
        if not all(s > 0 and math.isfinite(s) for s in self.escape_speeds_mps):
            problems.append(f"escape_speeds_mps must be positive, got {self.escape_speeds_mps}")
        if not self.max_escape_speed_mps > 0:
            problems.append(f"max_escape_speed_mps must be > 0, got {self.max_escape_speed_mps}")
        if not (math.isfinite(self.uncertainty_sigmas) and self.uncertainty_sigmas >= 0):
            problems.append(f"uncertainty_sigmas must be >= 0, got {self.uncertainty_sigmas}")
        if not (math.isfinite(self.uncertainty_cap_m) and self.uncertainty_cap_m >= 0):
            problems.append(f"uncertainty_cap_m must be >= 0, got {self.uncertainty_cap_m}")
        if not (math.isfinite(self.plausible_nats) and self.plausible_nats >= 0):
            problems.append(f"plausible_nats must be >= 0, got {self.plausible_nats}")
        if problems:
            raise ValueError("bad cone parameters: " + "; ".join(problems))

    def resolve_epsilon(self, arena_side_m: float) -> float:
        """The margin epsilon_alpha to use: explicit, or eq. 14 at rho_eq (default side / 2)."""
        if self.epsilon_alpha_m is not None:
            return float(self.epsilon_alpha_m)
        rho_eq = self.rho_eq_m if self.rho_eq_m is not None else 0.5 * arena_side_m
        return float(
            epsilon_from_equivalent(rho_eq, self.alpha_eq_rad, self.radius_m, self.kappa_alpha)
        )

    @property
    def n_headings(self) -> int:
        """How many directions one speed level tries (a whole turn in `step_deg` steps)."""
        return max(1, math.ceil(360.0 / self.step_deg - 1e-9))


def expansion_angle_rad(
    range_m: ArrayLike,
    radius_m: float,
    epsilon_alpha_m: float,
    kappa_alpha: float = 1.0,
    margin_m: ArrayLike | None = None,
) -> NDArray[np.float64]:
    """Eq. 12: alpha = 2 atan((2r + rho + eps + margin) / (kappa rho)), kept inside [0, pi).

    `margin_m` (per neighbour, broadcast with `range_m`; None = the paper's eq. 12 exactly) is
    the uncertainty widening of `uncertainty_margin_m`, added to the combined radius.
    """
    rho = np.maximum(np.asarray(range_m, dtype=float), MIN_RANGE_M)
    num = 2.0 * radius_m + rho + epsilon_alpha_m
    if margin_m is not None:
        num = num + np.asarray(margin_m, dtype=float)
    return 2.0 * np.arctan(np.maximum(num, 0.0) / (kappa_alpha * rho))


def uncertainty_margin_m(
    rel_pos_m: ArrayLike, cov_pos_m2: ArrayLike, n_sigmas: float, cap_m: float
) -> NDArray[np.float64]:
    """Per-neighbour cone widening: `n_sigmas` x the SD of the estimate across the line of sight.

    `rel_pos_m` `(..., 2)` is the estimated relative position, `cov_pos_m2` `(..., 2, 2)` its
    covariance (the EKF's x-y block). The SD across the line of sight is sqrt(u' P u) with u the
    unit vector perpendicular to the estimated bearing: it is how far sideways the neighbour
    may really be, which is what a wider cone has to cover (the error along the line of sight
    only changes the range, which eq. 12 already treats). At a zero range, where the bearing is
    undefined, the largest SD in any direction is used. Capped at `cap_m`: a diverged filter
    widens its cone by at most that much. Closed form, no Jacobian: `(...)` out.
    """
    pos = np.asarray(rel_pos_m, dtype=float)
    P = np.asarray(cov_pos_m2, dtype=float)
    a, b, c = P[..., 0, 0], 0.5 * (P[..., 0, 1] + P[..., 1, 0]), P[..., 1, 1]
    rho = np.hypot(pos[..., 0], pos[..., 1])
    ok = rho > MIN_RANGE_M
    safe = np.where(ok, rho, 1.0)
    ux, uy = pos[..., 0] / safe, pos[..., 1] / safe  # along the line of sight; across: (-uy, ux)
    across = a * uy * uy - 2.0 * b * ux * uy + c * ux * ux
    largest = 0.5 * (a + c) + np.sqrt((0.5 * (a - c)) ** 2 + b * b)
    var = np.where(ok, across, largest)
    sd = np.sqrt(np.maximum(var, 0.0))
    return np.minimum(n_sigmas * sd, cap_m)


def asymptote_angle_rad(kappa_alpha: ArrayLike) -> NDArray[np.float64]:
    """Eq. 13: the expansion angle far away, 2 atan(1 / kappa)."""
    return 2.0 * np.arctan(1.0 / np.asarray(kappa_alpha, dtype=float))


def epsilon_from_equivalent(
    rho_eq_m: ArrayLike, alpha_eq_rad: ArrayLike, radius_m: float, kappa_alpha: float = 1.0
) -> NDArray[np.float64]:
    """Eq. 14: the margin that makes the cone `alpha_eq_rad` wide at range `rho_eq_m`."""
    rho = np.asarray(rho_eq_m, dtype=float)
    return kappa_alpha * rho * np.tan(0.5 * np.asarray(alpha_eq_rad, dtype=float)) - (
        2.0 * radius_m + rho
    )


class Cones(NamedTuple):
    """A set of cones per drone: apex `(..., n, 2)`, axis and half-angle `(..., n)`, mask."""

    apex_mps: NDArray[np.float64]  #: neighbour velocity in the own body frame (eq. 10)
    axis_rad: NDArray[np.float64]  #: estimated bearing (eq. 9), body frame
    half_angle_rad: NDArray[np.float64]  #: alpha / 2 from eq. 12
    active: NDArray[np.bool_]  #: slots that hold a neighbour


def build_cones(
    rel_pos_m: ArrayLike,
    rel_vel_mps: ArrayLike,
    range_m: ArrayLike,
    active: ArrayLike,
    radius_m: float,
    epsilon_alpha_m: float,
    kappa_alpha: float = 1.0,
    margin_m: ArrayLike | None = None,
) -> Cones:
    """Eq. 8-10 for every neighbour slot: cone at the estimated bearing, moved by its velocity.

    `rel_pos_m` `(..., n, 2)` is the neighbour's estimated position in the own body frame (only
    its bearing is used), `rel_vel_mps` its estimated velocity rotated into the own body frame,
    `range_m` `(..., n)` the estimated range (eq. 1, the filter's), `active` `(..., n)` the mask,
    `margin_m` `(..., n)` an optional per-neighbour widening (`uncertainty_margin_m`).
    """
    pos = np.asarray(rel_pos_m, dtype=float)
    vel = np.asarray(rel_vel_mps, dtype=float)
    act = np.asarray(active, dtype=bool)
    alpha = expansion_angle_rad(range_m, radius_m, epsilon_alpha_m, kappa_alpha, margin_m)
    axis = np.arctan2(pos[..., 1], pos[..., 0])
    shape = np.broadcast_shapes(axis.shape, alpha.shape, act.shape, vel.shape[:-1])
    return Cones(
        apex_mps=np.broadcast_to(vel, (*shape, 2)).copy(),
        axis_rad=np.broadcast_to(axis, shape).copy(),
        half_angle_rad=np.broadcast_to(0.5 * alpha, shape).copy(),
        active=np.broadcast_to(act, shape).copy(),
    )


def inside_each(vel_mps: ArrayLike, cones: Cones) -> NDArray[np.bool_]:
    """Which cone holds which velocity: `(..., k, 2)` -> `(..., k, n)` (inactive slots: False)."""
    v = np.asarray(vel_mps, dtype=float)
    apex = np.asarray(cones.apex_mps, dtype=float)
    # v - apex per component, (..., k, n)
    dx = v[..., :, None, 0] - apex[..., None, :, 0]
    dy = v[..., :, None, 1] - apex[..., None, :, 1]
    axis = np.asarray(cones.axis_rad, dtype=float)[..., None, :]
    cos_h = np.cos(np.asarray(cones.half_angle_rad, dtype=float))[..., None, :]
    along = dx * np.cos(axis) + dy * np.sin(axis)
    # along >= |d| cos(h), without the square root: compare squares on the right side of 0
    d2c2 = (dx**2 + dy**2) * (cos_h * cos_h)
    a2 = along * along
    ahead = along >= 0
    if (cos_h >= 0).all():  # cones narrower than a half plane (the usual case)
        inside = ahead & (a2 >= d2c2)
    else:
        inside = np.where(cos_h >= 0, ahead & (a2 >= d2c2), ahead | (a2 <= d2c2))
    return inside & np.asarray(cones.active, dtype=bool)[..., None, :]


def inside_union(vel_mps: ArrayLike, cones: Cones) -> NDArray[np.bool_]:
    """Eq. 11: is each velocity `(..., k, 2)` inside any active cone? -> `(..., k)`."""
    return inside_each(vel_mps, cones).any(axis=-1)


def speed_levels(
    desired_speed_mps: ArrayLike, params: ConeParams
) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Speed levels of the search `(..., L)` and which are used: the desired speed, then faster.

    Level 0 is the desired speed (capped at the maximum); a schedule level is used only if it is
    above the desired speed and not above `max_escape_speed_mps`.
    """
    s0 = np.minimum(np.asarray(desired_speed_mps, dtype=float), params.max_escape_speed_mps)
    sched = np.asarray(params.escape_speeds_mps, dtype=float)
    levels = np.concatenate(
        [s0[..., None], np.broadcast_to(sched, (*s0.shape, sched.size))], axis=-1
    )
    valid = np.concatenate(
        [
            np.ones((*s0.shape, 1), dtype=bool),
            (sched > s0[..., None]) & (sched <= params.max_escape_speed_mps + 1e-12),
        ],
        axis=-1,
    )
    return levels, valid


def candidates(
    direction: ArrayLike, speeds_mps: ArrayLike, step_rad: float, n_headings: int
) -> NDArray[np.float64]:
    """Candidate velocities `(..., L * M, 2)`, level-major, clockwise angle-minor.

    `direction` `(..., 2)` need not be a unit vector (a zero one means straight ahead, +x);
    candidate (l, m) is speed l along `direction` turned clockwise by m * `step_rad`.
    """
    d = np.asarray(direction, dtype=float)
    norm = np.hypot(d[..., 0], d[..., 1])[..., None]
    unit = np.where(norm > 1e-12, d / np.maximum(norm, 1e-12), np.array([1.0, 0.0]))
    angles = step_rad * np.arange(n_headings)
    turned = rotate(unit[..., None, :], angles)  # (..., M, 2)
    speeds = np.asarray(speeds_mps, dtype=float)  # (..., L)
    cand = speeds[..., :, None, None] * turned[..., None, :, :]  # (..., L, M, 2)
    return cand.reshape(*cand.shape[:-3], cand.shape[-3] * cand.shape[-2], 2)


class EscapeResult(NamedTuple):
    """Outcome of the escape search per drone."""

    velocity_mps: NDArray[np.float64]  #: (..., 2) chosen velocity; zero when not found (stop)
    found: NDArray[np.bool_]  #: (...,)
    index: NDArray[np.int64]  #: (...,) flat candidate index (level * M + m); -1 if not found
    n_rejected: NDArray[np.int64]  #: (...,) candidates tried and rejected before the choice


def first_admissible(cand_mps: ArrayLike, admissible: ArrayLike) -> EscapeResult:
    """The first candidate (along axis -2) whose mask `(..., K)` is True; zero if none."""
    cand = np.asarray(cand_mps, dtype=float)
    ok = np.asarray(admissible, dtype=bool)
    shape = np.broadcast_shapes(cand.shape[:-1], ok.shape)
    cand = np.broadcast_to(cand, (*shape, 2))
    ok = np.broadcast_to(ok, shape)
    found = ok.any(axis=-1)
    idx = np.argmax(ok, axis=-1)
    chosen = np.take_along_axis(cand, idx[..., None, None], axis=-2)[..., 0, :]
    velocity = np.where(found[..., None], chosen, 0.0)
    return EscapeResult(
        velocity_mps=velocity,
        found=found,
        index=np.where(found, idx, -1).astype(np.int64),
        n_rejected=np.where(found, idx, ok.shape[-1]).astype(np.int64),
    )


def escape_search(
    direction: ArrayLike,
    desired_speed_mps: ArrayLike,
    cones: Cones,
    params: ConeParams,
    extra_admissible: ArrayLike | None = None,
) -> EscapeResult:
    """Clockwise search from `direction` for a velocity outside every cone (sec. 4.1).

    Candidates come from `candidates` at the levels of `speed_levels`; unused levels are never
    chosen and are not counted as rejected. `extra_admissible` `(..., L * M)` adds the caller's
    own constraint (e.g. the wall rule). Rejections count only candidates actually tried.
    Any leading batch shape; the work is `escape_search_rows` on the flattened batch.
    """
    d = np.asarray(direction, dtype=float)
    speed = np.asarray(desired_speed_mps, dtype=float)
    n_slots = cones.active.shape[-1]
    shape = np.broadcast_shapes(
        d.shape[:-1],
        speed.shape,
        cones.active.shape[:-1],
        cones.axis_rad.shape[:-1],
        cones.half_angle_rad.shape[:-1],
        cones.apex_mps.shape[:-2],
    )
    b = math.prod(shape)
    flat = Cones(
        _flat(cones.apex_mps, (*shape, n_slots, 2), (b, n_slots, 2)),
        _flat(cones.axis_rad, (*shape, n_slots), (b, n_slots)),
        _flat(cones.half_angle_rad, (*shape, n_slots), (b, n_slots)),
        _flat(np.asarray(cones.active, dtype=bool), (*shape, n_slots), (b, n_slots)),
    )
    extra = None
    if extra_admissible is not None:
        k = np.shape(extra_admissible)[-1]
        extra = _flat(np.asarray(extra_admissible, dtype=bool), (*shape, k), (b, k))
    res = escape_search_rows(
        _flat(d, (*shape, 2), (b, 2)), _flat(speed, shape, (b,)), flat, params, extra
    )
    return EscapeResult(*(a.reshape(shape + a.shape[1:]) for a in res))


def _flat(a: NDArray, shape: tuple[int, ...], flat: tuple[int, ...]) -> NDArray:
    """`a` broadcast to `shape`, reshaped to `flat` (no copy when it already has the shape)."""
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    return a.reshape(flat)


@functools.lru_cache(maxsize=16)
def _turns(step_rad: float, n_headings: int) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """cos and sin of the clockwise turns m * step (read-only, computed once per setting)."""
    angles = step_rad * np.arange(n_headings)
    c, s = np.cos(angles), np.sin(angles)
    c.flags.writeable = s.flags.writeable = False
    return c, s


def escape_search_rows(
    direction: NDArray[np.float64],
    desired_speed_mps: NDArray[np.float64],
    cones: Cones,
    params: ConeParams,
    extra_admissible: NDArray[np.bool_] | None = None,
) -> EscapeResult:
    """`escape_search` for a flat batch: direction `(k, 2)`, speed `(k,)`, cones `(k, n)`,
    extra `(k, L * M)`. Levels are tried in two rounds: the first level for every drone (it
    usually has a way out), then the others only for the drones still boxed in; the choice is
    the same as testing every candidate at once.
    """
    levels, valid = speed_levels(desired_speed_mps, params)
    m = params.n_headings
    n_levels = levels.shape[-1]
    b = direction.shape[0]
    d = direction
    norm = np.hypot(d[:, 0], d[:, 1])[:, None]
    unit = np.where(norm > 1e-12, d / np.maximum(norm, 1e-12), np.array([1.0, 0.0]))
    # the rotation of `frames.rotate`, by the cached turn angles: (b, M, 2)
    c, s = _turns(math.radians(params.step_deg), m)
    ux, uy = unit[:, 0, None], unit[:, 1, None]
    turned = np.stack([c * ux - s * uy, s * ux + c * uy], axis=-1)

    velocity = np.zeros((b, 2))
    index = np.full(b, -1, dtype=np.int64)
    n_rejected = np.zeros(b, dtype=np.int64)
    todo = np.arange(b)
    for first_level, end_level in ((0, 1), (1, n_levels)):
        if todo.size == 0 or first_level >= end_level:
            break
        k = end_level - first_level
        if todo.size == b:  # every row: no gather
            lv, tr, sub = levels[:, first_level:end_level], turned, cones
            used = np.repeat(valid[:, first_level:end_level], m, axis=-1)
            ex = None if extra_admissible is None else extra_admissible
        else:
            lv, tr = levels[todo, first_level:end_level], turned[todo]
            sub = Cones(*(a[todo] for a in cones))
            used = np.repeat(valid[todo, first_level:end_level], m, axis=-1)
            ex = None if extra_admissible is None else extra_admissible[todo]
        cand = (lv[:, :, None, None] * tr[:, None]).reshape(todo.size, k * m, 2)
        ok = used & ~inside_union(cand, sub)
        if ex is not None:
            ok &= ex[:, first_level * m : end_level * m]
        found = ok.any(axis=-1)
        first = np.argmax(ok, axis=-1)
        hit = todo[found]
        velocity[hit] = cand[found, first[found]]
        index[hit] = first_level * m + first[found]
        if k == 1:
            n_rejected[todo] += np.where(found, first, m)
        else:
            before = np.arange(k * m) < np.where(found, first, k * m)[:, None]
            n_rejected[todo] += (used & before).sum(axis=-1)
        todo = todo[~found]
    return EscapeResult(velocity, index >= 0, index, n_rejected)
