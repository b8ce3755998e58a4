"""The room task with ORCA instead of collision cones (`TaskParams.policy = "orca"`).

The preferred velocity is what the paper's task flies when no cone is in the way: the previous
command direction at `v_nominal_mps`, or towards the arena centre when the wall rule M1 fires.
ORCA (`companion.core.orca`) then picks the velocity closest to it that leaves every neighbour's
reciprocal half-plane, from the same estimates the cones would use (relative position and the
neighbour's velocity in the own body frame). Borders closer than `d_safe_m` are hard half-planes
(do not approach them), never relaxed, like RVO2's obstacles. Rule codes: M1 when the wall rule
fired, M2 when ORCA changed the preferred velocity, NONE otherwise.
"""

from __future__ import annotations

import dataclasses

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.cones import ConeParams, Cones
from companion.core.frames import body_to_ne, ne_to_body
from companion.core.orca import Lines, OrcaParams, new_velocity
from companion.core.task import TaskOutput, TaskParams, decide
from companion.core.types import Rule

CHANGED_MPS = 1e-6  #: ORCA "acted" when it moved the preferred velocity by more than this


def wall_lines(
    task: TaskParams, pos_ne_m: NDArray[np.float64], yaw_rad: NDArray[np.float64]
) -> Lines:
    """Hard half-planes `(..., E)` in the body frame: n_b . v >= 0 for every border closer than
    `d_safe_m` (n_b its inward normal in the body frame)."""
    near = task.arena.edge_distances_m(pos_ne_m) < task.d_safe_m  # (..., E)
    normals = task.arena.inward_normals_ne  # (E, 2)
    n_b = ne_to_body(normals, np.asarray(yaw_rad)[..., None])  # (..., E, 2)
    direction = np.stack([n_b[..., 1], -n_b[..., 0]], axis=-1)  # det(d, v) = n_b . v
    return Lines(np.zeros_like(direction), direction, near)


def decide_orca(
    task: TaskParams,
    orca: OrcaParams,
    combined_radius_m: float,
    rel_pos_body_m: ArrayLike,
    nbr_vel_body_mps: ArrayLike,
    active: ArrayLike,
    own_vel_body_mps: ArrayLike,
    own_pos_ne_m: ArrayLike,
    yaw_rad: ArrayLike,
    prev_direction_ne: ArrayLike,
) -> TaskOutput:
    """One ORCA decision per drone; shapes as `task.decide`, neighbours on axis -2 (..., n, 2)."""
    rel = np.asarray(rel_pos_body_m, dtype=float)
    act = np.asarray(active, dtype=bool)
    n = rel.shape[-2]
    idle = Cones(
        np.zeros((*act.shape, 2)), np.zeros(act.shape), np.zeros(act.shape), np.zeros_like(act)
    )
    nominal = dataclasses.replace(task, policy="paper", avoidance=False)
    pref = decide(
        nominal, ConeParams(), idle, own_vel_body_mps, own_pos_ne_m, yaw_rad, prev_direction_ne
    )
    shape = pref.rule.shape
    pos = np.broadcast_to(np.asarray(own_pos_ne_m, dtype=float), (*shape, 2))
    yaw = np.broadcast_to(np.asarray(yaw_rad, dtype=float), shape)
    hard = wall_lines(task, pos, yaw)
    act = np.broadcast_to(act, (*shape, n)) & task.avoidance
    cmd = new_velocity(
        np.broadcast_to(rel, (*shape, n, 2)),
        np.broadcast_to(np.asarray(own_vel_body_mps, dtype=float), (*shape, 2)),
        np.broadcast_to(np.asarray(nbr_vel_body_mps, dtype=float), (*shape, n, 2)),
        combined_radius_m + orca.margin_m,
        act,
        pref.command_body_mps,
        orca,
        hard,
    )
    changed = np.hypot(*np.moveaxis(cmd - pref.command_body_mps, -1, 0)) > CHANGED_MPS
    rule = np.where(pref.rule == Rule.M1, Rule.M1, np.where(changed, Rule.M2, Rule.NONE))
    new_dir = body_to_ne(cmd, yaw)
    norm = np.hypot(new_dir[..., 0], new_dir[..., 1])[..., None]
    direction = np.where(norm > 1e-9, new_dir / np.maximum(norm, 1e-12), pref.direction_ne)
    return pref._replace(
        command_body_mps=cmd,
        direction_ne=direction,
        rule=rule.astype(np.int8),
        velocity_in_cones=changed,
    )
