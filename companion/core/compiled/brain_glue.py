"""The Brain's compiled path: `brain.ingest` and `brain.decide_step` ("paper" and "combined"
policies) on the kernels of `brain_kernels`, with the same inputs and outputs as the numpy
reference in `brain`; and `SingleStep`, a single `Brain`'s whole step in one kernel call into
arrays allocated once (the daemon's form: no per-step reshapes or conversions of the state)."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.core.compiled import brain_kernels as bk

#: the task policies the decision kernel implements (ORCA stays on numpy)
POLICIES = ("paper", "combined")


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
    #: all of the above but the edges in one array, and the edges (2, E, 2), for `step_one`
    packed: NDArray[np.float64]
    edges: NDArray[np.float64]
    sizes: tuple[int, int, int]  #: turns, escape speeds, headings in `packed`


_CONSTS: dict[int, tuple[object, _Consts]] = {}


_SUPPORTED: dict[int, tuple[object, bool]] = {}


def supported(params) -> bool:
    """Do the kernels implement these models (the filters: ingest)? Exact types: a subclass
    may change the maths. The decision kernels serve `POLICIES` only (`fused_supported`).

    Asked at every step: the answer is kept per (frozen) BrainParams object."""
    hit = _SUPPORTED.get(id(params))
    if hit is not None and hit[0] is params:
        return hit[1]
    from companion.core.models import OwnStateModel, ProcessModel, RssiModel, UwbRangeModel

    m = params.models
    answer = (
        type(m.own) is OwnStateModel
        and type(m.rssi) is RssiModel
        and type(m.uwb) is UwbRangeModel
        and type(m.process) is ProcessModel
    )
    if len(_SUPPORTED) > 64:
        _SUPPORTED.clear()
    _SUPPORTED[id(params)] = (params, answer)
    return answer


def fused_supported(params) -> bool:
    """Can `SingleStep` run a whole Brain step with these params (models and policy)?"""
    return params.task.policy in POLICIES and supported(params)


def _consts(params) -> _Consts:
    """The kernels' constant arrays for one (frozen) BrainParams, built once."""
    hit = _CONSTS.get(id(params))
    if hit is not None and hit[0] is params:
        return hit[1]
    m, cp, task = params.models, params.cones, params.task
    K = params.hypotheses
    ingest_pars = np.array(
        [
            params.silence_timeout_s,
            math.nan if params.init_distance_m is None else params.init_distance_m,
            params.init_position_sd_m**2,
            task.arena.side_m * math.sqrt(2.0),
            math.inf if params.gate_chi2 is None else params.gate_chi2,
            params.hypothesis_memory_s,
            m.rssi.pn_dbm,
            m.rssi.gamma,
            float(m.rssi.noise_var[0]),
            float(m.uwb.noise_var[0]),
        ]
    )
    decide_pars = np.array(
        [
            params.silence_timeout_s,
            cp.radius_m,
            params.epsilon_alpha_m,
            cp.kappa_alpha,
            1.0 if task.avoidance else 0.0,
            task.v_nominal_mps,
            task.d_safe_m,
            params.max_command_speed_mps,
            cp.max_escape_speed_mps,
        ]
    )
    angles = math.radians(cp.step_deg) * np.arange(cp.n_headings)
    verts, inward = task.arena._edges
    parts = (
        ingest_pars,
        np.array(m.own.noise_var, dtype=float),
        np.array(m.process.noise_var, dtype=float),
        np.array(task.arena.centre_ne_m, dtype=float),
        2.0 * np.pi * np.arange(K) / K if K > 1 else np.zeros(1),
        decide_pars,
        np.ascontiguousarray(verts, dtype=float),
        np.ascontiguousarray(inward, dtype=float),
        np.array(cp.escape_speeds_mps, dtype=float),
        np.cos(angles),
        np.sin(angles),
    )
    order = (0, 5, 1, 2, 3, 4, 8, 9, 10)  # step_one's layout of `packed`
    consts = _Consts(
        *parts,
        np.concatenate([parts[i] for i in order]),
        np.ascontiguousarray(np.stack([parts[6], parts[7]])),
        (parts[4].size, parts[8].size, parts[9].size),
    )
    if len(_CONSTS) > 64:
        _CONSTS.clear()
    _CONSTS[id(params)] = (params, consts)
    return consts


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


_NO_H = np.empty((0, 1, 10))
_NO_HP = np.empty((0, 1, 10, 10))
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


def ingest(params, state, own, rx, inplace: bool = False):
    """`brain.ingest` on the kernels (see there): the new state and the per-slot info.

    `inplace=True` (a single `Brain`, which owns its state arrays) lets the kernel update the
    state's arrays where they stand instead of copies: the same numbers (the kernel only writes
    the rows it accepts), without copying every filter (at K = 8 and 10 slots, 64 kB) per call.
    """
    c = _consts(params)
    shape = state.active.shape
    batch = shape[:-1]
    n = state.active.size
    K = params.hypotheses
    x = _owned(state.x, (n, 10), np.float64, inplace)
    P = _owned(state.P, (n, 10, 10), np.float64, inplace)
    active = _owned(state.active, (n,), np.bool_, inplace)
    last_rx = _owned(state.last_rx_s, (n,), np.float64, inplace)
    last_seq = _owned(state.last_seq, (n,), np.int64, inplace)
    direction = np.ascontiguousarray(state.direction_ne, dtype=float).reshape(-1, 2)
    if K > 1:
        hx = _owned(state.hx, (n, K, 10), np.float64, inplace)
        hP = _owned(state.hP, (n, K, 10, 10), np.float64, inplace)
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


def decide_step(params, state, t_s, own, cone_margin_m=None):
    """`brain.decide_step` for the "paper" and "combined" policies on the kernels (see there).

    `cone_margin_m` `(..., S)` (None: zeros, the paper's cones) is added to the combined radius
    2r of each neighbour's cone in eq. 12, widening it (e.g. by the estimate's uncertainty)."""
    c = _consts(params)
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
    margin = _zeros(n) if cone_margin_m is None else _flat(cone_margin_m, shape)
    o = _own(own, batch)
    bk.decide(
        c.decide_pars, c.verts, c.inward, c.centre, c.sched, c.turn_c, c.turn_s, float(t_s),
        params.task.policy == "combined",
        np.ascontiguousarray(state.x).reshape(n, 10), state.active.reshape(n),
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


_ZEROS: dict[int, NDArray] = {}


def _zeros(n: int) -> NDArray:
    """A read-only array of n zeros (shared: the kernels only read it)."""
    z = _ZEROS.get(n)
    if z is None:
        if len(_ZEROS) > 64:
            _ZEROS.clear()
        z = _ZEROS[n] = np.zeros(n)
        z.flags.writeable = False
    return z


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
        self.inp = np.zeros(8)
        self.out_slot = np.empty((n_slots, 8))
        self.out_f = np.empty(3)
        self.out_i = np.empty(7, dtype=np.int64)
        self.out_b = np.empty((2, n_slots), dtype=bool)
        self.opts = np.empty(7, dtype=np.int64)
        self.margin = np.zeros(n_slots)

    def run(self, params, state, t_s: float, own, rec: NDArray):
        """Step `state` (updated in place) by the receptions `rec` (R, 9) (see
        `brain_kernels.step_one`); returns (per-slot rows, [cmd x, y, wall distance],
        [rule, rejected, in cones, accepted, ignored, gated, reset], created)."""
        c = _consts(params)
        K = params.hypotheses
        inp = self.inp
        inp[0], inp[1], inp[2], inp[3], inp[4], inp[5] = own[:6]
        turning = _turning(params, own)
        inp[6] = own.yaw_rate_radps if turning else 0.0
        inp[7] = t_s
        opts = self.opts
        opts[0], opts[1] = K, params.init_guess == "one_metre"
        opts[2], opts[3] = turning, params.task.policy == "combined"
        opts[4], opts[5], opts[6] = c.sizes
        if K > 1:
            hx, hP, hll = state.hx, state.hP, state.hll
        else:
            hx, hP, hll = _NO_H, _NO_HP, _NO_HLL
        bk.step_one(
            c.packed, c.edges, opts, state.x, state.P, state.active, state.last_rx_s,
            state.last_seq, state.direction_ne.reshape(1, 2), hx, hP, hll,
            inp, rec, self.margin, self.out_slot, self.out_f, self.out_i, self.out_b,
        )  # fmt: skip
        return (
            self.out_slot.tolist(),
            self.out_f.tolist(),
            self.out_i.tolist(),
            self.out_b[0].tolist(),
        )


_STATE_DTYPES = (np.float64, np.float64, np.bool_, np.float64, np.int64, np.float64)


def owned_state(state, n_slots: int, K: int):
    """`state` itself when its arrays can be updated in place by `SingleStep` (C-contiguous,
    writeable, the kernel's dtypes and shapes), else a state of such copies."""
    ok = state.x.shape == (n_slots, 10) and state.direction_ne.shape == (2,)
    arrays = list(state[:6]) + ([state.hx, state.hP, state.hll] if K > 1 else [])
    dtypes = _STATE_DTYPES + ((np.float64,) * 3 if K > 1 else ())
    for a, dt in zip(arrays, dtypes, strict=True):
        if not (
            type(a) is np.ndarray and a.dtype == dt and a.flags.c_contiguous and a.flags.writeable
        ):
            ok = False
    if ok and K > 1:
        ok = state.hx.shape == (n_slots, K, 10)
    if ok:
        return state
    fix = [np.array(a, dtype=dt) for a, dt in zip(arrays, dtypes, strict=True)]
    return type(state)(*fix) if K > 1 else type(state)(*fix, None, None, None)
