"""The Brain: one drone's decision-maker, (time, own state, receptions) -> velocity command.

Both the daemon and the batch simulator drive exactly this code:

- `BatchBrain(params, batch_shape, n_slots)` steps many drones at once (e.g. R runs x N drones),
  with slot indices chosen by the caller (the batch simulator puts neighbour j in slot j; its
  `n_slots` overrides `params.n_slots`, and `select(rows)` drops finished runs):
  `.step(t_s, OwnArrays, ReceptionArrays) -> BatchOutput` (command `(..., 2)` in the body frame,
  rule codes `(...,)`, diagnostics). At most one reception per slot per step.
- `Brain(params, own_id)` is one drone: a thin sender-id -> slot mapping over the same batched
  kernel (batch shape `()`), so the two cannot diverge. `.step(t_s, own, receptions)` returns a
  `VelocityCommand` and `BrainDiagnostics`. Several receptions from one sender in one step are
  fed to the kernel in rounds, oldest first.

One step, per drone (all batched, no loop over drones or slots):

1. expire: a slot whose last accepted message is older than `silence_timeout_s` is freed;
2. ingest: a reception is accepted if its slot is free (a new neighbour: the filter starts with
   the position guess along the own flight direction, at the measured range) or if its sequence
   number is newer (RFC 1982 serial arithmetic on uint32, as the wire format) and its receive
   time not older than the last one; duplicates and older messages are ignored and counted.
   Accepted slots predict by their own dt (time since that neighbour's previous message, not a
   fixed 0.2 s), then update with the own-state rows and whatever range the reception carries
   (RSSI and/or UWB, NaN = absent), then the health check resets broken filters. The own
   state given to this step stands for the own state at every reception time in it. With
   `hypotheses` K > 1 each slot runs K such filters and the best-fitting one is the estimate;
3. decide: the estimates are extrapolated to `t_s` with the estimated relative velocity, the
   cones are built (eq. 8-12), the room task picks the command (sec. 5.1, `companion.core.task`)
   and its speed is clamped to `max_command_speed_mps` (2 m/s, as the paper's implementation).
   The first command, before any rule, is towards the arena centre.

Each Brain chooses its backend once, when it is built (`select_backend`: the compiled kernels
where they implement the parameters, else the numpy reference in `companion.core.reference`),
and then just calls it (`companion.core.backend`).

Own-state fields: velocity in the body frame (x fwd, y right), NED yaw, height up, and local
north/east position (for the wall rule). Estimates are in the own body frame at reception time.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import operator
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core import compiled
from companion.core.backend import Backend, ReceptionRow, SingleOut
from companion.core.brain_state import (
    SEQ_MODULUS,
    BrainState,
    OwnArrays,
    ReceptionArrays,
    expire,
    initial_state,
    seq_newer,
)
from companion.core.compiled import layout as L
from companion.core.cones import ConeParams
from companion.core.models import Models
from companion.core.orca import OrcaParams
from companion.core.reference import NumpyBackend, decide_step, ingest
from companion.core.task import TaskParams
from companion.core.types import OwnState, Reception, Rule, VelocityCommand

__all__ = [
    "SEQ_MODULUS", "BatchBrain", "BatchDiagnostics", "BatchOutput", "Brain", "BrainDiagnostics",
    "BrainParams", "BrainState", "NeighbourDiagnostics", "OwnArrays", "ReceptionArrays",
    "decide_step", "expire", "ingest", "initial_state", "select_backend", "seq_newer",
]  # fmt: skip


@dataclass(frozen=True)
class BrainParams:
    """Everything one Brain needs: EKF models, cones, task, slots and limits (paper defaults).

    `init_guess`: "flight_direction" (sec. 6.1: the first position guess lies along the own
    flight direction, at `init_distance_m` or, when None, at the measured range - UWB, else the
    RSSI inverted through the log-distance model - clipped to [0.1 m, the arena's diagonal]) or
    "one_metre" (x = y = 1 m, sec. 3.5). `gate_chi2` turns on the range innovation gate.

    `hypotheses` (beyond the paper, default 1 = the paper's single filter): K > 1 runs K EKFs per
    neighbour, started at the first guess turned by 2 pi k / K, all fed the same messages; the
    one whose ranges fitted best (log-likelihood, forgetting over `hypothesis_memory_s`) is the
    estimate the cones use. Range-only estimates are ambiguous until the drones turn (the mirror
    image fits as well): K filters keep the right answer in play instead of one wrong guess.
    """

    models: Models = field(default_factory=Models)
    gate_chi2: float | None = None
    init_guess: Literal["flight_direction", "one_metre"] = "flight_direction"
    init_distance_m: float | None = None
    init_position_sd_m: float = 5.0
    cones: ConeParams = field(default_factory=ConeParams)
    task: TaskParams = field(default_factory=TaskParams)
    orca: OrcaParams = field(default_factory=OrcaParams)  #: with task.policy = "orca"
    n_slots: int = 16
    silence_timeout_s: float = 2.0
    max_command_speed_mps: float = 2.0
    hypotheses: int = 1
    hypothesis_memory_s: float = 5.0
    #: predict with the own yaw rate (`models.TurningProcessModel`: the own body frame turns)
    #: instead of eq. 4's constant headings; needs `OwnArrays.yaw_rate_radps`
    yaw_rate_model: bool = False

    def __post_init__(self) -> None:
        problems = []
        if not (isinstance(self.hypotheses, int) and 1 <= self.hypotheses <= 16):
            problems.append(f"hypotheses must be an integer 1..16, got {self.hypotheses!r}")
        if not self.hypothesis_memory_s > 0:
            problems.append(f"hypothesis_memory_s must be > 0, got {self.hypothesis_memory_s}")
        if not (isinstance(self.n_slots, int) and self.n_slots >= 1):
            problems.append(f"n_slots must be an integer >= 1, got {self.n_slots!r}")
        if not self.silence_timeout_s > 0:
            problems.append(f"silence_timeout_s must be > 0, got {self.silence_timeout_s}")
        if not self.max_command_speed_mps > 0:
            problems.append(f"max_command_speed_mps must be > 0, got {self.max_command_speed_mps}")
        if self.init_guess not in ("flight_direction", "one_metre"):
            problems.append(f"init_guess must be flight_direction|one_metre: {self.init_guess!r}")
        if self.init_distance_m is not None and not self.init_distance_m > 0:
            problems.append(f"init_distance_m must be > 0, got {self.init_distance_m}")
        if self.gate_chi2 is not None and not self.gate_chi2 > 0:
            problems.append(f"gate_chi2 must be > 0, got {self.gate_chi2}")
        if problems:
            raise ValueError("bad Brain parameters: " + "; ".join(problems))

    @functools.cached_property
    def epsilon_alpha_m(self) -> float:
        """The cone margin in use (eq. 14 at half the arena side unless given)."""
        return self.cones.resolve_epsilon(self.task.arena.side_m)


class BatchDiagnostics(NamedTuple):
    """What one step did, for logs and plots (per drone `(...)`, per slot `(..., S)`)."""

    x: NDArray[np.float64]  #: (..., S, 10) estimates after this step's updates
    P: NDArray[np.float64]  #: (..., S, 10, 10)
    active: NDArray[np.bool_]  #: (..., S)
    rel_pos_body_m: NDArray[np.float64]  #: (..., S, 2) estimate extrapolated to t_s
    rel_vel_body_mps: NDArray[np.float64]  #: (..., S, 2) neighbour velocity in the own frame
    range_m: NDArray[np.float64]  #: (..., S) estimated range (eq. 1)
    bearing_rad: NDArray[np.float64]  #: (..., S) estimated bearing (eq. 2) = cone axis
    cone_alpha_rad: NDArray[np.float64]  #: (..., S) expansion angle (eq. 12)
    accepted: NDArray[np.bool_]  #: (..., S) receptions used this step
    ignored: NDArray[np.bool_]  #: (..., S) receptions dropped (duplicate / older)
    created: NDArray[np.bool_]  #: (..., S) slots started this step
    freed: NDArray[np.bool_]  #: (..., S) slots freed by silence this step
    n_gated: NDArray[np.int64]  #: (..., S) range rows dropped by the gate this step
    reset: NDArray[np.bool_]  #: (..., S) filters reset by the health check this step
    rule: NDArray[np.int8]  #: (...,) `Rule` code
    n_rejected: NDArray[np.int64]  #: (...,) escape candidates rejected
    wall_distance_m: NDArray[np.float64]  #: (...,)
    velocity_in_cones: NDArray[np.bool_]  #: (...,)


class BatchOutput(NamedTuple):
    command_body_mps: NDArray[np.float64]  #: (..., 2)
    rule: NDArray[np.int8]  #: (...,)
    diagnostics: BatchDiagnostics


def select_backend(params: BrainParams) -> Backend:
    """The backend a Brain with these params uses for its whole life: the compiled kernels
    when they can run here and implement some of it (`brain_glue.support`), else numpy."""
    reference = NumpyBackend(params)
    if not compiled.enabled():
        return reference
    from companion.core.compiled import brain_glue

    supported = brain_glue.support(params)
    if not (supported.ingest or supported.decide):
        return reference
    return brain_glue.NumbaBackend(params, supported, reference)


class BatchBrain:
    """Many Brains stepped together; slot indices are the caller's (see the module docstring).

    On the compiled path a step updates the filters of its state in place (no copy of every
    filter per step) while the BatchBrain owns them: from its own start or `select` until
    someone reads or sets `state`, after which the next step works on copies and owns those.
    The diagnostics' `x`, `P`, `active` and `rel_vel_body_mps` are views of the state: valid
    until the next step (copy them to keep them).
    """

    def __init__(
        self,
        params: BrainParams,
        batch_shape: tuple[int, ...],
        n_slots: int,
        backend: Backend | None = None,
    ) -> None:
        if not n_slots >= 1:
            raise ValueError(f"n_slots must be >= 1, got {n_slots}")
        self.params = params
        self.backend = select_backend(params) if backend is None else backend
        self.batch_shape = tuple(batch_shape)
        self.n_slots = int(n_slots)
        self._state = initial_state(self.batch_shape, self.n_slots, params.hypotheses)
        self._owned = True  #: no one else holds the state's arrays: a step may update them

    @property
    def state(self) -> BrainState:
        """The whole memory (the caller may keep it: the next step then works on copies)."""
        self._owned = False
        return self._state

    @state.setter
    def state(self, state: BrainState) -> None:
        self._state = state
        self._owned = False

    def step(self, t_s: float, own: OwnArrays, rx: ReceptionArrays) -> BatchOutput:
        """Expire, ingest this step's receptions, decide; returns command, rule, diagnostics."""
        backend = self.backend
        state, freed = expire(self.params, self._state, t_s)
        state, ing = backend.ingest(state, own, rx, inplace=self._owned)
        state, cmd, rule, dec = backend.decide(state, t_s, own)
        self._state = state
        # an ingest that copies returns fresh arrays: this BatchBrain owns them
        self._owned = backend.updates_in_place
        diag = BatchDiagnostics(
            x=state.x, P=state.P, active=state.active, freed=freed, rule=rule, **ing, **dec
        )
        return BatchOutput(cmd, rule, diag)

    def select(self, index: ArrayLike) -> None:
        """Keep only some rows of the first batch axis (e.g. drop finished runs)."""
        idx = np.asarray(index)
        self._state = BrainState(*(None if a is None else a[idx] for a in self._state))
        self._owned = True
        self.batch_shape = self._state.active.shape[:-1]


@dataclass(frozen=True, slots=True)
class NeighbourDiagnostics:
    """One neighbour slot as the Brain sees it after a step (own body frame)."""

    sender_id: int
    slot: int
    x: NDArray[np.float64]  #: (10,) filter state (eq. 4)
    P: NDArray[np.float64]  #: (10, 10)
    rel_pos_body_m: tuple[float, float]  #: extrapolated to the step time
    rel_vel_body_mps: tuple[float, float]
    range_m: float
    bearing_rad: float
    cone_alpha_rad: float
    last_rx_s: float


@dataclass(frozen=True, slots=True)
class BrainDiagnostics:
    """What one step of a single Brain did."""

    t_s: float
    rule: Rule
    n_rejected: int  #: escape candidates rejected
    wall_distance_m: float
    velocity_in_cones: bool
    neighbours: tuple[NeighbourDiagnostics, ...]
    created: tuple[int, ...] = ()  #: sender ids that got a slot this step
    freed: tuple[int, ...] = ()  #: sender ids dropped after silence this step
    n_accepted: int = 0
    n_ignored: int = 0  #: duplicate or older sequence numbers (and own echoes)
    n_no_slot: int = 0  #: receptions dropped because every slot was taken
    n_gated: int = 0
    n_reset: int = 0


class Brain:
    """One drone's Brain: sender ids mapped to the slots of a single drone's state.

    The Brain owns the arrays of `state`: on the compiled path a step updates them in place
    (no per-step copy of every filter). To start another Brain from this one's state, give it
    a copy (`BrainState(*(None if a is None else a.copy() for a in brain.state))`). Setting
    `params` (a reconfiguration) chooses the backend again (see the setter).
    """

    def __init__(self, params: BrainParams, own_id: int, backend: Backend | None = None) -> None:
        self._params = params
        self.backend = select_backend(params) if backend is None else backend
        self.own_id = int(own_id)
        self.state = initial_state((), params.n_slots, params.hypotheses)
        self._slot_of: dict[int, int] = {}

    @property
    def params(self) -> BrainParams:
        return self._params

    @params.setter
    def params(self, params: BrainParams) -> None:
        """A reconfiguration, in force from the next step; when the filter bank's shape changes
        (slots, hypotheses) a new empty one replaces it and the neighbours are re-learned."""
        old = self._params
        self._params = params
        self.backend = select_backend(params)
        if (params.n_slots, params.hypotheses) != (old.n_slots, old.hypotheses):
            self.state = initial_state((), params.n_slots, params.hypotheses)
            self._slot_of = {}

    @property
    def neighbour_ids(self) -> tuple[int, ...]:
        """Sender ids currently holding a slot, in slot order."""
        return tuple(sorted(self._slot_of, key=self._slot_of.__getitem__))

    def step(
        self, t_s: float, own: OwnState, receptions: Sequence[Reception]
    ) -> tuple[VelocityCommand, BrainDiagnostics]:
        """Take the receptions since the last step and return the command to fly now.

        A non-finite own state raises ValueError (nothing is stepped); a reception with a
        non-finite field is ignored and counted in `n_ignored`.
        """
        bad = [f for f in _OWN_FIELDS if not math.isfinite(getattr(own, f))]
        if bad or not math.isfinite(t_s):
            raise ValueError(
                f"Brain {self.own_id}: own state at t = {t_s} has non-finite "
                f"{', '.join(bad) or 't_s'}; not stepping (fix the autopilot state source)"
            )
        rate = own.yaw_rate_radps if self._params.yaw_rate_model else None
        own_a = OwnArrays(
            own.vx_body_mps, own.vy_body_mps, own.yaw_rad, own.height_m, own.north_m, own.east_m,
            rate,
        )  # fmt: skip
        return self._step(t_s, own_a, receptions)

    def _step(
        self, t_s: float, own_a: OwnArrays, receptions: Sequence[Reception]
    ) -> tuple[VelocityCommand, BrainDiagnostics]:
        """`step` from the own state as the kernels take it (checked finite by the caller):
        free the silent senders' slots, give new senders free ones, let the backend step,
        forget senders whose first message was dropped, build the diagnostics."""
        freed = self._free_silent(t_s)
        rec, n_ignored, n_no_slot = self._assign(receptions)
        self.state, out = self.backend.step_single(self.state, t_s, own_a, rec)
        slot_of = self._slot_of
        by_slot = {s: i for i, s in slot_of.items()}
        created = tuple(by_slot[s] for s, new in enumerate(out.created) if new)
        active = self.state.active.tolist()
        for sid in [i for i, s in slot_of.items() if not active[s]]:
            del slot_of[sid]  # a sender whose first message was dropped holds no slot
        return self._diagnostics(t_s, out, created, freed, n_ignored, n_no_slot)

    def _free_silent(self, t_s: float) -> tuple[int, ...]:
        """Drop the senders whose slots the step will expire (the same comparison as
        `brain_state.expire`); their ids."""
        slot_of = self._slot_of
        if not slot_of:
            return ()
        timeout = self._params.silence_timeout_s
        last = self.state.last_rx_s.tolist()
        active = self.state.active.tolist()
        silent = [s for s, on in enumerate(active) if on and t_s - last[s] > timeout]
        if not silent:
            return ()
        by_slot = {s: i for i, s in slot_of.items()}
        freed = tuple(by_slot[s] for s in silent if s in by_slot)
        for sid in freed:
            del slot_of[sid]
        return freed

    def _assign(self, receptions: Sequence[Reception]) -> tuple[list[ReceptionRow], int, int]:
        """The receptions as the backend's rows in time order, each in its sender's slot (a
        free one for a new sender); own echoes and non-finite ones are ignored, and those of
        new senders when every slot is taken are dropped: (rows, ignored, no slot)."""
        slot_of = self._slot_of
        n_slots = self._params.n_slots
        rec: list[ReceptionRow] = []
        n_ignored = n_no_slot = 0
        nan = math.nan
        for r in sorted(receptions, key=_rx_time) if len(receptions) > 1 else receptions:
            m = r.message
            sid = m.sender_id
            if sid == self.own_id or not _finite_reception(r):
                n_ignored += 1
                continue
            slot = slot_of.get(sid)
            if slot is None:
                used = set(slot_of.values())
                slot = next((s for s in range(n_slots) if s not in used), None)
                if slot is None:
                    n_no_slot += 1
                    continue
                slot_of[sid] = slot
            rssi, rng = r.rssi_dbm, r.range_m
            rec.append((
                slot, m.seq, m.vx_body_mps, m.vy_body_mps, m.yaw_rad, m.height_m, r.rx_time_s,
                nan if rssi is None else rssi, nan if rng is None else rng,
            ))  # fmt: skip
        return rec, n_ignored, n_no_slot

    def _diagnostics(
        self,
        t_s: float,
        out: SingleOut,
        created: tuple[int, ...],
        freed: tuple[int, ...],
        n_ignored: int,
        n_no_slot: int,
    ) -> tuple[VelocityCommand, BrainDiagnostics]:
        """The command and the step's diagnostics, one plain-number row per neighbour."""
        x_all, P_all = self.state.x.copy(), self.state.P.copy()  # the diagnostics' own copy
        slots = out.slots
        neighbours = tuple([
            _neighbour(
                sid, s, x_all[s], P_all[s], (row[L.SL_REL_X], row[L.SL_REL_Y]),
                (row[L.SL_VEL_X], row[L.SL_VEL_Y]), row[L.SL_RANGE], row[L.SL_BEARING],
                row[L.SL_ALPHA], row[L.SL_LAST_RX],
            )
            for sid, s in sorted(self._slot_of.items(), key=_by_slot)
            for row in (slots[s],)
        ])  # fmt: skip
        rule = _RULES[out.rule]
        diag = _brain_diagnostics(
            float(t_s), rule, out.n_rejected, out.wall_distance_m, out.velocity_in_cones,
            neighbours, created, freed, out.n_accepted, n_ignored + out.n_ignored, n_no_slot,
            out.n_gated, out.n_reset,
        )  # fmt: skip
        return VelocityCommand(out.command_x_mps, out.command_y_mps, rule), diag


_by_slot = operator.itemgetter(1)  #: sort (sender id, slot) pairs by slot
_RULES = tuple(Rule(i) for i in range(len(Rule)))


def _slot_constructor(cls: type) -> Callable[..., object]:
    """A positional constructor of a frozen slots dataclass that sets its slots directly.

    The dataclass's own `__init__` sets every field through `object.__setattr__` (it must
    get past the frozen `__setattr__`); setting the slot descriptors is the same object at
    a fraction of the cost, which counts for the diagnostics built at every step (one per
    neighbour). Every field is given (no defaults, no `__post_init__`: these have none)."""
    setters = tuple(cls.__dict__[f.name].__set__ for f in dataclasses.fields(cls))
    new = object.__new__

    def make(*values: object) -> object:
        obj = new(cls)
        for setter, value in zip(setters, values, strict=True):
            setter(obj, value)
        return obj

    return make


_neighbour = _slot_constructor(NeighbourDiagnostics)
_brain_diagnostics = _slot_constructor(BrainDiagnostics)


def _rx_time(r: Reception) -> float:
    return r.rx_time_s


_OWN_FIELDS = (
    "vx_body_mps", "vy_body_mps", "yaw_rad", "height_m", "north_m", "east_m", "yaw_rate_radps",
)  # fmt: skip


def _finite_reception(r: Reception) -> bool:
    m = r.message
    total = m.vx_body_mps + m.vy_body_mps + m.yaw_rad + m.height_m + r.rx_time_s
    if r.rssi_dbm is not None:
        total += r.rssi_dbm
    if r.range_m is not None:
        total += r.range_m
    if math.isfinite(total):  # the usual case: a finite sum has only finite terms
        return True
    values = [m.vx_body_mps, m.vy_body_mps, m.yaw_rad, m.height_m, r.rx_time_s]
    values += [v for v in (r.rssi_dbm, r.range_m) if v is not None]
    return all(math.isfinite(v) for v in values)
