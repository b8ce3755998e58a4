"""Metrics of one run from plain trajectory arrays (paper sec. 5.2), shared by every harness.

The batch simulator, the full-stack harness and the ground report (`swarmlink ground report`,
on a recorded real flight) all build arrays and call these functions, so metric names and units
are the same everywhere. They live in `ground` because sitl_harness may import ground, not the
other way round. Shapes: `t_s (T,)`, `pos_ne_m (T, N, 2)`,
`yaw_rad (T, N)`, estimates `est_rel_body_m (T, N_rx, N_tx, 2)` (neighbour j in drone i's body
frame, x forward, y right) with a mask `est_valid (T, N_rx, N_tx)`, rules `(T, N)` of `Rule` codes.

`run_metrics` returns the shared dict: `flight_time_s`, `collided`, `collisions` (list of
{`t_s`, `pair`, `north_m`, `east_m`, `near_border`}), `coverage`, `pairs` (list of {`rx`, `tx`,
`range_rmse_m`, `bearing_rmse_rad`, `convergence_time_s`, `samples`}), `range_rmse_m`,
`bearing_rmse_rad` (over all pairs), `convergence_time_s` (mean over converged pairs),
`rule_counts` ({"NONE": n, "M1": n, "M2": n, "FALLBACK": n}), `left_arena` and `density`.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.frames import wrap_angle
from companion.core.task import Arena
from companion.core.types import Rule
from ground.errors import MetricsError

COVERAGE_CELL_M = 0.20  #: side of the coverage grid cells (sec. 6.2 of the paper)
BORDER_MARGIN_M = 0.5  #: a collision this close to a border counts as "near the border"
CONVERGED_BEARING_RAD = math.pi / 6  #: bearing error under which an estimate counts as converged
CONVERGED_HOLD_S = 3.0  #: ...and must stay under it for this long


def square_arena(side_m: float, south_west_ne_m: tuple[float, float] = (0.0, 0.0)) -> Arena:
    """The core's square `Arena` of side `side_m` (south-west corner at the origin by default),
    refusing a side that is not a positive number with a `MetricsError`."""
    if not (side_m > 0 and math.isfinite(side_m)):
        raise MetricsError(f"arena side_m={side_m!r} must be a positive number")
    return Arena.square(side_m, south_west_ne_m)


def airspace_density(team_size: int, diameter_m: float, arena_side_m: float) -> float:
    """Eq. 15: D = m pi r^2 / s^2, the share of the arena the MAVs' discs cover."""
    return team_size * math.pi * (diameter_m / 2) ** 2 / arena_side_m**2


def segment_min_distance_m(rel0: ArrayLike, rel1: ArrayLike) -> NDArray[np.float64]:
    """Smallest norm of a 2-vector moving linearly from `rel0` to `rel1` (..., 2) -> (...).

    Used to check collisions between samples: two drones can pass through each other within
    one step when they are small and fast.
    """
    a = np.asarray(rel0, dtype=float)
    d = np.asarray(rel1, dtype=float) - a
    dd = np.sum(d * d, axis=-1)
    s = np.clip(-np.sum(a * d, axis=-1) / np.where(dd > 0, dd, 1.0), 0.0, 1.0)
    closest = a + s[..., None] * d
    return np.linalg.norm(closest, axis=-1)


def find_collisions(
    t_s: ArrayLike,
    pos_ne_m: ArrayLike,
    diameter_m: float,
    arena: Arena,
    border_margin_m: float = BORDER_MARGIN_M,
) -> list[dict[str, Any]]:
    """Every contact event: a pair whose centres come closer than one diameter (checked along the
    straight segment between samples), counted once until they separate again. The time and place
    (midpoint of the two centres) are interpolated to the moment of contact."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(pos_ne_m, dtype=float)
    n = p.shape[1]
    iu, ju = np.triu_indices(n, 1)
    rel = p[:, ju] - p[:, iu]  # (T, pairs, 2)
    dist = np.linalg.norm(rel, axis=-1)
    starts = np.zeros((t.size, iu.size), dtype=bool)
    starts[0] = dist[0] < diameter_m
    if t.size > 1:  # contact somewhere on a segment that began apart
        starts[1:] = (segment_min_distance_m(rel[:-1], rel[1:]) < diameter_m) & (
            dist[:-1] >= diameter_m
        )
    events = []
    for k, q in zip(*np.nonzero(starts), strict=True):
        frac = 0.0 if k == 0 else _contact_fraction(rel[k - 1, q], rel[k, q], diameter_m)
        k0 = max(k - 1, 0)
        mid_a = 0.5 * (p[k0, iu[q]] + p[k0, ju[q]])
        mid_b = 0.5 * (p[k, iu[q]] + p[k, ju[q]])
        mid = mid_a + frac * (mid_b - mid_a)
        events.append(
            {
                "t_s": float(t[k0] + frac * (t[k] - t[k0])),
                "pair": [int(iu[q]), int(ju[q])],
                "north_m": float(mid[0]),
                "east_m": float(mid[1]),
                "near_border": bool(arena.border_distance_m(mid) < border_margin_m),
            }
        )
    events.sort(key=lambda e: e["t_s"])
    return events


def _contact_fraction(rel0: NDArray[np.float64], rel1: NDArray[np.float64], d_m: float) -> float:
    """Fraction of the segment rel0 -> rel1 at which |rel| first drops to d_m (rel0 outside)."""
    d = rel1 - rel0
    a, b, c = float(d @ d), float(rel0 @ d), float(rel0 @ rel0) - d_m**2
    disc = b * b - a * c
    if a <= 0 or disc < 0:
        return 1.0
    return float(np.clip((-b - math.sqrt(disc)) / a, 0.0, 1.0))


def flight_time_s(t_s: ArrayLike, collisions: list[dict[str, Any]]) -> float:
    """Time from the start to the first collision, or the whole run when none happened."""
    t = np.asarray(t_s, dtype=float)
    end = collisions[0]["t_s"] if collisions else t[-1]
    return float(end - t[0])


def coverage_cells(
    pos_ne_m: ArrayLike, arena: Arena, cell_m: float = COVERAGE_CELL_M
) -> NDArray[np.bool_]:
    """Boolean grid of the arena's cells crossed by any drone, from positions (T, N, 2).

    Consecutive samples are joined by straight segments, sampled finer than a quarter cell, so
    sparse sampling does not leave holes.
    """
    p = np.asarray(pos_ne_m, dtype=float)
    n_cells = max(1, int(round(arena.side_m / cell_m)))
    grid = np.zeros((n_cells, n_cells), dtype=bool)
    if p.shape[0] >= 2:
        step = np.linalg.norm(np.diff(p, axis=0), axis=-1).max()
        sub = max(1, int(math.ceil(step / (cell_m / 4))))
        frac = np.arange(sub) / sub
        seg = p[:-1, None] + frac[None, :, None, None] * (p[1:] - p[:-1])[:, None]
        pts = np.concatenate([seg.reshape(-1, 2), p[-1]], axis=0)
    else:
        pts = p.reshape(-1, 2)
    idx = np.floor((pts - np.asarray(arena.south_west_ne_m)) / (arena.side_m / n_cells)).astype(int)
    inside = np.all((idx >= 0) & (idx < n_cells), axis=-1)
    grid[idx[inside, 0], idx[inside, 1]] = True
    return grid


def coverage(pos_ne_m: ArrayLike, arena: Arena, cell_m: float = COVERAGE_CELL_M) -> float:
    """Share of the arena's cells (0.20 m squares by default) crossed by any drone."""
    return float(coverage_cells(pos_ne_m, arena, cell_m).mean())


def true_rel_body_m(pos_ne_m: ArrayLike, yaw_rad: ArrayLike) -> NDArray[np.float64]:
    """True position of every drone j in drone i's body frame: (..., N, 2) -> (..., N, N, 2)."""
    p = np.asarray(pos_ne_m, dtype=float)
    yaw = np.asarray(yaw_rad, dtype=float)
    d = p[..., None, :, :] - p[..., :, None, :]
    c, s = np.cos(yaw)[..., :, None], np.sin(yaw)[..., :, None]
    return np.stack([c * d[..., 0] + s * d[..., 1], -s * d[..., 0] + c * d[..., 1]], axis=-1)


def estimate_errors(
    pos_ne_m: ArrayLike, yaw_rad: ArrayLike, est_rel_body_m: ArrayLike
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Range error (m, estimated minus true horizontal range) and bearing error (rad, wrapped)."""
    truth = true_rel_body_m(pos_ne_m, yaw_rad)
    est = np.asarray(est_rel_body_m, dtype=float)
    range_err = np.linalg.norm(est, axis=-1) - np.linalg.norm(truth, axis=-1)
    bearing_err = wrap_angle(
        np.arctan2(est[..., 1], est[..., 0]) - np.arctan2(truth[..., 1], truth[..., 0])
    )
    return range_err, bearing_err


def convergence_time_s(
    t_s: ArrayLike,
    bearing_err_rad: ArrayLike,
    valid: ArrayLike | None = None,
    threshold_rad: float = CONVERGED_BEARING_RAD,
    hold_s: float = CONVERGED_HOLD_S,
) -> float:
    """First time (from the start) after which |bearing error| stays under `threshold_rad` for
    `hold_s`, or to the end of the run if that comes sooner; NaN if it never does."""
    t = np.asarray(t_s, dtype=float)
    err = np.abs(np.asarray(bearing_err_rad, dtype=float))
    ok = err < threshold_rad
    if valid is not None:
        ok &= np.asarray(valid, dtype=bool)
    bad_times = np.where(ok, np.inf, t)
    bad_after = np.minimum.accumulate(bad_times[::-1])[::-1]  # first bad sample at or after k
    good_start = ok & ((bad_after - t >= hold_s) | np.isinf(bad_after))
    hits = np.nonzero(good_start)[0]
    return float(t[hits[0]] - t[0]) if hits.size else math.nan


def pair_metrics(
    t_s: ArrayLike,
    pos_ne_m: ArrayLike,
    yaw_rad: ArrayLike,
    est_rel_body_m: ArrayLike,
    est_valid: ArrayLike,
    with_series: bool = False,
    errors: tuple[NDArray[np.float64], NDArray[np.float64]] | None = None,
) -> list[dict[str, Any]]:
    """Range and bearing RMSE and bearing convergence time of every ordered pair (rx, tx).

    With `with_series`, each pair also carries its `range_err_m` and `bearing_err_rad` series
    (NaN where no estimate existed). `errors` may pass `estimate_errors(...)` already computed.
    """
    valid = np.asarray(est_valid, dtype=bool)
    range_err, bearing_err = errors or estimate_errors(pos_ne_m, yaw_rad, est_rel_body_m)
    n = valid.shape[1]
    out = []
    for i in range(n):
        for j in range(n):
            if i == j:
                continue
            m = valid[:, i, j]
            row: dict[str, Any] = {
                "rx": i,
                "tx": j,
                "samples": int(m.sum()),
                "range_rmse_m": _rmse(range_err[:, i, j], m),
                "bearing_rmse_rad": _rmse(bearing_err[:, i, j], m),
                "convergence_time_s": convergence_time_s(t_s, bearing_err[:, i, j], m),
            }
            if with_series:
                row["range_err_m"] = np.where(m, range_err[:, i, j], np.nan).tolist()
                row["bearing_err_rad"] = np.where(m, bearing_err[:, i, j], np.nan).tolist()
            out.append(row)
    return out


def _rmse(err: NDArray[np.float64], mask: NDArray[np.bool_]) -> float:
    """Root mean square of the masked errors (NaN when none). The mean is np.mean's own sum
    (np.add.reduce, pairwise) over the count, the same float, without np.mean's Python layer
    (called 7 times per run and pair: a campaign's hundreds of thousands)."""
    e2 = err[mask] ** 2
    return float(np.sqrt(np.add.reduce(e2, axis=None) / e2.size)) if e2.size else math.nan


def rule_counts(rules: ArrayLike) -> dict[str, int]:
    """How often each rule of the task produced a command, over all drones and steps."""
    r = np.asarray(rules, dtype=int).ravel()
    return {rule.name: int(np.count_nonzero(r == rule.value)) for rule in Rule}


def run_metrics(
    t_s: ArrayLike,
    pos_ne_m: ArrayLike,
    yaw_rad: ArrayLike,
    diameter_m: float,
    arena: Arena,
    est_rel_body_m: ArrayLike | None = None,
    est_valid: ArrayLike | None = None,
    rules: ArrayLike | None = None,
    with_series: bool = False,
) -> dict[str, Any]:
    """All metrics of one run, under the names every harness shares (see the module docstring)."""
    t = np.asarray(t_s, dtype=float)
    p = np.asarray(pos_ne_m, dtype=float)
    if p.ndim != 3 or p.shape[0] != t.size or p.shape[2] != 2:
        raise MetricsError(f"pos_ne_m must be (T, N, 2) with T={t.size}, got {p.shape}")
    events = find_collisions(t, p, diameter_m, arena)
    out: dict[str, Any] = {
        "flight_time_s": flight_time_s(t, events),
        "collided": bool(events),
        "collisions": events,
        "coverage": coverage(p, arena),
        "left_arena": bool(np.any(arena.border_distance_m(p) < 0)),
        "density": airspace_density(p.shape[1], diameter_m, arena.side_m),
    }
    if est_rel_body_m is not None and est_valid is not None:
        valid = np.asarray(est_valid, dtype=bool)
        r_err, b_err = estimate_errors(p, yaw_rad, est_rel_body_m)
        pairs = pair_metrics(t, p, yaw_rad, est_rel_body_m, valid, with_series, (r_err, b_err))
        conv = [q["convergence_time_s"] for q in pairs if not math.isnan(q["convergence_time_s"])]
        out.update(
            pairs=pairs,
            range_rmse_m=_rmse(r_err, valid),
            bearing_rmse_rad=_rmse(b_err, valid),
            convergence_time_s=float(np.mean(conv)) if conv else math.nan,
        )
    if rules is not None:
        out["rule_counts"] = rule_counts(rules)
    return out
