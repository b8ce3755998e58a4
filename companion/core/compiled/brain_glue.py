"""The Brain's compiled path: `brain.ingest` and `brain.decide_step` (paper policy) on the kernels
of `brain_kernels`, with the same inputs and outputs as the numpy reference in `brain`."""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numpy.typing import NDArray

from companion.core.compiled import brain_kernels as bk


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


_CONSTS: dict[int, tuple[object, _Consts]] = {}


_SUPPORTED: dict[int, tuple[object, bool]] = {}


def supported(params) -> bool:
    """Do the kernels implement these models? (Exact types: a subclass may change the maths.)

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
        and not params.yaw_rate_model  # the turning prediction runs on numpy only
    )
    if len(_SUPPORTED) > 64:
        _SUPPORTED.clear()
    _SUPPORTED[id(params)] = (params, answer)
    return answer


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
    consts = _Consts(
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
    drone's floats); the yaw rate serves only the numpy turning model."""
    own = tuple(own)[:6]
    if not batch and all(isinstance(v, float) for v in own):
        flat = np.array(own, dtype=float)
        return [flat[i : i + 1] for i in range(len(own))]
    return [_flat(a, batch) for a in own]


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
        x, P, active, last_rx, last_seq, direction, hx, hP, hll,
        *_own(own, batch),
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
    if not accepted.any():
        return state, info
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


def decide_step(params, state, t_s, own):
    """`brain.decide_step` for the paper policy on the kernels (see there)."""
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
    o = _own(own, batch)
    bk.decide_paper(
        c.decide_pars, c.verts, c.inward, c.centre, c.sched, c.turn_c, c.turn_s, float(t_s),
        np.ascontiguousarray(state.x).reshape(n, 10), state.active.reshape(n),
        np.ascontiguousarray(state.last_rx_s).reshape(n),
        np.ascontiguousarray(direction).reshape(d, 2),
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
