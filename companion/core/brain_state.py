"""The Brain's memory and the arrays it is stepped with, shared by the Brain, its backends and
the batch simulator: own state and receptions per drone and slot, the state of every filter,
and the two operations on them that no backend does differently (sequence order, expiry)."""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, NamedTuple

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.state import N_STATE

if TYPE_CHECKING:
    from companion.core.brain import BrainParams

SEQ_MODULUS = 2**32


class OwnArrays(NamedTuple):
    """Own state of every drone in the batch, each `(...)` (see the module docstring)."""

    vx_body_mps: ArrayLike
    vy_body_mps: ArrayLike
    yaw_rad: ArrayLike
    height_m: ArrayLike
    north_m: ArrayLike
    east_m: ArrayLike
    #: the autopilot's yaw rate (rad/s); used by the filter only with `yaw_rate_model`
    yaw_rate_radps: ArrayLike | None = None


class ReceptionArrays(NamedTuple):
    """At most one reception per drone and slot, each `(..., n_slots)`; `received` masks them."""

    received: ArrayLike  #: bool
    seq: ArrayLike  #: sender's sequence number (uint32 serial arithmetic)
    vx_body_mps: ArrayLike  #: the neighbour's own body-frame velocity, as it sent it
    vy_body_mps: ArrayLike
    yaw_rad: ArrayLike
    height_m: ArrayLike
    rx_time_s: ArrayLike
    rssi_dbm: ArrayLike  #: NaN when not measured
    range_m: ArrayLike  #: NaN when not measured

    @classmethod
    def empty(cls, batch_shape: tuple[int, ...], n_slots: int) -> ReceptionArrays:
        """Nothing received: all masks False, ranges NaN."""
        shape = (*batch_shape, n_slots)
        z = np.zeros(shape)
        nan = np.full(shape, np.nan)
        return cls(np.zeros(shape, bool), np.zeros(shape, np.int64), z, z, z, z, z, nan, nan)


class BrainState(NamedTuple):
    """The whole memory of a batch of Brains."""

    x: NDArray[np.float64]  #: (..., S, 10) filter states
    P: NDArray[np.float64]  #: (..., S, 10, 10)
    active: NDArray[np.bool_]  #: (..., S) slot holds a neighbour
    last_rx_s: NDArray[np.float64]  #: (..., S) receive time of the last accepted message
    last_seq: NDArray[np.int64]  #: (..., S)
    direction_ne: NDArray[np.float64]  #: (..., 2) remembered command direction (NaN: none yet)
    #: with `hypotheses` K > 1: every hypothesis' filter (..., S, K, 10) and (..., S, K, 10, 10),
    #: and its fading range log-likelihood (..., S, K); x and P above are the chosen one's
    hx: NDArray[np.float64] | None = None
    hP: NDArray[np.float64] | None = None
    hll: NDArray[np.float64] | None = None
    #: with the start manoeuvre (`TaskParams.start_weave_s`): each drone's first and previous
    #: decision times (..., 2); None otherwise
    clock_s: NDArray[np.float64] | None = None


def initial_state(batch_shape: tuple[int, ...], n_slots: int, hypotheses: int = 1) -> BrainState:
    """Empty slots and no command direction yet."""
    shape = (*batch_shape, n_slots)
    state = BrainState(
        x=np.zeros((*shape, N_STATE)),
        P=np.broadcast_to(np.eye(N_STATE), (*shape, N_STATE, N_STATE)).copy(),
        active=np.zeros(shape, bool),
        last_rx_s=np.full(shape, -np.inf),
        last_seq=np.zeros(shape, np.int64),
        direction_ne=np.full((*batch_shape, 2), np.nan),
    )
    if hypotheses > 1:
        k = (*shape, hypotheses)
        state = state._replace(
            hx=np.zeros((*k, N_STATE)),
            hP=np.broadcast_to(np.eye(N_STATE), (*k, N_STATE, N_STATE)).copy(),
            hll=np.zeros(k),
        )
    return state


def seq_newer(a: ArrayLike, b: ArrayLike) -> NDArray[np.bool_]:
    """`a` comes after `b` in uint32 serial-number arithmetic (RFC 1982)."""
    d = (np.asarray(a, dtype=np.int64) - np.asarray(b, dtype=np.int64)) % SEQ_MODULUS
    return (d > 0) & (d < SEQ_MODULUS // 2)


def expire(params: BrainParams, state: BrainState, t_s: float) -> tuple[BrainState, NDArray]:
    """Free the slots silent for longer than the timeout; returns the new state and the mask."""
    freed = state.active & ((t_s - state.last_rx_s) > params.silence_timeout_s)
    return state._replace(active=state.active & ~freed), freed


def reception_arrays(by_slot: dict[int, tuple], n_slots: int) -> ReceptionArrays:
    """One round of receptions (at most one per slot) as the kernels' arrays; each row is
    (slot, seq, vx, vy, yaw, height, rx time, RSSI, range) with NaN for a range not measured."""
    received = np.zeros(n_slots, dtype=bool)
    seq = np.zeros(n_slots, dtype=np.int64)
    nan = math.nan
    cols = [[0.0] * n_slots for _ in range(5)] + [[nan] * n_slots for _ in range(2)]
    for s, row in by_slot.items():
        received[s] = True
        seq[s] = row[1]
        for c in range(7):
            cols[c][s] = row[2 + c]
    f = np.array(cols, dtype=float)  # vx, vy, yaw, height, rx time, rssi, range: contiguous rows
    return ReceptionArrays(received, seq, *f)
