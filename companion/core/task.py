"""The room task of sec. 5.1: fly through the arena at v_nominal, M1 wall rule over M2 cones.

Policies (`TaskParams.policy`):

- "paper" (default, sec. 5.1): M1 - closer than `d_safe_m` to the nearest border and approaching
  it -> the command points at the arena centre; else M2 - the own velocity is inside the cone
  union -> clockwise escape search from the previous command; if no escape is found -> FALLBACK,
  stop (zero command). Otherwise the previous command direction is kept at `v_nominal_mps`.
  M1 has priority, so it can send a drone into a cone (the paper's border collisions).
- "combined" (the paper's future work: walls and drones together): M1 or M2 (own velocity or the
  previous command inside the union) triggers one clockwise search, starting at the centre
  direction when M1 fired and at the previous command otherwise, over candidates that are
  outside every cone AND do not approach any border closer than `d_safe_m` (rule M1 or M2).
  If none, FALLBACK: the first clockwise wall-respecting candidate that lies in the fewest
  cones (stop only if no candidate respects the walls). The walls stay hard: dropping the wall
  constraint instead avoids more drones but flies them out of the arena, by metres.
- "orca": not cones but reciprocal velocity obstacles (`companion.core.orca_task.decide_orca`,
  which the Brain calls instead of `decide`): the nominal command of "paper" without cones is
  ORCA's preferred velocity; borders within `d_safe_m` are hard constraints.

A start manoeuvre (beyond the paper, off by default, any policy): `start_weave_s` /
`start_weave_radps` turn the remembered command direction for the first seconds of flight
(`weave_direction_ne`, applied by the Brain before `decide`), so the relative tracks bend and
range-only estimates resolve their mirror ambiguity while the drones are still far apart.

Frames: the arena, positions, the stored command direction and wall normals are local
north-east; cones, own velocity and the returned command are body frame (x fwd, y right).
The command direction is remembered in the local frame, so "keep the previous command" means
keep flying the same way over ground even while the drone yaws.

Batched: own state `(...,)`/`(..., 2)`, cones `(..., n)`; one arena for the whole batch.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.cones import (
    ConeParams,
    Cones,
    EscapeResult,
    candidates,
    escape_search_rows,
    first_admissible,
    inside_each,
    inside_union,
    speed_levels,
)
from companion.core.types import Rule

Policy = Literal["paper", "combined", "orca"]
POLICIES: tuple[str, ...] = ("paper", "combined", "orca")


@dataclass(frozen=True)
class Arena:
    """A convex polygon in the local north-east frame (metres), stored counter-clockwise in (n, e).

    Build a square with `Arena.square(side_m)` (south-west corner at the origin by default, so
    the paper's drones start at (0, 0), (0, s), (s, 0), (s, s)).
    """

    vertices_ne_m: tuple[tuple[float, float], ...]
    _edges: tuple[NDArray[np.float64], NDArray[np.float64]] = field(
        init=False, repr=False, compare=False
    )
    #: derived once (the Brain asks every step): centre, area
    _derived: tuple[NDArray[np.float64], float] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        v = np.asarray(self.vertices_ne_m, dtype=float)
        if v.ndim != 2 or v.shape[1] != 2 or v.shape[0] < 3 or not np.isfinite(v).all():
            raise ValueError(
                f"arena needs at least 3 finite (north, east) vertices, got {self.vertices_ne_m!r}"
            )
        nxt = np.roll(v, -1, axis=0)
        cross = v[:, 0] * nxt[:, 1] - v[:, 1] * nxt[:, 0]
        area2 = cross.sum()
        if abs(area2) < 1e-12:
            raise ValueError("arena polygon has zero area")
        if area2 < 0:  # make it counter-clockwise in the (n, e) plane
            v = v[::-1].copy()
            nxt = np.roll(v, -1, axis=0)
        e = nxt - v
        turn = e[:, 0] * np.roll(e, -1, axis=0)[:, 1] - e[:, 1] * np.roll(e, -1, axis=0)[:, 0]
        if (turn < -1e-12).any():
            raise ValueError(f"arena polygon must be convex, got {self.vertices_ne_m!r}")
        length = np.hypot(e[:, 0], e[:, 1])
        if (length < 1e-12).any():
            raise ValueError("arena polygon has repeated vertices")
        inward = np.stack([-e[:, 1], e[:, 0]], axis=-1) / length[:, None]  # left of CCW edges
        object.__setattr__(self, "vertices_ne_m", tuple(map(tuple, v.tolist())))
        object.__setattr__(self, "_edges", (v, inward))
        vs = np.asarray(self.vertices_ne_m, dtype=float)
        nxt = np.roll(vs, -1, axis=0)
        area = float(0.5 * abs((vs[:, 0] * nxt[:, 1] - vs[:, 1] * nxt[:, 0]).sum()))
        centre = vs.mean(axis=0)
        centre.flags.writeable = False
        object.__setattr__(self, "_derived", (centre, area))

    @classmethod
    def square(cls, side_m: float, south_west_ne_m: tuple[float, float] = (0.0, 0.0)) -> Arena:
        """A square arena of side `side_m` with its south-west corner at `south_west_ne_m`."""
        if not side_m > 0:
            raise ValueError(f"arena side must be > 0 m, got {side_m}")
        n0, e0 = south_west_ne_m
        return cls(((n0, e0), (n0, e0 + side_m), (n0 + side_m, e0 + side_m), (n0 + side_m, e0)))

    @property
    def centre_ne_m(self) -> NDArray[np.float64]:
        """The centroid of the polygon's vertices (the centre for a square); read-only."""
        return self._derived[0]

    @property
    def area_m2(self) -> float:
        """The polygon's area."""
        return self._derived[1]

    @property
    def side_m(self) -> float:
        """The side of the square of the same area (the side itself for a square arena)."""
        return math.sqrt(self.area_m2)

    @property
    def inward_normals_ne(self) -> NDArray[np.float64]:
        """Unit inward normals of the edges `(E, 2)`."""
        return self._edges[1]

    def edge_distances_m(self, pos_ne_m: ArrayLike) -> NDArray[np.float64]:
        """Signed distance to every edge's line `(..., E)`: positive inside, negative outside."""
        p = np.asarray(pos_ne_m, dtype=float)[..., None, :]
        start, inward = self._edges
        return ((p - start) * inward).sum(axis=-1)

    def border_distance_m(self, pos_ne_m: ArrayLike) -> NDArray[np.float64]:
        """Distance to the nearest edge's line `(...)`: positive inside, negative outside."""
        return self.edge_distances_m(pos_ne_m).min(axis=-1)

    @property
    def south_west_ne_m(self) -> tuple[float, float]:
        """The lowest north and east of the vertices (a square arena's south-west corner)."""
        v = self._edges[0]
        return float(v[:, 0].min()), float(v[:, 1].min())


class WallState(NamedTuple):
    """The wall rule's inputs per drone (sec. 5.1, M1)."""

    distance_m: NDArray[np.float64]  #: (...,) signed distance to the nearest border
    rate_mps: NDArray[np.float64]  #: (...,) its rate of change (negative: approaching)
    m1: NDArray[np.bool_]  #: (...,) d_wall < d_safe and d_dot_wall < 0


def wall_state(
    arena: Arena, pos_ne_m: ArrayLike, vel_ne_mps: ArrayLike, d_safe_m: float
) -> WallState:
    """Distance to the nearest border, its rate, and whether M1 holds."""
    dist = arena.edge_distances_m(pos_ne_m)
    nearest = np.argmin(dist, axis=-1)
    d = dist.min(axis=-1)  # = the distance at `nearest`
    normal = arena.inward_normals_ne[nearest]
    rate = (np.asarray(vel_ne_mps, dtype=float) * normal).sum(axis=-1)
    return WallState(distance_m=d, rate_mps=rate, m1=(d < d_safe_m) & (rate < 0))


@dataclass(frozen=True, slots=True)
class TaskParams:
    """The room task's settings (sec. 5.1 and 6.1 defaults)."""

    arena: Arena = field(default_factory=lambda: Arena.square(4.0))
    d_safe_m: float = 0.25
    v_nominal_mps: float = 0.5
    policy: Policy = "paper"
    #: False: neighbours are still estimated but their cones never steer (the no-avoidance
    #: baseline of sec. 6.1: only the wall rule acts)
    avoidance: bool = True
    #: beyond the paper (0 = off, the paper): for the first `start_weave_s` seconds after the
    #: first decision the remembered command direction turns at `start_weave_radps` (positive:
    #: clockwise seen from above), so the relative tracks bend early and range-only estimates
    #: lose their mirror ambiguity before the drones are close (`weave_direction_ne`)
    start_weave_s: float = 0.0
    start_weave_radps: float = 0.4

    def __post_init__(self) -> None:
        if not self.d_safe_m >= 0:
            raise ValueError(f"d_safe_m must be >= 0, got {self.d_safe_m}")
        if not self.v_nominal_mps > 0:
            raise ValueError(f"v_nominal_mps must be > 0, got {self.v_nominal_mps}")
        if not (math.isfinite(self.start_weave_s) and self.start_weave_s >= 0):
            raise ValueError(f"start_weave_s must be >= 0, got {self.start_weave_s}")
        if not math.isfinite(self.start_weave_radps):
            raise ValueError(f"start_weave_radps must be finite, got {self.start_weave_radps}")
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")


class TaskOutput(NamedTuple):
    """One decision per drone."""

    command_body_mps: NDArray[np.float64]  #: (..., 2) body-frame velocity command
    direction_ne: NDArray[np.float64]  #: (..., 2) unit direction to remember for the next step
    rule: NDArray[np.int8]  #: (...,) a `Rule` code
    n_rejected: NDArray[np.int64]  #: (...,) escape candidates rejected this step
    wall: WallState
    velocity_in_cones: NDArray[np.bool_]  #: (...,) M2's condition


def _unit(v: NDArray[np.float64], fallback: NDArray[np.float64]) -> NDArray[np.float64]:
    n = np.hypot(v[..., 0], v[..., 1])[..., None]
    return np.where(n > 1e-9, v / np.maximum(n, 1e-12), fallback)


def towards_centre_ne(arena: Arena, pos_ne_m: ArrayLike) -> NDArray[np.float64]:
    """Unit vectors from each position to the arena centre (north when already there)."""
    d = arena.centre_ne_m - np.asarray(pos_ne_m, dtype=float)
    return _unit(d, np.array([1.0, 0.0]))


def weave_on(task: TaskParams) -> bool:
    """Does the start manoeuvre change anything for these settings? (It serves the estimates
    the cones use, so without avoidance the drones fly straight, as the paper's baseline.)"""
    return task.avoidance and task.start_weave_s > 0 and task.start_weave_radps != 0


def weave_direction_ne(
    task: TaskParams,
    direction_ne: ArrayLike,
    t_s: float,
    clock_s: ArrayLike | None,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The start manoeuvre: the remembered direction turned by rate x time since the last step.

    `direction_ne` `(..., 2)` is the direction the task would keep; `clock_s` `(..., 2)` holds
    each drone's first and previous decision times (NaN or None: none yet; this step becomes
    the first). While t_s - first < `start_weave_s` the direction turns by `start_weave_radps`
    x (t_s - previous); afterwards, and on the first step, it is returned unchanged. Returns
    the direction and the new clock (first, t_s). The rules of the task still act on top: the
    wall rule or a cone replaces the turned direction as they would the straight one.
    """
    d = np.asarray(direction_ne, dtype=float)
    shape = d.shape[:-1]
    clock = np.full((*shape, 2), np.nan) if clock_s is None else np.asarray(clock_s, dtype=float)
    clock = np.broadcast_to(clock, (*shape, 2))
    first = np.where(np.isnan(clock[..., 0]), t_s, clock[..., 0])
    prev = clock[..., 1]
    dt = np.where(np.isnan(prev), 0.0, np.maximum(t_s - prev, 0.0))
    on = (t_s - first) < task.start_weave_s
    angle = np.where(on, task.start_weave_radps * dt, 0.0)
    turned = _turn(np.cos(angle).reshape(-1), np.sin(angle).reshape(-1), d.reshape(-1, 2))
    return turned.reshape(d.shape), np.stack([first, np.full(shape, float(t_s))], axis=-1)


def _turn(c: NDArray[np.float64], s: NDArray[np.float64], v: NDArray[np.float64]) -> NDArray:
    """`frames.rotate` of 2-vectors `(k, ..., 2)` by angles given by their cos and sin `(k,)`
    (computed once per step and shared by every rotation with the same angle)."""
    c = c.reshape(c.shape + (1,) * (v.ndim - 2))
    s = s.reshape(s.shape + (1,) * (v.ndim - 2))
    x, y = v[..., 0], v[..., 1]
    out = np.empty(np.broadcast_shapes(x.shape, c.shape) + (2,))
    np.subtract(c * x, s * y, out=out[..., 0])
    np.add(s * x, c * y, out=out[..., 1])
    return out


def _wall_admissible(
    task: TaskParams,
    cand_b: NDArray[np.float64],
    pos: NDArray[np.float64],
    cos_yaw: NDArray[np.float64],
    sin_yaw: NDArray[np.float64],
) -> NDArray[np.bool_]:
    """Candidates `(k, K, 2)` that approach no border closer than d_safe -> `(k, K)`."""
    cand_ne = _turn(cos_yaw, sin_yaw, cand_b)
    near = task.arena.edge_distances_m(pos) < task.d_safe_m  # (k, E)
    approach = (cand_ne @ task.arena.inward_normals_ne.T) < 0  # (k, K, E)
    return ~(approach & near[..., None, :]).any(axis=-1)


def _least_bad(
    cand: NDArray[np.float64],
    ok: NDArray[np.bool_],
    n_used: NDArray[np.int64],
    cones: Cones,
) -> EscapeResult:
    """For boxed-in drones: the first clockwise wall-respecting candidate in the fewest cones.

    `ok` marks the used, wall-respecting candidates; `found` is False (and the velocity zero:
    stop) only if there is none. `n_rejected` counts every candidate tried (`n_used`).
    """
    score = np.where(ok, inside_each(cand, cones).sum(axis=-1), np.iinfo(np.int64).max)
    res = first_admissible(cand, ok & (score == score.min(axis=-1, keepdims=True)))
    return res._replace(n_rejected=n_used)


def _flat(a: NDArray, shape: tuple[int, ...], flat: tuple[int, ...]) -> NDArray:
    """`a` broadcast to `shape`, reshaped to `flat` (no copy when it already has the shape)."""
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    return a.reshape(flat)


def decide(
    task: TaskParams,
    cone_params: ConeParams,
    cones: Cones,
    own_vel_body_mps: ArrayLike,
    own_pos_ne_m: ArrayLike,
    yaw_rad: ArrayLike,
    prev_direction_ne: ArrayLike,
) -> TaskOutput:
    """Apply the room task's policy once: (cones, own state, previous direction) -> command.

    The batch is worked flat; the escape search runs only for the drones whose rule needs it
    (the rest of the batch costs nothing there); the result is the same as searching for
    everyone.
    """
    if task.policy == "orca":
        raise ValueError("policy 'orca' decides with companion.core.orca_task.decide_orca")
    vel_b = np.asarray(own_vel_body_mps, dtype=float)
    pos = np.asarray(own_pos_ne_m, dtype=float)
    yaw = np.asarray(yaw_rad, dtype=float)
    prev = np.asarray(prev_direction_ne, dtype=float)
    n = cones.active.shape[-1]
    shape = np.broadcast_shapes(
        vel_b.shape[:-1],
        pos.shape[:-1],
        yaw.shape,
        prev.shape[:-1],
        cones.active.shape[:-1],
        cones.axis_rad.shape[:-1],
        cones.half_angle_rad.shape[:-1],
        cones.apex_mps.shape[:-2],
    )
    b = math.prod(shape)
    vel_b = _flat(vel_b, (*shape, 2), (b, 2))
    pos = _flat(pos, (*shape, 2), (b, 2))
    yaw = _flat(yaw, shape, (b,))
    prev_dir = _unit(_flat(prev, (*shape, 2), (b, 2)), np.array([1.0, 0.0]))
    cones = Cones(
        _flat(cones.apex_mps, (*shape, n, 2), (b, n, 2)),
        _flat(cones.axis_rad, (*shape, n), (b, n)),
        _flat(cones.half_angle_rad, (*shape, n), (b, n)),
        _flat(np.asarray(cones.active, dtype=bool) & task.avoidance, (*shape, n), (b, n)),
    )
    v_nom = task.v_nominal_mps
    c, s = np.cos(yaw), np.sin(yaw)  # body -> north-east
    minus = -yaw
    cn, sn = np.cos(minus), np.sin(minus)  # north-east -> body

    wall = wall_state(task.arena, pos, _turn(c, s, vel_b), task.d_safe_m)
    in_cones = inside_union(vel_b[:, None, :], cones)[:, 0]
    prev_b = v_nom * _turn(cn, sn, prev_dir)
    f = _Flat(pos, c, s, cn, sn, prev_dir, prev_b, towards_centre_ne(task.arena, pos), wall.m1,
              in_cones, cones)  # fmt: skip
    cmd_b = prev_b.copy()
    rule = np.zeros(b, dtype=np.int8)  # Rule.NONE
    n_rej = np.zeros(b, dtype=np.int64)
    rule_of = _paper_rule if task.policy == "paper" else _combined_rule
    rule_of(task, cone_params, f, cmd_b, rule, n_rej)

    new_dir = _unit(_turn(c, s, cmd_b), prev_dir)
    return TaskOutput(
        command_body_mps=cmd_b.reshape(*shape, 2),
        direction_ne=new_dir.reshape(*shape, 2),
        rule=rule.reshape(shape),
        n_rejected=n_rej.reshape(shape),
        wall=WallState(*(a.reshape(shape) for a in wall)),
        velocity_in_cones=in_cones.reshape(shape),
    )


class _Flat(NamedTuple):
    """What both rules read, per drone of the flat batch `(b, ...)`."""

    pos: NDArray[np.float64]  #: own position NE
    c: NDArray[np.float64]  #: cos, sin of the yaw (body -> NE)
    s: NDArray[np.float64]
    cn: NDArray[np.float64]  #: cos, sin of minus the yaw (NE -> body)
    sn: NDArray[np.float64]
    prev_dir: NDArray[np.float64]  #: previous command direction NE (unit)
    prev_b: NDArray[np.float64]  #: it at the nominal speed, in the body frame
    centre_dir: NDArray[np.float64]  #: towards the arena centre NE
    m1: NDArray[np.bool_]  #: the wall rule acts
    in_cones: NDArray[np.bool_]  #: the own velocity lies in a cone
    cones: Cones


def _paper_rule(
    task: TaskParams, cone_params: ConeParams, f: _Flat, cmd_b: NDArray, rule: NDArray,
    n_rej: NDArray,
) -> None:  # fmt: skip
    """Sec. 5.1: M1 over M2 (escape search from the previous command where the own velocity
    is in a cone); writes the rows it decides into `cmd_b`, `rule`, `n_rej`."""
    v_nom, m1 = task.v_nominal_mps, f.m1
    rows = np.flatnonzero(f.in_cones & ~m1)
    if rows.size:
        res = escape_search_rows(
            f.prev_b[rows],
            np.full(rows.size, v_nom),
            Cones(*(a[rows] for a in f.cones)),
            cone_params,
        )
        cmd_b[rows] = res.velocity_mps
        rule[rows] = np.where(res.found, Rule.M2, Rule.FALLBACK)
        n_rej[rows] = res.n_rejected
    if m1.any():
        cmd_b[m1] = v_nom * _turn(f.cn[m1], f.sn[m1], f.centre_dir[m1])
        rule[m1] = Rule.M1


def _combined_rule(
    task: TaskParams, cone_params: ConeParams, f: _Flat, cmd_b: NDArray, rule: NDArray,
    n_rej: NDArray,
) -> None:  # fmt: skip
    """One search that respects walls and cones (from the centre direction when M1 acts);
    boxed in, the wall-respecting candidate in the fewest cones. Writes as `_paper_rule`."""
    v_nom, m1 = task.v_nominal_mps, f.m1
    cmd_in_cones = inside_union(f.prev_b[:, None, :], f.cones)[:, 0]
    rows = np.flatnonzero(m1 | f.in_cones | cmd_in_cones)
    if not rows.size:
        return
    m1_r = m1[rows]
    start = np.where(m1_r[:, None], f.centre_dir[rows], f.prev_dir[rows])
    start = _turn(f.cn[rows], f.sn[rows], start)
    speed = np.full(rows.size, v_nom)
    cones_r = Cones(*(a[rows] for a in f.cones))
    levels, valid = speed_levels(speed, cone_params)
    m = cone_params.n_headings
    cand = candidates(start, levels, math.radians(cone_params.step_deg), m)
    used = np.repeat(valid, m, axis=-1)
    walls_ok = _wall_admissible(task, cand, f.pos[rows], f.c[rows], f.s[rows])
    both = escape_search_rows(start, speed, cones_r, cone_params, walls_ok)
    vel, rej = both.velocity_mps, both.n_rejected
    rule_r = np.where(m1_r, Rule.M1, Rule.M2).astype(np.int8)
    boxed = np.flatnonzero(~both.found)  # no cone-free velocity that respects the walls
    if boxed.size:
        least = _least_bad(
            cand[boxed],
            used[boxed] & walls_ok[boxed],
            used[boxed].sum(axis=-1).astype(np.int64),
            Cones(*(a[boxed] for a in cones_r)),
        )
        vel[boxed] = least.velocity_mps
        rej[boxed] = least.n_rejected
        rule_r[boxed] = Rule.FALLBACK
    cmd_b[rows] = vel
    rule[rows] = rule_r
    n_rej[rows] = rej
