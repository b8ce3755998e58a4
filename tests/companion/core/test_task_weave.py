"""The start manoeuvre: the remembered command direction turns for the first seconds of flight
(`TaskParams.start_weave_s`, `start_weave_radps`; 0 s is the paper's straight start)."""

import dataclasses
import math

import numpy as np
import pytest

from companion.core.brain import BrainParams, OwnArrays, decide_step, initial_state
from companion.core.frames import body_to_ne
from companion.core.task import Arena, TaskParams, weave_direction_ne, weave_on
from companion.core.types import Rule


def _heading(d):
    return math.atan2(d[..., 1], d[..., 0])


def test_weave_turns_by_rate_times_step_while_it_lasts_and_not_on_the_first_step():
    task = TaskParams(start_weave_s=1.0, start_weave_radps=0.5)
    d0 = np.array([1.0, 0.0])
    d, clock = weave_direction_ne(task, d0, 10.0, None)
    assert np.array_equal(d, d0) and clock.tolist() == [10.0, 10.0]
    headings = []
    for t in (10.2, 10.5, 10.9, 11.1, 11.5):
        d, clock = weave_direction_ne(task, d, t, clock)
        headings.append(_heading(d))
    # 0.5 rad/s x 0.2, 0.3, 0.4 s, then nothing (1 s after the first step)
    assert headings == pytest.approx([0.1, 0.25, 0.45, 0.45, 0.45], abs=1e-12)
    assert clock.tolist() == [10.0, 11.5]
    assert np.hypot(*d) == pytest.approx(1.0)


def test_weave_is_batched_and_keeps_each_drones_own_clock():
    task = TaskParams(start_weave_s=2.0, start_weave_radps=-0.3)
    d = np.array([[1.0, 0.0], [0.0, 1.0]])
    clock = np.array([[0.0, 0.9], [np.nan, np.nan]])  # drone 1 has not decided yet
    out, new = weave_direction_ne(task, d, 1.0, clock)
    assert _heading(out[0]) == pytest.approx(-0.03, abs=1e-12)
    assert np.array_equal(out[1], d[1])
    assert new.tolist() == [[0.0, 1.0], [1.0, 1.0]]


def test_weave_off_unless_both_duration_and_rate():
    assert not weave_on(TaskParams())
    assert not weave_on(TaskParams(start_weave_s=3.0, start_weave_radps=0.0))
    assert weave_on(TaskParams(start_weave_s=3.0))
    with pytest.raises(ValueError, match="start_weave_s"):
        TaskParams(start_weave_s=-1.0)


def _fly_alone(params: BrainParams, steps: int):
    """A lone drone kept at one point (nothing moves): the NE heading of each step's command."""
    state = initial_state((), 1)
    own = OwnArrays(0.5, 0.0, 0.3, 1.0, 1.0, 1.2)
    out = []
    for k in range(steps):
        state, cmd, rule, _ = decide_step(params, state, 5.0 + 0.1 * k, own)
        assert rule == Rule.NONE
        out.append(_heading(body_to_ne(cmd, 0.3)))
    return np.unwrap(out), state


def test_a_brain_with_the_manoeuvre_turns_its_command_then_flies_straight():
    base = BrainParams(task=TaskParams(arena=Arena.square(4.0)))
    woven = dataclasses.replace(
        base, task=dataclasses.replace(base.task, start_weave_s=2.0, start_weave_radps=0.4)
    )
    straight, st = _fly_alone(base, 40)
    turned, wt = _fly_alone(woven, 40)
    assert st.clock_s is None and wt.clock_s is not None  # the paper carries no clock
    assert np.ptp(straight) == pytest.approx(0.0, abs=1e-12)
    # 0.4 rad/s x 0.1 s at each step less than 2 s after the first decision (steps 1-19)
    expected = straight[0] + 0.04 * np.minimum(np.arange(40), 19)
    assert turned == pytest.approx(expected, abs=1e-9)
