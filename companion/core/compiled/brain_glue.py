"""The compiled backend (`NumbaBackend`): the Brain's ingest and decision ("paper" and
"combined" policies) on the kernels of `brain_kernels`, with the same inputs and outputs as the
numpy reference (`companion.core.reference`), and a single Brain's whole step in one kernel
call into arrays allocated once (the daemon's form: no per-step reshapes or conversions).

`support(params)` is the one answer to "what do the kernels implement for these parameters?";
`brain.select_backend` asks it once per Brain and builds the backend from it.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.core.backend import Backend, ReceptionRow, SingleOut, step_by_rounds
from companion.core.brain_state import BrainState, OwnArrays, ReceptionArrays
from companion.core.compiled import brain_kernels as bk
from companion.core.compiled import layout as L
from companion.core.estimates import before_kernel_decision
from companion.core.task import weave_on

if TYPE_CHECKING:
    from companion.core.brain import BrainParams

#: the task policies the decision kernel implements (ORCA stays on numpy)
POLICIES = ("paper", "combined")


class Support(NamedTuple):
    """What the kernels implement for one BrainParams."""

    ingest: bool  #: the filters' models (exact types: a subclass may change the maths)
    decide: bool  #: the policy (paper, combined), without the cones of plausible hypotheses
    fused: bool  #: the whole single-Brain step in one call: both, without margins or weave


def support(params: BrainParams) -> Support:
    """What the kernels implement for `params` (the margins and the start weave are computed
    on numpy before the decision kernel, which the fused step does not do)."""
    from companion.core.models import OwnStateModel, ProcessModel, RssiModel, UwbRangeModel

    m = params.models
    ingest = (
        type(m.own) is OwnStateModel
        and type(m.rssi) is RssiModel
        and type(m.uwb) is UwbRangeModel
        and type(m.process) is ProcessModel
    )
    decide = params.task.policy in POLICIES and params.cones.plausible_nats == 0
    plain = params.cones.uncertainty_sigmas == 0 and not weave_on(params.task)
    return Support(ingest, decide, ingest and decide and plain)


class _Consts(NamedTuple):
    ingest_pars: NDArray[np.float64]
    own_var: NDArray[np.float64]
    q: NDArray[np.float64]
    centre: NDArray[np.float64]
    turns: NDArray[np.float64]
    decide_pars: NDArray[np.float64]
    verts: NDArray[np.float64]
    inward: NDArray[np.float64]
    sched: NDArray[np.float64]
    turn_c: NDArray[np.float64]
    turn_s: NDArray[np.float64]
    #: `step_one`'s packed constants (`layout.CF_*`) and the edges (2, E, 2)
    packed: NDArray[np.float64]
    edges: NDArray[np.float64]
    sizes: tuple[int, int, int]  #: turns, escape speeds, headings in `packed`


def _consts(params: BrainParams) -> _Consts:
    """The kernels' constant arrays for one (frozen) BrainParams, every index by its name."""
    m, cp, task = params.models, params.cones, params.task
    K = params.hypotheses
    ingest_pars = np.empty(L.N_INGEST)
    ingest_pars[L.IN_TIMEOUT] = params.silence_timeout_s
    ingest_pars[L.IN_INIT_DISTANCE] = (
        math.nan if params.init_distance_m is None else params.init_distance_m
    )
    ingest_pars[L.IN_POSITION_VAR] = params.init_position_sd_m**2
    ingest_pars[L.IN_DIAGONAL] = task.arena.side_m * math.sqrt(2.0)
    ingest_pars[L.IN_GATE] = math.inf if params.gate_chi2 is None else params.gate_chi2
    ingest_pars[L.IN_MEMORY] = params.hypothesis_memory_s
    ingest_pars[L.IN_RSSI_PN] = m.rssi.pn_dbm
    ingest_pars[L.IN_RSSI_GAMMA] = m.rssi.gamma
    ingest_pars[L.IN_RSSI_VAR] = float(m.rssi.noise_var[0])
    ingest_pars[L.IN_UWB_VAR] = float(m.uwb.noise_var[0])
    decide_pars = np.empty(L.N_DECIDE)
    decide_pars[L.DE_TIMEOUT] = params.silence_timeout_s
    decide_pars[L.DE_RADIUS] = cp.radius_m
    decide_pars[L.DE_EPSILON] = params.epsilon_alpha_m
    decide_pars[L.DE_KAPPA] = cp.kappa_alpha
    decide_pars[L.DE_AVOIDANCE] = 1.0 if task.avoidance else 0.0
    decide_pars[L.DE_V_NOMINAL] = task.v_nominal_mps
    decide_pars[L.DE_D_SAFE] = task.d_safe_m
    decide_pars[L.DE_MAX_COMMAND] = params.max_command_speed_mps
    decide_pars[L.DE_MAX_ESCAPE] = cp.max_escape_speed_mps
    angles = math.radians(cp.step_deg) * np.arange(cp.n_headings)
    verts, inward = task.arena._edges
    own_var = np.array(m.own.noise_var, dtype=float)
    q = np.array(m.process.noise_var, dtype=float)
    centre = np.array(task.arena.centre_ne_m, dtype=float)
    turns = 2.0 * np.pi * np.arange(K) / K if K > 1 else np.zeros(1)
    sched = np.array(cp.escape_speeds_mps, dtype=float)
    turn_c, turn_s = np.cos(angles), np.sin(angles)
    fixed = np.empty(L.CF_TAIL)
    fixed[L.CF_INGEST : L.CF_INGEST + L.N_INGEST] = ingest_pars
    fixed[L.CF_DECIDE : L.CF_DECIDE + L.N_DECIDE] = decide_pars
    fixed[L.CF_OWN_VAR : L.CF_OWN_VAR + L.N_OWN_MEAS] = own_var
    fixed[L.CF_Q : L.CF_Q + L.N_STATE] = q
    fixed[L.CF_CENTRE : L.CF_CENTRE + 2] = centre
    verts = np.ascontiguousarray(verts, dtype=float)
    inward = np.ascontiguousarray(inward, dtype=float)
    return _Consts(
        ingest_pars, own_var, q, centre, turns, decide_pars, verts, inward, sched, turn_c,
        turn_s, np.concatenate([fixed, turns, sched, turn_c, turn_s]),
        np.ascontiguousarray(np.stack([verts, inward])), (turns.size, sched.size, turn_c.size),
    )  # fmt: skip


def _flat(a, shape: tuple[int, ...], dtype=np.float64) -> NDArray:
    """`a` as a contiguous flat array of `shape` (broadcast when needed)."""
    if type(a) is np.ndarray and a.shape == shape and a.dtype == dtype and a.flags.c_contiguous:
        return a.reshape(-1)
    a = np.asarray(a, dtype=dtype)
    if a.shape != shape:
        a = np.broadcast_to(a, shape)
    return np.ascontiguousarray(a).reshape(-1)


def _own(own, batch: tuple[int, ...]) -> list[NDArray]:
    """The six own-state fields the kernels use as flat float arrays (one conversion for a single
    drone's floats)."""
    own = tuple(own)[:6]
    if not batch and all(isinstance(v, float) for v in own):
        flat = np.array(own, dtype=float)
        return [flat[i : i + 1] for i in range(len(own))]
    return [_flat(a, batch) for a in own]


def _turning(params, own) -> bool:
    """Do the filters predict with the own yaw rate (`yaw_rate_model` and a rate given)?"""
    return bool(params.yaw_rate_model) and own.yaw_rate_radps is not None


def _rate(params, own, batch: tuple[int, ...]) -> NDArray:
    """The own yaw rate per drone for the turning prediction (empty when not used)."""
    return _flat(own.yaw_rate_radps, batch) if _turning(params, own) else _NO_RATE


_NO_RATE = np.empty(0)


_NO_H = np.empty((0, 1, L.N_STATE))
_NO_HP = np.empty((0, 1, L.N_STATE, L.N_STATE))
_NO_HLL = np.empty((0, 1))


def _owned(a, shape: tuple[int, ...], dtype, inplace: bool) -> NDArray:
    """A state array as the kernel's flat `shape`: itself (a view) when the caller lets the
    kernel update it in place and it can be, else a copy."""
    if (
        inplace
        and type(a) is np.ndarray
        and a.dtype == dtype
        and a.flags.c_contiguous
        and a.flags.writeable
    ):
        return a.reshape(shape)
    return np.array(a, dtype=dtype).reshape(shape)


def _ingest(c: _Consts, params, state, own, rx, inplace: bool = False):
    """`reference.ingest` on the kernels (see there): the new state and the per-slot info.

    `inplace=True` (a single `Brain`, which owns its state arrays) lets the kernel update the
    state's arrays where they stand instead of copies: the same numbers (the kernel only writes
    the rows it accepts), without copying every filter per call.
    """
    shape = state.active.shape
    batch = shape[:-1]
    n = state.active.size
    K = params.hypotheses
    x = _owned(state.x, (n, L.N_STATE), np.float64, inplace)
    P = _owned(state.P, (n, L.N_STATE, L.N_STATE), np.float64, inplace)
    active = _owned(state.active, (n,), np.bool_, inplace)
    last_rx = _owned(state.last_rx_s, (n,), np.float64, inplace)
    last_seq = _owned(state.last_seq, (n,), np.int64, inplace)
    direction = np.ascontiguousarray(state.direction_ne, dtype=float).reshape(-1, 2)
    if K > 1:
        hx = _owned(state.hx, (n, K, L.N_STATE), np.float64, inplace)
        hP = _owned(state.hP, (n, K, L.N_STATE, L.N_STATE), np.float64, inplace)
        hll = _owned(state.hll, (n, K), np.float64, inplace)
    else:
        hx, hP, hll = _NO_H, _NO_HP, _NO_HLL
    flags = np.empty((4, n), dtype=bool)  # one allocation, four contiguous rows
    accepted, ignored, created, reset = flags
    n_gated = np.empty(n, dtype=np.int64)
    bk.ingest(
        c.ingest_pars, c.own_var, c.q, c.centre, K, params.init_guess == "one_metre", c.turns,
        _turning(params, own), x, P, active, last_rx, last_seq, direction, hx, hP, hll,
        *_own(own, batch), _rate(params, own, batch),
        _flat(rx.received, shape, bool), _flat(rx.seq, shape, np.int64),
        *(_flat(a, shape) for a in rx[2:]),
        accepted, ignored, created, n_gated, reset,
    )  # fmt: skip
    info = {
        "accepted": accepted.reshape(shape),
        "ignored": ignored.reshape(shape),
        "created": created.reshape(shape),
        "n_gated": n_gated.reshape(shape),
        "reset": reset.reshape(shape),
    }
    if inplace and not accepted.any():
        return state, info  # (without `inplace` the copies are returned: the caller owns them)
    new = state._replace(
        x=x.reshape(state.x.shape),
        P=P.reshape(state.P.shape),
        active=active.reshape(shape),
        last_rx_s=last_rx.reshape(shape),
        last_seq=last_seq.reshape(shape),
    )
    if K > 1:
        new = new._replace(
            hx=hx.reshape(state.hx.shape),
            hP=hP.reshape(state.hP.shape),
            hll=hll.reshape(state.hll.shape),
        )
    return new, info


def _decide(c: _Consts, params, state, t_s, own, cone_margin_m, zeros):
    """`reference.decide_step` for the "paper" and "combined" policies on the kernels (see
    there), the margins and the weave's turn given (`estimates.before_kernel_decision`).

    `cone_margin_m` `(..., S)` (None: zeros, the paper's cones) is added to the combined radius
    2r of each neighbour's cone in eq. 12, widening it (e.g. by the estimate's uncertainty)."""
    shape = state.active.shape
    batch = shape[:-1]
    n = state.active.size
    d = max(1, math.prod(batch))
    cmd = np.empty((d, 2))
    rule = np.empty(d, dtype=np.int8)
    new_dir = np.empty((d, 2))
    n_rej = np.empty(d, dtype=np.int64)
    wall_d = np.empty(d)
    in_cones = np.empty(d, dtype=bool)
    rel_pos = np.empty((n, 2))
    rng = np.empty(n)
    axis = np.empty(n)
    alpha = np.empty(n)
    direction = np.asarray(state.direction_ne, dtype=float)
    if direction.shape != (*batch, 2):
        direction = np.broadcast_to(direction, (*batch, 2))
    margin = zeros(n) if cone_margin_m is None else _flat(cone_margin_m, shape)
    o = _own(own, batch)
    bk.decide(
        c.decide_pars, c.verts, c.inward, c.centre, c.sched, c.turn_c, c.turn_s, float(t_s),
        params.task.policy == "combined",
        np.ascontiguousarray(state.x).reshape(n, L.N_STATE), state.active.reshape(n),
        np.ascontiguousarray(state.last_rx_s).reshape(n),
        np.ascontiguousarray(direction).reshape(d, 2), margin,
        *(o[i] for i in (0, 1, 2, 4, 5)),
        cmd, rule, new_dir, n_rej, wall_d, in_cones, rel_pos, rng, axis, alpha,
    )  # fmt: skip
    x = state.x
    info = {
        "rel_pos_body_m": rel_pos.reshape(*shape, 2),
        "rel_vel_body_mps": x[..., 4:6],
        "range_m": rng.reshape(shape),
        "bearing_rad": axis.reshape(shape),
        "cone_alpha_rad": alpha.reshape(shape),
        "n_rejected": n_rej.reshape(batch),
        "wall_distance_m": wall_d.reshape(batch),
        "velocity_in_cones": in_cones.reshape(batch),
    }
    new = state._replace(direction_ne=new_dir.reshape(*batch, 2))
    return new, cmd.reshape(*batch, 2), rule.reshape(batch), info


class SingleStep:
    """A single Brain's whole step (expire, ingest, decide) in one kernel call.

    Holds the step's input and output arrays (allocated once, reused every step) and takes
    the Brain's own state arrays, which the kernel updates in place (`owned_state` makes sure
    they are the Brain's own contiguous arrays). `run` returns the outputs as plain Python
    lists, one conversion each, for the diagnostics.
    """

    __slots__ = ("n_slots", "inp", "out_slot", "out_f", "out_i", "out_b", "opts", "margin")

    def __init__(self, n_slots: int) -> None:
        self.n_slots = n_slots
        self.inp = np.zeros(L.N_OWN)
        self.out_slot = np.empty((n_slots, L.N_SLOT_OUT))
        self.out_f = np.empty(L.N_OUT_F)
        self.out_i = np.empty(L.N_OUT_I, dtype=np.int64)
        self.out_b = np.empty((2, n_slots), dtype=bool)
        self.opts = np.empty(L.N_OPTS, dtype=np.int64)
        self.margin = np.zeros(n_slots)

    def run(self, c: _Consts, params, state, t_s: float, own, rec: NDArray) -> SingleOut:
        """Step `state` (updated in place) by the receptions `rec` (R, `layout.N_RX`) (see
        `brain_kernels.step_one`); the outputs as plain Python numbers."""
        K = params.hypotheses
        inp = self.inp
        inp[L.OWN_VX], inp[L.OWN_VY], inp[L.OWN_YAW] = own[0], own[1], own[2]
        inp[L.OWN_HEIGHT], inp[L.OWN_NORTH], inp[L.OWN_EAST] = own[3], own[4], own[5]
        turning = _turning(params, own)
        inp[L.OWN_YAW_RATE] = own.yaw_rate_radps if turning else 0.0
        inp[L.OWN_T] = t_s
        opts = self.opts
        opts[L.OP_K], opts[L.OP_ONE_METRE] = K, params.init_guess == "one_metre"
        opts[L.OP_TURNING], opts[L.OP_COMBINED] = turning, params.task.policy == "combined"
        opts[L.OP_N_TURNS], opts[L.OP_N_SPEEDS], opts[L.OP_N_HEADINGS] = c.sizes
        if K > 1:
            hx, hP, hll = state.hx, state.hP, state.hll
        else:
            hx, hP, hll = _NO_H, _NO_HP, _NO_HLL
        bk.step_one(
            c.packed, c.edges, opts, state.x, state.P, state.active, state.last_rx_s,
            state.last_seq, state.direction_ne.reshape(1, 2), hx, hP, hll,
            inp, rec, self.margin, self.out_slot, self.out_f, self.out_i, self.out_b,
        )  # fmt: skip
        f, i = self.out_f.tolist(), self.out_i.tolist()
        return SingleOut(
            f[L.OF_CMD_X], f[L.OF_CMD_Y], i[L.OI_RULE], i[L.OI_REJECTED], f[L.OF_WALL_DISTANCE],
            bool(i[L.OI_IN_CONES]), i[L.OI_ACCEPTED], i[L.OI_IGNORED],
            i[L.OI_GATED], i[L.OI_RESET], self.out_b[L.OB_CREATED].tolist(),
            self.out_slot.tolist(),
        )  # fmt: skip


_STATE_DTYPES = (np.float64, np.float64, np.bool_, np.float64, np.int64, np.float64)


def owned_state(state, n_slots: int, K: int):
    """`state` itself when its arrays can be updated in place by `SingleStep` (C-contiguous,
    writeable, the kernel's dtypes and shapes), else a state of such copies."""
    ok = state.x.shape == (n_slots, L.N_STATE) and state.direction_ne.shape == (2,)
    arrays = list(state[:6]) + ([state.hx, state.hP, state.hll] if K > 1 else [])
    dtypes = _STATE_DTYPES + ((np.float64,) * 3 if K > 1 else ())
    for a, dt in zip(arrays, dtypes, strict=True):
        if not (
            type(a) is np.ndarray and a.dtype == dt and a.flags.c_contiguous and a.flags.writeable
        ):
            ok = False
    if ok and K > 1:
        ok = state.hx.shape == (n_slots, K, L.N_STATE)
    if ok:
        return state
    fix = [np.array(a, dtype=dt) for a, dt in zip(arrays, dtypes, strict=True)]
    return type(state)(*fix) if K > 1 else type(state)(*fix, None, None, None)


_NO_REC = np.empty((0, L.N_RX))


class NumbaBackend:
    """The compiled backend for one BrainParams (see `backend.Backend`): the kernels where
    `support` says they implement the parameters, the numpy `reference` backend elsewhere;
    which is which is settled here, once."""

    name = "numba"

    def __init__(self, params: BrainParams, supported: Support, reference: Backend) -> None:
        self.params = params
        self.support = supported
        self._c = _consts(params)
        self._zeros_of: dict[int, NDArray] = {}
        self.updates_in_place = supported.ingest
        if not supported.ingest:
            self.ingest = reference.ingest  # type: ignore[method-assign]
        if not supported.decide:
            self.decide = reference.decide  # type: ignore[method-assign]
        if supported.fused:
            self._single = SingleStep(params.n_slots)
            self.step_single = self._step_fused  # type: ignore[method-assign]

    def ingest(
        self, state: BrainState, own: OwnArrays, rx: ReceptionArrays, inplace: bool = False
    ) -> tuple[BrainState, dict[str, NDArray]]:
        """`inplace=True` (a caller that owns the state's arrays) lets the kernel update them
        where they stand instead of copies: the same numbers, without copying every filter."""
        return _ingest(self._c, self.params, state, own, rx, inplace)

    def decide(
        self, state: BrainState, t_s: float, own: OwnArrays
    ) -> tuple[BrainState, NDArray[np.float64], NDArray[np.int8], dict[str, NDArray]]:
        state, margin = before_kernel_decision(self.params, state, t_s, own)
        return self.kernel_decide(state, t_s, own, margin)

    def kernel_decide(
        self,
        state: BrainState,
        t_s: float,
        own: OwnArrays,
        cone_margin_m: NDArray[np.float64] | None = None,
    ) -> tuple[BrainState, NDArray[np.float64], NDArray[np.int8], dict[str, NDArray]]:
        """The decision kernel alone: `cone_margin_m` `(..., S)` (None: zeros, the paper's
        cones) is added to the combined radius 2r of each neighbour's cone in eq. 12."""
        return _decide(self._c, self.params, state, t_s, own, cone_margin_m, self._zeros)

    def step_single(
        self, state: BrainState, t_s: float, own: OwnArrays, rec: list[ReceptionRow]
    ) -> tuple[BrainState, SingleOut]:
        return step_by_rounds(self, self.params, state, t_s, own, rec)

    def _step_fused(
        self, state: BrainState, t_s: float, own: OwnArrays, rec: list[ReceptionRow]
    ) -> tuple[BrainState, SingleOut]:
        """`step_single` in one kernel call, the state's own arrays updated in place."""
        p = self.params
        state = owned_state(state, p.n_slots, p.hypotheses)
        rec_a = np.array(rec, dtype=float) if rec else _NO_REC
        return state, self._single.run(self._c, p, state, t_s, own, rec_a)

    def _zeros(self, n: int) -> NDArray:
        """A read-only array of n zeros (shared: the kernels only read it)."""
        z = self._zeros_of.get(n)
        if z is None:
            z = self._zeros_of[n] = np.zeros(n)
            z.flags.writeable = False
        return z
