"""The daemon's scalar sanity checks give exactly the batched numpy checks' answer.

`own_state_problem`, `message_problem` and `measurement_problem` run on Python floats for speed;
the numpy `*_codes` functions are the reference. Every field is drawn from a mix of plausible
values, values on and just beyond each limit, NaN and infinities; the first failed check must
name the same reason on both paths.
"""

from __future__ import annotations

import math

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from companion.core.sanity import (
    REASONS,
    SanityLimits,
    measurement_codes,
    measurement_problem,
    message_codes,
    message_problem,
    own_state_codes,
    own_state_problem,
)
from companion.core.types import NeighbourMessage, OwnState

LIMITS = SanityLimits()
TIGHT = SanityLimits(max_speed_mps=2.0, min_height_m=0.5, max_height_m=3.0, max_abs_yaw_rad=3.5,
                     max_abs_position_m=50.0, min_rssi_dbm=-90.0, max_rssi_dbm=-20.0,
                     max_range_m=30.0, max_abs_yaw_rate_radps=3.0)  # fmt: skip
SPECIAL = [math.nan, math.inf, -math.inf, 0.0, -0.0]


def _around(*limits: float) -> st.SearchStrategy[float]:
    """Values on, just inside and just beyond the given limits, specials, and anything."""
    return st.one_of(st.sampled_from(_edges(*limits)), st.floats(-1e3, 1e3), st.floats())


def _name(code: np.integer) -> str | None:
    return None if code == 0 else REASONS[int(code)]


def _edges(*limits: float) -> list[float]:
    out = [v for lim in limits for v in (lim, math.nextafter(lim, math.inf),
                                          math.nextafter(lim, -math.inf), -lim)]  # fmt: skip
    return out + SPECIAL + [1.0, -1.0]


SPEED = _around(LIMITS.max_speed_mps, TIGHT.max_speed_mps, 21.2132034355964)  # 30 / sqrt 2
HEIGHT = _around(LIMITS.min_height_m, LIMITS.max_height_m, TIGHT.min_height_m, TIGHT.max_height_m)
YAW = _around(LIMITS.max_abs_yaw_rad, TIGHT.max_abs_yaw_rad)
POSITION = _around(LIMITS.max_abs_position_m, TIGHT.max_abs_position_m)
TIME = _around(4.0, 5.0)
RATE = _around(LIMITS.max_abs_yaw_rate_radps, TIGHT.max_abs_yaw_rate_radps)


@settings(max_examples=300, deadline=None)
@given(vx=SPEED, vy=SPEED, yaw=YAW, h=HEIGHT, n=POSITION, e=POSITION, t=TIME,
       last=st.one_of(st.none(), TIME), tight=st.booleans(), rate=RATE)  # fmt: skip
def test_own_state_problem_equals_own_state_codes(vx, vy, yaw, h, n, e, t, last, tight, rate):
    limits = TIGHT if tight else LIMITS
    want = own_state_codes(vx, vy, yaw, h, n, e, t, -math.inf if last is None else last, limits,
                           rate)  # fmt: skip
    own = OwnState(t, vx, vy, yaw, h, n, e, yaw_rate_radps=rate)
    assert own_state_problem(own, last, limits) == _name(want)


@settings(max_examples=200, deadline=None)
@given(vx=SPEED, vy=SPEED, yaw=YAW, h=HEIGHT, tight=st.booleans())
def test_message_problem_equals_message_codes(vx, vy, yaw, h, tight) -> None:
    limits = TIGHT if tight else LIMITS
    want = message_codes(vx, vy, yaw, h, limits)
    assert message_problem(NeighbourMessage(3, 7, vx, vy, yaw, h), limits) == _name(want)


MEASURED = st.one_of(st.none(), _around(-130.0, 20.0, -90.0, -20.0, 1000.0, 30.0))


@settings(max_examples=200, deadline=None)
@given(rssi=MEASURED, rng=MEASURED, tight=st.booleans())
def test_measurement_problem_equals_measurement_codes(rssi, rng, tight) -> None:
    limits = TIGHT if tight else LIMITS
    want = measurement_codes(math.nan if rssi is None else rssi,
                             math.nan if rng is None else rng, limits)  # fmt: skip
    assert measurement_problem(rssi, rng, limits) == _name(want)


GOOD_OWN = {"vx": 0.5, "vy": -0.2, "yaw": 3.0, "h": 1.5, "n": 10.0, "e": -3.0, "t": 5.0,
            "rate": 0.3}  # fmt: skip
EDGES = {
    "vx": _edges(30.0, 2.0), "vy": _edges(30.0, 2.0), "yaw": _edges(2 * math.pi, 3.5),
    "h": _edges(-10.0, 500.0, 0.5, 3.0), "n": _edges(1e5, 50.0), "e": _edges(1e5, 50.0),
    "t": _edges(4.0, 5.0), "rate": _edges(20.0, 3.0),
}  # fmt: skip


def test_every_limit_and_its_neighbouring_floats_agree_field_by_field() -> None:
    """One field at a time on, inside and beyond each limit (the others plausible)."""
    for limits in (LIMITS, TIGHT):
        for field, values in EDGES.items():
            for v in values:
                g = {**GOOD_OWN, field: v}
                args = (g["vx"], g["vy"], g["yaw"], g["h"], g["n"], g["e"], g["t"])
                own = OwnState(g["t"], g["vx"], g["vy"], g["yaw"], g["h"], g["n"], g["e"],
                               yaw_rate_radps=g["rate"])  # fmt: skip
                for last in (None, 4.0, 5.0):
                    last_t = -math.inf if last is None else last
                    want = own_state_codes(*args, last_t, limits, g["rate"])
                    assert own_state_problem(own, last, limits) == _name(want), (field, v, last)
                if field in ("vx", "vy", "yaw", "h"):
                    msg = NeighbourMessage(2, 1, g["vx"], g["vy"], g["yaw"], g["h"])
                    want = message_codes(*args[:4], limits)
                    assert message_problem(msg, limits) == _name(want), (field, v)
        for rssi in [None, *_edges(-130.0, 20.0, -90.0, -20.0)]:
            for rng in [None, *_edges(1000.0, 30.0)]:
                r, d = (math.nan if rssi is None else rssi), (math.nan if rng is None else rng)
                want = measurement_codes(r, d, limits)
                assert measurement_problem(rssi, rng, limits) == _name(want), (rssi, rng)


def test_a_missing_field_is_not_finite_on_both_paths() -> None:
    """None (a backend without that value) is refused like NaN, not raised on."""
    own = OwnState(1.0, 0.1, 0.0, 0.0, 1.0, None, 0.0)  # type: ignore[arg-type]
    assert own_state_problem(own) == "not_finite" == REASONS[int(own_state_codes(
        0.1, 0.0, 0.0, 1.0, np.nan, 0.0, 1.0))]  # fmt: skip


def test_the_own_yaw_rate_is_checked_finite_and_within_its_limit() -> None:
    own = OwnState(1.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, yaw_rate_radps=0.5)
    assert own_state_problem(own) is None and LIMITS.max_abs_yaw_rate_radps == 20.0
    for rate, why in ((math.nan, "not_finite"), (-math.inf, "not_finite"), (25.0, "yaw_rate"),
                      (-20.5, "yaw_rate"), (None, "not_finite")):  # fmt: skip
        bad = OwnState(1.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, yaw_rate_radps=rate)  # type: ignore
        assert own_state_problem(bad) == why, rate
    assert own_state_problem(own, None, TIGHT) is None
    fast = OwnState(1.0, 0.1, 0.0, 0.0, 1.0, 0.0, 0.0, yaw_rate_radps=-3.5)
    assert own_state_problem(fast, None, TIGHT) == "yaw_rate"
    codes = own_state_codes(0.1, 0.0, 0.0, 1.0, 0.0, 0.0, 1.0, yaw_rate_radps=[0.0, 21.0, np.nan])
    assert [REASONS[c] for c in codes] == ["ok", "yaw_rate", "not_finite"]
