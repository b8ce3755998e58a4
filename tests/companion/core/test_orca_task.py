"""The room task with ORCA (policy "orca"): preferred velocity from the paper's task, walls hard."""

import numpy as np
import pytest

from companion.core.brain import BatchBrain, BrainParams, OwnArrays, ReceptionArrays
from companion.core.orca import OrcaParams
from companion.core.orca_task import decide_orca
from companion.core.task import Arena, TaskParams, decide
from companion.core.types import Rule

TASK = TaskParams(arena=Arena.square(4.0), policy="orca")


def _decide(rel, nbr_vel, pos, yaw=0.0, own=(0.5, 0.0), prev=(1.0, 0.0)):
    rel = np.asarray(rel, float).reshape(1, -1, 2)
    return decide_orca(
        TASK, OrcaParams(), 0.5, rel, np.asarray(nbr_vel, float).reshape(rel.shape),
        np.ones(rel.shape[:2], bool), np.array([own]), np.array([pos]), np.array([yaw]),
        np.array([prev]),
    )  # fmt: skip


def test_free_flight_keeps_the_nominal_command():
    out = _decide([[0.0, 3.0]], [[0.0, 0.0]], [1.0, 1.0])  # neighbour far off to the right
    assert out.rule[0] == Rule.NONE
    assert out.command_body_mps[0] == pytest.approx([0.5, 0.0])


def test_head_on_neighbour_makes_orca_act_and_the_direction_is_remembered():
    out = _decide([[1.5, 0.0]], [[-0.5, 0.0]], [1.0, 2.0])  # coming straight at us
    assert out.rule[0] == Rule.M2
    cmd = out.command_body_mps[0]
    assert abs(cmd[1]) > 0.05  # it dodges sideways
    direction = out.direction_ne[0]
    assert direction == pytest.approx(cmd / np.linalg.norm(cmd))  # yaw 0: body = north-east


def test_a_near_wall_is_never_approached_even_to_dodge():
    # at the north wall (distance 0.1 m < d_safe), heading east, a neighbour closing from the
    # south: ORCA would push north; the wall forbids any northward velocity
    for yaw in (0.0, 0.7, -2.0):
        c, s = np.cos(yaw), np.sin(yaw)
        to_body = np.array([[c, s], [-s, c]])
        rel = to_body @ np.array([-0.7, 0.0])
        nbr = to_body @ np.array([0.8, 0.0])
        prev = np.array([0.0, 1.0])
        out = _decide([rel], [nbr], [3.9, 2.0], yaw=yaw, own=to_body @ prev * 0.5, prev=prev)
        cmd_ne = np.array([[c, -s], [s, c]]) @ out.command_body_mps[0]
        assert cmd_ne[0] <= 1e-9


def test_orca_is_not_a_cone_policy_and_the_brain_takes_it():
    with pytest.raises(ValueError, match="orca"):
        decide(TASK, None, None, [0.5, 0.0], [1.0, 1.0], 0.0, [1.0, 0.0])  # type: ignore[arg-type]
    params = BrainParams(task=TASK)
    brain = BatchBrain(params, (2,), 1)
    own = OwnArrays(
        np.array([0.5, 0.5]), np.zeros(2), np.array([0.0, np.pi]), np.ones(2),
        np.array([1.0, 3.0]), np.array([2.0, 2.0]),
    )  # fmt: skip
    rx = ReceptionArrays(
        received=np.ones((2, 1), bool), seq=np.ones((2, 1), np.int64),
        vx_body_mps=np.full((2, 1), 0.5), vy_body_mps=np.zeros((2, 1)),
        yaw_rad=np.array([[np.pi], [0.0]]), height_m=np.ones((2, 1)),
        rx_time_s=np.zeros((2, 1)), rssi_dbm=np.full((2, 1), np.nan),
        range_m=np.full((2, 1), 2.0),
    )  # fmt: skip
    out = brain.step(0.0, own, rx)
    assert out.command_body_mps.shape == (2, 2) and np.isfinite(out.command_body_mps).all()
