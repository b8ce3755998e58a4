"""The oracle: the Brain's decision with perfect relative positions and velocities.

`OracleDecider` replaces `BrainDecider` in `simulate(..., decider_factory=OracleDecider)`. Every
tick the simulator hands it the true positions and velocities (`observe_truth`); it puts the
true relative position and the neighbour's true velocity of every other drone, in the frame of
the own *measured* yaw (the frame the command is flown in: the simulator turns commands to
north-east with that yaw, as the daemon does), into the slots of a Brain state, and calls the
very decision step of `companion.core.brain` (cones + task, or ORCA with `policy = "orca"`). So
it is the decision rule's own limit: whatever it still collides is the rule's, not the filter's.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.core.brain import OwnArrays, initial_state, select_backend
from companion.core.frames import ne_to_body
from companion.core.state import VX_I, VX_JRI, Z_I, Z_J, X
from sitl_harness.batch.simulator import Cell, Decision, brain_params


class OracleDecider:
    """Perfect neighbour knowledge for R runs x N drones (see the module docstring)."""

    def __init__(self, cell: Cell, n_runs: int) -> None:
        n = cell.team_size
        self.params = brain_params(cell)
        self._backend = select_backend(self.params)
        self.v_nominal_mps = self.params.task.v_nominal_mps
        self.n = n
        self.n_slots = max(1, n - 1)
        self._others = np.array([[j for j in range(n) if j != i] for i in range(n)], dtype=np.intp)
        if n == 1:
            self._others = np.zeros((1, 1), dtype=np.intp)
        self._rows = np.arange(n)[:, None]
        self._direction = initial_state((n_runs, n), self.n_slots).direction_ne
        self._clock: NDArray[np.float64] | None = None
        self._pos: NDArray[np.float64] | None = None
        self._vel: NDArray[np.float64] | None = None

    def drop(self, keep: NDArray[np.intp]) -> None:
        self._direction = self._direction[keep]
        if self._clock is not None:
            self._clock = self._clock[keep]

    def observe_truth(self, pos_ne_m: NDArray[np.float64], vel_ne_mps: NDArray[np.float64]) -> None:
        """True positions and velocities (R, N, 2) of the active runs at this tick."""
        self._pos, self._vel = pos_ne_m, vel_ne_mps

    def step(
        self,
        t_s: float,
        vx_body_mps: NDArray[np.float64],
        vy_body_mps: NDArray[np.float64],
        yaw_rad: NDArray[np.float64],
        height_m: NDArray[np.float64],
        pos_ne_m: NDArray[np.float64],
        received: NDArray[np.bool_],
        rx: NDArray[np.float64],
    ) -> Decision:
        del vx_body_mps, vy_body_mps, received, rx  # the oracle needs none of the messages
        assert self._pos is not None and self._vel is not None, "observe_truth first"
        r, n = pos_ne_m.shape[:2]
        yaw = np.broadcast_to(yaw_rad, (r, n))
        rows, others = self._rows, self._others
        own_vel_b = ne_to_body(self._vel, yaw)  # (R, N, 2)
        rel_ne = self._pos[:, others] - self._pos[:, :, None]  # (R, N, S, 2)
        rel_b = ne_to_body(rel_ne, yaw[..., None])
        nbr_vel_b = ne_to_body(self._vel[:, others], yaw[..., None])
        s = self.n_slots
        state = initial_state((r, n), s)
        x = state.x
        x[..., X : X + 2] = rel_b
        x[..., VX_I : VX_I + 2] = own_vel_b[:, :, None]
        x[..., VX_JRI : VX_JRI + 2] = nbr_vel_b
        h = np.broadcast_to(height_m, (r, n))
        x[..., Z_I] = h[..., None]
        x[..., Z_J] = h[:, others]
        active = np.full((r, n, s), n > 1)
        state = state._replace(
            x=x,
            P=np.zeros_like(state.P),  # perfect knowledge: no uncertainty margin on the cones
            active=active,
            last_rx_s=np.full((r, n, s), t_s),
            direction_ne=self._direction,
            clock_s=self._clock,  # the start manoeuvre's clock, kept like the direction
        )
        own = OwnArrays(
            own_vel_b[..., 0], own_vel_b[..., 1], yaw, h, pos_ne_m[..., 0], pos_ne_m[..., 1]
        )
        state, cmd, rule, _ = self._backend.decide(state, t_s, own)
        self._direction = state.direction_ne
        self._clock = state.clock_s
        est = np.zeros((r, n, n, 2))
        valid = np.zeros((r, n, n), dtype=bool)
        if n > 1:
            est[:, rows, others] = rel_b
            valid[:, rows, others] = True
        return Decision(cmd, rule, est, valid)


def oracle_factory(cell: Cell, n_runs: int) -> Any:
    """`decider_factory` for `simulate`."""
    return OracleDecider(cell, n_runs)
