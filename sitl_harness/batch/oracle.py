"""The oracle: the Brain's decision with perfect relative positions and velocities.

`OracleDecider` (the "oracle" of `deciders.DECIDERS`) takes the true positions and velocities
of every tick (`decision.Tick`); it puts the true relative position and the neighbour's true
velocity of every other drone, in the frame of the own *measured* yaw (the frame the command is
flown in: the simulator turns commands to north-east with that yaw, as the daemon does), into
the slots of a Brain state, and calls the very decision of `companion.core.brain` (cones + task,
or ORCA with `policy = "orca"`). So it is the decision rule's own limit: whatever it still
collides is the rule's, not the filter's.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.core.brain import OwnArrays, initial_state, select_backend
from companion.core.frames import ne_to_body
from companion.core.state import VX_I, VX_JRI, Z_I, Z_J, X
from sitl_harness.batch.decision import Decision, SlotMap, Tick, brain_params

if TYPE_CHECKING:
    from sitl_harness.batch.simulator import Cell


class OracleDecider:
    """Perfect neighbour knowledge for R runs x N drones (see the module docstring)."""

    def __init__(self, cell: Cell, n_runs: int) -> None:
        n = cell.team_size
        self.params = brain_params(cell)
        self._backend = select_backend(self.params)
        self.v_nominal_mps = self.params.task.v_nominal_mps
        self.slots = SlotMap(n)
        self._direction = initial_state((n_runs, n), self.slots.n_slots).direction_ne
        self._clock: NDArray[np.float64] | None = None

    def drop(self, keep: NDArray[np.intp]) -> None:
        self._direction = self._direction[keep]
        if self._clock is not None:
            self._clock = self._clock[keep]

    def step(self, tick: Tick) -> Decision:
        """The decision on the truth (the messages are not read)."""
        t_s, true_pos, true_vel = tick.t_s, tick.pos_ne_m, tick.vel_ne_mps
        r, n = true_pos.shape[:2]
        yaw = np.broadcast_to(tick.yaw_rad, (r, n))
        others = self.slots.others
        own_vel_b = ne_to_body(true_vel, yaw)  # (R, N, 2)
        rel_ne = true_pos[:, others] - true_pos[:, :, None]  # (R, N, S, 2)
        rel_b = ne_to_body(rel_ne, yaw[..., None])
        nbr_vel_b = ne_to_body(true_vel[:, others], yaw[..., None])
        s = self.slots.n_slots
        state = initial_state((r, n), s)
        x = state.x
        x[..., X : X + 2] = rel_b
        x[..., VX_I : VX_I + 2] = own_vel_b[:, :, None]
        x[..., VX_JRI : VX_JRI + 2] = nbr_vel_b
        h = np.broadcast_to(tick.height_m, (r, n))
        x[..., Z_I] = h[..., None]
        x[..., Z_J] = h[:, others]
        state = state._replace(
            x=x,
            P=np.zeros_like(state.P),  # perfect knowledge: no uncertainty margin on the cones
            active=np.full((r, n, s), n > 1),
            last_rx_s=np.full((r, n, s), t_s),
            direction_ne=self._direction,
            clock_s=self._clock,  # the start manoeuvre's clock, kept like the direction
        )
        own = OwnArrays(
            own_vel_b[..., 0], own_vel_b[..., 1], yaw, h, true_pos[..., 0], true_pos[..., 1]
        )
        state, cmd, rule, _ = self._backend.decide(state, t_s, own)
        self._direction = state.direction_ne
        self._clock = state.clock_s
        est, valid = self.slots.estimates(rel_b, True)
        return Decision(cmd, rule, est, valid)
