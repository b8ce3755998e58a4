"""What the batch simulator hands its deciders each tick and what they hand back.

A decider decides for R runs x N drones at once (`Decider`): the Brain on what the radio
delivered (`deciders.BrainDecider`), or the oracle on the truth (`oracle.OracleDecider`). Both
see the same `Tick` and keep their per-drone arrays in slots: drone i's neighbours in the order
of `SlotMap` (neighbour j in slot j - (j > i), no slot for itself).
"""

from __future__ import annotations

import dataclasses
from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.core.brain import BrainParams
from companion.core.cones import ConeParams
from companion.core.methods import DEFAULT_METHOD, with_method
from companion.core.task import Arena, TaskParams
from sitl_harness.errors import ParameterError

if TYPE_CHECKING:
    from sitl_harness.batch.simulator import Cell

#: fields of a delivered message per link (R, N_rx, N_tx, N_RX_FIELDS), as handed to deciders:
#: the sender's measured body velocity, yaw and height, then RSSI, UWB range, receive time, seq
RX_VX, RX_VY, RX_YAW, RX_Z, RX_RSSI, RX_RANGE, RX_T, RX_SEQ = range(8)
N_RX_FIELDS = 8


class Tick(NamedTuple):
    """One control tick of the active runs, as every decider sees it."""

    t_s: float
    vx_body_mps: NDArray[np.float64]  #: (R, N) measured own body velocity
    vy_body_mps: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]  #: (R, N) measured yaw
    height_m: NDArray[np.float64]  #: (R, N) measured height
    pos_ne_m: NDArray[np.float64]  #: (R, N, 2) true positions (the wall rule's input, exact)
    vel_ne_mps: NDArray[np.float64]  #: (R, N, 2) true velocities (the oracle's alone)
    received: NDArray[np.bool_]  #: (R, N_rx, N_tx) a message arrived on this link
    rx: NDArray[np.float64]  #: (R, N_rx, N_tx, N_RX_FIELDS) what it carried


class Decision(NamedTuple):
    """What the deciders return per tick, for the active runs."""

    command_body_mps: NDArray[np.float64]  #: (R, N, 2)
    rule: NDArray[np.int8]  #: (R, N) Rule codes
    est_rel_body_m: NDArray[np.float64]  #: (R, N, N, 2) neighbour j in drone i's body frame
    est_valid: NDArray[np.bool_]  #: (R, N, N) slot j of drone i holds an estimate


class Decider(Protocol):
    """Decides the commands of R runs x N drones, tick after tick."""

    v_nominal_mps: float  #: the speed the drones start with (towards the arena centre)

    def step(self, tick: Tick) -> Decision:
        """This tick's commands (and estimates, for the metrics)."""
        ...

    def drop(self, keep: NDArray[np.intp]) -> None:
        """Keep only these rows of the active runs (the others ended)."""
        ...


class SlotMap:
    """Drone i's neighbours in slot order: neighbour j sits in slot j - (j > i), so no slot is
    spent on a drone's own (never heard) link; maps (R, N, N, ...) to (R, N, S, ...) and back."""

    def __init__(self, n: int) -> None:
        self.n = n
        self.n_slots = max(1, n - 1)
        #: others[i] = the neighbours of drone i, in slot order
        self.others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp)
        if n == 1:
            self.others = np.zeros((1, 1), dtype=np.intp)
        self.rows = np.arange(n)[:, None]

    def to_slots(self, a: NDArray) -> NDArray:
        """(R, N, N, ...) per link -> (R, N, S, ...) per slot."""
        return a[:, self.rows, self.others]

    def estimates(
        self, rel_body_m: NDArray[np.float64], valid: NDArray[np.bool_] | bool
    ) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
        """Per-slot estimates (R, N, S, 2) and validity as the (R, N, N) arrays of `Decision`."""
        r, n = rel_body_m.shape[0], self.n
        est = np.zeros((r, n, n, 2))
        ok = np.zeros((r, n, n), dtype=bool)
        if n > 1:
            est[:, self.rows, self.others] = rel_body_m
            ok[:, self.rows, self.others] = valid
        return est, ok


def brain_params(cell: Cell) -> BrainParams:
    """The Brain's parameters for a cell: paper defaults, the cell's arena and MAV radius (cones
    use r = diameter / 2), then the cell's `brain` table: its `method` (`companion.core.methods`,
    default "swarmlink"; "paper" flies the paper's method bit for bit) and its other keys as
    explicit overrides on top (nested tables for nested groups, e.g.
    `{"method": "paper", "task": {"policy": "combined"}, "cones": {"kappa_alpha": 2.0}}`). A
    cell without avoidance also sets `task.avoidance = False` (no cones, no start weave)."""
    base = BrainParams(
        cones=ConeParams(radius_m=cell.diameter_m / 2),
        task=TaskParams(arena=Arena.square(cell.arena_side_m)),
        n_slots=cell.team_size,
    )
    if not isinstance(cell.brain, dict):
        raise ParameterError(f"brain must be a table of parameters, got {cell.brain!r}")
    values = dict(cell.brain)
    method = values.pop("method", DEFAULT_METHOD)
    try:
        params = with_method(base, method, values, "brain")
        if not cell.avoidance:  # hears nothing: the wall rule alone, no manoeuvre for estimates
            params = dataclasses.replace(
                params, task=dataclasses.replace(params.task, avoidance=False)
            )
        return params
    except ValueError as exc:
        raise ParameterError(str(exc)) from exc
