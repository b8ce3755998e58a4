"""What the decision takes from the filters, whichever backend decides: each estimate moved on
to the step time, the uncertainty margin of its cone, the command direction before the first
command, and the start weave's turn of that direction."""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.core.brain_state import BrainState, OwnArrays
from companion.core.cones import uncertainty_margin_m
from companion.core.state import VX_I, VX_JRI, X, Y
from companion.core.task import towards_centre_ne, weave_direction_ne, weave_on

if TYPE_CHECKING:
    from companion.core.brain import BrainParams


def own_arrays(own: OwnArrays) -> tuple[NDArray[np.float64], ...]:
    """The six own-state fields as float arrays."""
    return tuple(np.asarray(a, dtype=float) for a in own[:6])


def command_direction_ne(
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


def extrapolated_position(state: BrainState, age_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """Each estimate's relative position moved on by its relative velocity over `age_s`."""
    x = state.x
    return (
        x[..., X : Y + 1]
        + (x[..., VX_JRI : VX_JRI + 2] - x[..., VX_I : VX_I + 2]) * age_s[..., None]
    )


def cone_margin_m(
    params: BrainParams, state: BrainState, rel_pos: NDArray[np.float64]
) -> NDArray[np.float64]:
    """The uncertainty-aware cones' per-neighbour margin (`cones.uncertainty_margin_m`)."""
    cp = params.cones
    cov = state.P[..., X : Y + 1, X : Y + 1]
    return uncertainty_margin_m(rel_pos, cov, cp.uncertainty_sigmas, cp.uncertainty_cap_m)


def before_kernel_decision(
    params: BrainParams, state: BrainState, t_s: float, own: OwnArrays
) -> tuple[BrainState, NDArray[np.float64] | None]:
    """What the decision kernels take ready-made: the cones' margins (None: the paper's cones)
    and, with the start weave on, the command direction already turned (state updated)."""
    margin = None
    if params.cones.uncertainty_sigmas > 0:
        age = np.where(
            state.active, np.clip(t_s - state.last_rx_s, 0.0, params.silence_timeout_s), 0.0
        )
        margin = cone_margin_m(params, state, extrapolated_position(state, age))
    if weave_on(params.task):  # the kernels take the direction the task keeps: turn it here
        north, east = own_arrays(own)[4:6]
        prev_dir = command_direction_ne(params, state, np.stack([north, east], axis=-1))
        prev_dir, clock = weave_direction_ne(params.task, prev_dir, t_s, state.clock_s)
        state = state._replace(direction_ne=prev_dir, clock_s=clock)
    return state, margin
