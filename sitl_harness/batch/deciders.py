"""The batch simulator's deciders by name: the registry a cell's `decider` is looked up in.

"brain": `BrainDecider`, the batched Brain of `companion.core.brain` on what the radio
delivered; "oracle": `oracle.OracleDecider`, the same decision on true relative positions and
velocities (the decision rule's limit). Each is built as `factory(cell, n_runs)`.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import NDArray

from companion.core.brain import BatchBrain, OwnArrays, ReceptionArrays
from sitl_harness.batch import decision as d
from sitl_harness.batch.oracle import OracleDecider
from sitl_harness.errors import ParameterError

if TYPE_CHECKING:
    from sitl_harness.batch.simulator import Cell


class BrainDecider:
    """The batched Brain of companion.core.brain for R runs x N drones, one slot per neighbour
    (`decision.SlotMap`)."""

    def __init__(self, cell: Cell, n_runs: int) -> None:
        n = cell.team_size
        self.slots = d.SlotMap(n)
        self.params = d.brain_params(cell)
        if self.params.n_slots < self.slots.n_slots:
            raise ParameterError(f"brain.n_slots must be >= {self.slots.n_slots} for {n} MAVs")
        self.brain = BatchBrain(self.params, (n_runs, n), self.slots.n_slots)
        self.v_nominal_mps = self.params.task.v_nominal_mps
        #: the autopilots' yaw rates (exact, as a gyro's to ~0.01 rad/s), for `yaw_rate_model`
        self._yaw_rate = np.resize(np.asarray(cell.sim.yaw_rate_radps), n)

    def drop(self, keep: NDArray[np.intp]) -> None:
        self.brain.select(keep)

    def step(self, tick: d.Tick) -> d.Decision:
        own = OwnArrays(
            tick.vx_body_mps, tick.vy_body_mps, tick.yaw_rad, tick.height_m,
            tick.pos_ne_m[..., 0], tick.pos_ne_m[..., 1],
            self._yaw_rate if self.params.yaw_rate_model else None,
        )  # fmt: skip
        got = self.slots.to_slots(tick.received)  # (R, N, S)
        if tick.received.shape[-1] == 1:
            got = np.zeros_like(got)
        f = self.slots.to_slots(tick.rx)  # (R, N, S, fields)
        rec = ReceptionArrays(
            received=got,
            seq=f[..., d.RX_SEQ].astype(np.int64),
            vx_body_mps=f[..., d.RX_VX],
            vy_body_mps=f[..., d.RX_VY],
            yaw_rad=f[..., d.RX_YAW],
            height_m=f[..., d.RX_Z],
            rx_time_s=f[..., d.RX_T],
            rssi_dbm=f[..., d.RX_RSSI],
            range_m=f[..., d.RX_RANGE],
        )
        out = self.brain.step(tick.t_s, own, rec)
        diag = out.diagnostics
        est, valid = self.slots.estimates(diag.rel_pos_body_m, diag.active)
        return d.Decision(out.command_body_mps, out.rule, est, valid)


DeciderFactory = Callable[["Cell", int], d.Decider]

#: decider name -> factory(cell, n_runs)
DECIDERS: Mapping[str, DeciderFactory] = {"brain": BrainDecider, "oracle": OracleDecider}


def decider_for(cell: Cell, n_runs: int) -> d.Decider:
    """The decider the cell names, for `n_runs` runs."""
    return DECIDERS[cell.decider](cell, n_runs)
