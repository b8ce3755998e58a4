"""The seam between the Brain and the code that does its arithmetic: one `Backend` per Brain.

A backend is chosen once, when a Brain is built (`brain.select_backend`: the numpy reference,
or the compiled kernels where they implement the parameters), and then just called: the Brain
never asks again which one it is on. `NumpyBackend` (`companion.core.reference`) is the
reference; `NumbaBackend` (`companion.core.compiled.brain_glue`) computes the same numbers to
rounding (tested at 1e-9).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, NamedTuple, Protocol

import numpy as np
from numpy.typing import NDArray

from companion.core.brain_state import BrainState, OwnArrays, ReceptionArrays, expire
from companion.core.brain_state import reception_arrays as _reception_arrays
from companion.core.compiled import layout

if TYPE_CHECKING:
    from companion.core.brain import BrainParams

#: one reception for `Backend.step_single`: the `layout.RX_*` columns (NaN: range not measured)
ReceptionRow = tuple[int, int, float, float, float, float, float, float, float]


class SingleOut(NamedTuple):
    """A single Brain's step as plain Python numbers (what its diagnostics are built from)."""

    command_x_mps: float
    command_y_mps: float
    rule: int
    n_rejected: int
    wall_distance_m: float
    velocity_in_cones: bool
    n_accepted: int
    n_ignored: int
    n_gated: int
    n_reset: int
    created: list[bool]  #: per slot: started this step
    slots: list[list[float]]  #: per slot, the `layout.SL_*` columns


class Backend(Protocol):
    """What a Brain needs done, for one (frozen) `BrainParams` given when the backend is made."""

    name: str  #: "numpy" or "numba"
    #: `ingest(..., inplace=True)` updates the given state's arrays where they stand
    updates_in_place: bool

    def ingest(
        self, state: BrainState, own: OwnArrays, rx: ReceptionArrays, inplace: bool = False
    ) -> tuple[BrainState, dict[str, NDArray]]:
        """Predict and update the filters of the slots with an acceptable reception."""
        ...

    def decide(
        self, state: BrainState, t_s: float, own: OwnArrays
    ) -> tuple[BrainState, NDArray[np.float64], NDArray[np.int8], dict[str, NDArray]]:
        """Cones, room task and speed clamp: new state, command, rule, per-slot information."""
        ...

    def step_single(
        self, state: BrainState, t_s: float, own: OwnArrays, rec: list[ReceptionRow]
    ) -> tuple[BrainState, SingleOut]:
        """A single Brain's whole step (expire, the receptions `rec` in time order, decide);
        the state it returns is the Brain's from now on (its arrays may be updated in place)."""
        ...


def step_by_rounds(
    backend: Backend,
    params: BrainParams,
    state: BrainState,
    t_s: float,
    own: OwnArrays,
    rec: list[ReceptionRow],
) -> tuple[BrainState, SingleOut]:
    """`Backend.step_single` from the backend's batched `ingest` and `decide`: the receptions
    in rounds of at most one per slot (in the given order: oldest first), then the decision."""
    n_slots = params.n_slots
    state, _ = expire(params, state, t_s)
    rounds: list[dict[int, ReceptionRow]] = []
    for row in rec:
        slot = row[layout.RX_SLOT]
        k = next((k for k, rd in enumerate(rounds) if slot not in rd), len(rounds))
        if k == len(rounds):
            rounds.append({})
        rounds[k][slot] = row
    n_acc = n_ignored = n_gated = n_reset = 0
    created = [False] * n_slots
    for rd in rounds:
        rx = _reception_arrays(rd, n_slots)
        state, ing = backend.ingest(state, own, rx, inplace=backend.updates_in_place)
        count = np.count_nonzero  # a single Brain's few slots: C counts, not ndarray.sum
        n_acc += count(ing["accepted"])
        n_ignored += count(ing["ignored"])
        n_gated += sum(ing["n_gated"].tolist())
        n_reset += count(ing["reset"])
        for s in np.flatnonzero(ing["created"]).tolist():
            created[s] = True
    state, cmd, rule, dec = backend.decide(state, t_s, own)
    rel_pos, rel_vel = dec["rel_pos_body_m"].tolist(), dec["rel_vel_body_mps"].tolist()
    rng_m, bearing = dec["range_m"].tolist(), dec["bearing_rad"].tolist()
    alpha, last_rx = dec["cone_alpha_rad"].tolist(), state.last_rx_s.tolist()
    slots = [[0.0] * layout.N_SLOT_OUT for _ in range(n_slots)]
    for s, row in enumerate(slots):
        row[layout.SL_REL_X], row[layout.SL_REL_Y] = rel_pos[s]
        row[layout.SL_RANGE], row[layout.SL_BEARING] = rng_m[s], bearing[s]
        row[layout.SL_ALPHA], row[layout.SL_LAST_RX] = alpha[s], last_rx[s]
        row[layout.SL_VEL_X], row[layout.SL_VEL_Y] = rel_vel[s]
    out = SingleOut(
        float(cmd[0]), float(cmd[1]), int(rule), int(dec["n_rejected"]),
        float(dec["wall_distance_m"]), bool(dec["velocity_in_cones"]), n_acc, n_ignored,
        n_gated, n_reset, created, slots,
    )  # fmt: skip
    return state, out
