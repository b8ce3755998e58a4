"""Named methods: "paper" is BrainParams' defaults exactly, the default method overrides them,
explicit settings win over a method, unknown names and keys are refused by name."""

import dataclasses

import pytest

from companion.core.brain import BrainParams
from companion.core.cones import ConeParams
from companion.core.methods import (
    DEFAULT_METHOD,
    METHODS,
    method_overrides,
    override,
    with_method,
)
from companion.core.task import Arena, TaskParams


def _base() -> BrainParams:
    return BrainParams(
        cones=ConeParams(radius_m=0.25), task=TaskParams(arena=Arena.square(4.0)), n_slots=2
    )


def test_paper_is_the_dataclass_defaults_and_overrides_nothing():
    assert METHODS["paper"] == {}
    assert with_method(BrainParams(), "paper") == BrainParams()
    assert with_method(_base(), "paper") == _base()


def test_the_default_method_changes_the_brain_and_keeps_the_base():
    assert DEFAULT_METHOD in METHODS and DEFAULT_METHOD != "paper"
    p = with_method(_base())
    assert p != _base()
    assert p.cones.radius_m == 0.25 and p.n_slots == 2 and p.task.arena == _base().task.arena
    assert p.hypotheses == METHODS[DEFAULT_METHOD].get("hypotheses", 1)


def test_explicit_overrides_win_over_the_method():
    p = with_method(_base(), "swarmlink", {"hypotheses": 1, "task": {"avoidance": False}})
    assert p.hypotheses == 1 and p.task.avoidance is False
    # the method's other settings stay, nested ones included
    want = METHODS["swarmlink"]["task"]["start_weave_s"]
    assert (
        p.task.start_weave_s == want and p.yaw_rate_model is METHODS["swarmlink"]["yaw_rate_model"]
    )


def test_unknown_methods_and_keys_are_refused_by_name():
    with pytest.raises(ValueError, match=r"unknown method 'papr' \(known: paper, swarmlink\)"):
        with_method(_base(), "papr")
    with pytest.raises(ValueError, match="known: paper, swarmlink"):
        method_overrides(None)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"brain\.cones: unknown key 'colour'"):
        with_method(_base(), "paper", {"cones": {"colour": 1}})
    with pytest.raises(ValueError, match=r"brain: .*hypotheses must be an integer"):
        with_method(_base(), "paper", {"hypotheses": 0})
    with pytest.raises(ValueError, match="must be a table"):
        override(_base(), [("hypotheses", 2)])  # type: ignore[arg-type]


def test_override_replaces_nested_dataclasses_and_turns_lists_into_tuples():
    p = override(_base(), {"cones": {"escape_speeds_mps": [1.0, 2.0]}, "hypotheses": 4})
    assert p.cones.escape_speeds_mps == (1.0, 2.0) and p.hypotheses == 4
    assert dataclasses.replace(p, hypotheses=1, cones=_base().cones) == _base()
