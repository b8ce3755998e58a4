"""Plausibility checks on what would reach the filters: own states, neighbour messages, radio.

A NaN, an infinity, a speed or height no multicopter has, a sample older than the last one, an
RSSI or a range no radio measures, is refused before the Brain sees it, and the reason is
returned for counting. The checks are pure numpy on any leading batch shape (one code per
element, 0 = plausible), with scalar helpers for the daemon (`own_state_problem`,
`message_problem`, `measurement_problem`) that run the same checks on Python floats: one
sample at a time, numpy's per-call overhead would dominate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.types import NeighbourMessage, OwnState

__all__ = [
    "REASONS",
    "SanityLimits",
    "measurement_codes",
    "measurement_problem",
    "message_codes",
    "message_problem",
    "own_state_codes",
    "own_state_problem",
]

#: what a code means: index 0 is plausible, the others name the first check that failed
REASONS = (
    "ok", "not_finite", "speed", "height", "yaw", "position", "time_backwards", "rssi", "range",
    "yaw_rate",
)  # fmt: skip
_NOT_FINITE, _SPEED, _HEIGHT, _YAW, _POSITION, _BACKWARDS, _RSSI, _RANGE, _YAW_RATE = range(1, 10)


@dataclass(frozen=True, slots=True)
class SanityLimits:
    """What a small multicopter can physically report; anything outside is refused.

    The defaults are wide on purpose (a refusal stops the drone from using its own state):
    30 m/s horizontally, heights from 10 m below the take-off point (a slope, baro drift) to
    500 m, a yaw within one turn (2 pi) of north either way, 100 km from the arena origin; an RSSI
    from -130 to +20 dBm and a range from 0 to 1 km; an own yaw rate up to 20 rad/s (about 1150
    deg/s, beyond a racing quad's flips; a camera drone's yaw controller stays under 3 rad/s).
    """

    max_speed_mps: float = 30.0
    min_height_m: float = -10.0
    max_height_m: float = 500.0
    max_abs_yaw_rad: float = 2.0 * math.pi
    max_abs_position_m: float = 100_000.0
    min_rssi_dbm: float = -130.0
    max_rssi_dbm: float = 20.0
    max_range_m: float = 1000.0
    max_abs_yaw_rate_radps: float = 20.0

    def __post_init__(self) -> None:
        values = (self.max_speed_mps, self.max_abs_yaw_rad, self.max_abs_position_m,
                  self.max_abs_yaw_rate_radps)  # fmt: skip
        ordered = self.max_height_m > self.min_height_m and self.max_rssi_dbm > self.min_rssi_dbm
        if not (all(v > 0 for v in (*values, self.max_range_m)) and ordered):
            raise ValueError(f"sanity limits must be positive and ordered: {self}")


def _first_failure(checks: list[tuple[int, NDArray[np.bool_]]], shape: tuple[int, ...]) -> NDArray:
    """Per element, the code of the first failed check (0 when all pass)."""
    codes = np.zeros(shape, dtype=np.int8)
    for code, failed in reversed(checks):  # the first check in the list wins
        codes = np.where(failed, np.int8(code), codes)
    return codes


def own_state_codes(
    vx_body_mps: ArrayLike,
    vy_body_mps: ArrayLike,
    yaw_rad: ArrayLike,
    height_m: ArrayLike,
    north_m: ArrayLike,
    east_m: ArrayLike,
    t_s: ArrayLike,
    last_t_s: ArrayLike = -np.inf,
    limits: SanityLimits = SanityLimits(),
    yaw_rate_radps: ArrayLike = 0.0,
) -> NDArray[np.int8]:
    """A code per own-state sample (index into REASONS; 0 = plausible); arrays broadcast.

    `last_t_s` is the time of the last accepted sample: a sample older than it went back in
    time (equal is a repeat, accepted). NaN or infinite fields, or a NaN `t_s`, are
    "not_finite"; -inf is allowed for `last_t_s` only (no sample yet).
    """
    vx, vy, yaw, h, n, e, t, rate = (
        np.asarray(a, dtype=float)
        for a in (vx_body_mps, vy_body_mps, yaw_rad, height_m, north_m, east_m, t_s,
                  yaw_rate_radps)
    )  # fmt: skip
    last = np.asarray(last_t_s, dtype=float)
    shape = np.broadcast_shapes(*(a.shape for a in (vx, vy, yaw, h, n, e, t, rate, last)))
    finite = np.ones(shape, dtype=bool)
    for a in (vx, vy, yaw, h, n, e, t, rate):
        finite &= np.isfinite(a)
    with np.errstate(invalid="ignore", over="ignore"):
        checks = _motion_checks(finite, vx, vy, yaw, h, limits) + [
            (_YAW_RATE, np.abs(rate) > limits.max_abs_yaw_rate_radps),
            (_POSITION, np.maximum(np.abs(n), np.abs(e)) > limits.max_abs_position_m),
            (_BACKWARDS, t < last),
        ]
    return _first_failure(checks, shape)


def message_codes(
    vx_body_mps: ArrayLike,
    vy_body_mps: ArrayLike,
    yaw_rad: ArrayLike,
    height_m: ArrayLike,
    limits: SanityLimits = SanityLimits(),
) -> NDArray[np.int8]:
    """A code per decoded neighbour message (index into REASONS; 0 = plausible).

    What a keyed insider (or a broken neighbour) can still put in a well-formed message: a
    speed or height no drone has. The wire format already refuses NaN; it is checked anyway.
    """
    values = (vx_body_mps, vy_body_mps, yaw_rad, height_m)
    vx, vy, yaw, h = (np.asarray(a, dtype=float) for a in values)
    shape = np.broadcast_shapes(vx.shape, vy.shape, yaw.shape, h.shape)
    finite = np.isfinite(vx) & np.isfinite(vy) & np.isfinite(yaw) & np.isfinite(h)
    with np.errstate(invalid="ignore", over="ignore"):
        checks = _motion_checks(finite, vx, vy, yaw, h, limits)
    return _first_failure(checks, shape)


def measurement_codes(
    rssi_dbm: ArrayLike, range_m: ArrayLike, limits: SanityLimits = SanityLimits()
) -> NDArray[np.int8]:
    """A code per reception's radio measurement (NaN = not measured, plausible).

    An infinite value is "not_finite"; an RSSI or a range (negative, beyond `max_range_m`)
    that no radio reports is "rssi" / "range": a broken driver or receiver.
    """
    rssi, rng = np.asarray(rssi_dbm, dtype=float), np.asarray(range_m, dtype=float)
    shape = np.broadcast_shapes(rssi.shape, rng.shape)
    with np.errstate(invalid="ignore"):
        checks = [
            (_NOT_FINITE, np.isinf(rssi) | np.isinf(rng)),
            (_RSSI, (rssi < limits.min_rssi_dbm) | (rssi > limits.max_rssi_dbm)),
            (_RANGE, (rng < 0) | (rng > limits.max_range_m)),
        ]
    return _first_failure(checks, shape)


def _as_float(value: float | None) -> float:
    """A field as a float; None (a backend that has no value for it) counts as NaN."""
    return math.nan if value is None else float(value)


def own_state_problem(
    own: OwnState, last_t_s: float | None = None, limits: SanityLimits = SanityLimits()
) -> str | None:
    """Why one own-state sample is refused (a REASONS name), or None when it is plausible.

    The daemon's per-sample check: the same tests as `own_state_codes`, in the same order, on
    Python floats (a few hundred nanoseconds instead of a hundred numpy calls); tests check the
    two agree element for element.
    """
    vx, vy = _as_float(own.vx_body_mps), _as_float(own.vy_body_mps)
    yaw, h, t = _as_float(own.yaw_rad), _as_float(own.height_m), _as_float(own.t_s)
    n, e = _as_float(own.north_m), _as_float(own.east_m)
    rate = _as_float(own.yaw_rate_radps)
    isfinite = math.isfinite
    if not (isfinite(vx) and isfinite(vy) and isfinite(yaw) and isfinite(h)):
        return "not_finite"
    if not (isfinite(n) and isfinite(e) and isfinite(t) and isfinite(rate)):
        return "not_finite"
    problem = _motion_problem(vx, vy, yaw, h, limits)
    if problem is not None:
        return problem
    if abs(rate) > limits.max_abs_yaw_rate_radps:
        return "yaw_rate"
    if max(abs(n), abs(e)) > limits.max_abs_position_m:
        return "position"
    if last_t_s is not None and t < last_t_s:
        return "time_backwards"
    return None


def message_problem(msg: NeighbourMessage, limits: SanityLimits = SanityLimits()) -> str | None:
    """Why one decoded neighbour message is refused (a REASONS name), or None.

    `message_codes` on Python floats, for the daemon's per-frame admission (tests check they
    agree).
    """
    vx, vy = _as_float(msg.vx_body_mps), _as_float(msg.vy_body_mps)
    yaw, h = _as_float(msg.yaw_rad), _as_float(msg.height_m)
    isfinite = math.isfinite
    if not (isfinite(vx) and isfinite(vy) and isfinite(yaw) and isfinite(h)):
        return "not_finite"
    return _motion_problem(vx, vy, yaw, h, limits)


def _motion_problem(vx: float, vy: float, yaw: float, h: float, limits: SanityLimits) -> str | None:
    """The speed, height and yaw checks own states and messages share (finite inputs)."""
    if math.hypot(vx, vy) > limits.max_speed_mps:
        return "speed"
    if h < limits.min_height_m or h > limits.max_height_m:
        return "height"
    if abs(yaw) > limits.max_abs_yaw_rad:
        return "yaw"
    return None


def measurement_problem(
    rssi_dbm: float | None, range_m: float | None, limits: SanityLimits = SanityLimits()
) -> str | None:
    """Why one reception's RSSI / range is refused (a REASONS name), or None (None = absent).

    `measurement_codes` on Python floats (NaN and None: not measured, plausible).
    """
    rssi, rng = _as_float(rssi_dbm), _as_float(range_m)
    if math.isinf(rssi) or math.isinf(rng):
        return "not_finite"
    if rssi < limits.min_rssi_dbm or rssi > limits.max_rssi_dbm:
        return "rssi"
    if rng < 0 or rng > limits.max_range_m:
        return "range"
    return None


def _motion_checks(
    finite: NDArray[np.bool_],
    vx: NDArray[np.float64],
    vy: NDArray[np.float64],
    yaw: NDArray[np.float64],
    h: NDArray[np.float64],
    limits: SanityLimits,
) -> list[tuple[int, NDArray[np.bool_]]]:
    """The checks own states and messages share, in order: finite, speed, height, yaw."""
    return [
        (_NOT_FINITE, ~finite),
        (_SPEED, np.hypot(vx, vy) > limits.max_speed_mps),
        (_HEIGHT, (h < limits.min_height_m) | (h > limits.max_height_m)),
        (_YAW, np.abs(yaw) > limits.max_abs_yaw_rad),
    ]
