"""The Brain: slot lifecycle, message filtering, per-neighbour dt, batched == single, flights."""

import math

import numpy as np
import pytest

from companion.core import ekf
from companion.core.brain import (
    BatchBrain,
    Brain,
    BrainParams,
    OwnArrays,
    ReceptionArrays,
    seq_newer,
)
from companion.core.cones import ConeParams
from companion.core.frames import body_to_ne, ne_to_body
from companion.core.task import Arena, TaskParams
from companion.core.types import NeighbourMessage, OwnState, Reception, Rule
from sitl_harness.dynamics import step

ARENA = Arena.square(4.0)


def own_at(t_s, north=1.0, east=1.0, yaw=0.0, vx=0.2, vy=0.0):
    return OwnState(t_s, vx, vy, yaw, 1.0, north, east)


def rx(sender, seq, t_s, rssi=-66.0, rng=None, vx=-0.2, vy=0.1, yaw=0.0, height=1.0):
    return Reception(NeighbourMessage(sender, seq, vx, vy, yaw, height), t_s, rssi, rng)


def test_first_command_is_towards_the_arena_centre():
    for yaw in (0.0, 1.2, -2.8):
        brain = Brain(BrainParams(task=TaskParams(arena=ARENA)), own_id=1)
        cmd, diag = brain.step(0.0, own_at(0.0, 0.5, 3.0, yaw, 0.0, 0.0), [])
        assert cmd.rule == Rule.NONE and diag.neighbours == ()
        to_centre = np.array([1.5, -1.0]) / math.hypot(1.5, 1.0)
        assert body_to_ne([cmd.vx_body_mps, cmd.vy_body_mps], yaw) == pytest.approx(0.5 * to_centre)


def test_slots_are_created_updated_and_freed_after_silence():
    brain = Brain(BrainParams(task=TaskParams(arena=ARENA)), own_id=1)
    _, d = brain.step(0.1, own_at(0.1), [rx(7, 1, 0.05), rx(9, 40, 0.08)])
    assert set(d.created) == {7, 9} and brain.neighbour_ids == (7, 9)
    x7 = d.neighbours[0].x.copy()
    # sender 7 keeps talking, 9 falls silent after t = 0.08
    for k in range(2, 24):
        t = 0.1 * k
        _, d = brain.step(t, own_at(t), [rx(7, k, t - 0.02)])
        assert d.created == ()
        if t - 0.08 <= 2.0:
            assert brain.neighbour_ids == (7, 9), t
    assert 9 in d.freed or 9 not in brain.neighbour_ids
    assert brain.neighbour_ids == (7,)
    assert not np.allclose(d.neighbours[0].x, x7)  # updated
    assert d.neighbours[0].last_rx_s == pytest.approx(2.3 - 0.02)
    # 9 comes back (a restarted drone, new sequence numbers): a new filter in a slot
    _, d = brain.step(2.5, own_at(2.5), [rx(9, 3, 2.45)])
    assert d.created == (9,) and set(brain.neighbour_ids) == {7, 9}


def test_duplicate_older_and_own_messages_are_ignored():
    brain = Brain(BrainParams(task=TaskParams(arena=ARENA)), own_id=1)
    brain.step(0.1, own_at(0.1), [rx(7, 10, 0.05)])
    x_before = brain.state.x.copy()
    _, d = brain.step(0.2, own_at(0.2), [rx(7, 10, 0.15), rx(7, 9, 0.16), rx(1, 99, 0.17)])
    assert d.n_accepted == 0 and d.n_ignored == 3
    assert (brain.state.x == x_before).all()
    assert brain.neighbour_ids == (7,)
    # a newer one goes in, even delivered in the same step after a duplicate
    _, d = brain.step(0.3, own_at(0.3), [rx(7, 10, 0.25), rx(7, 11, 0.26)])
    assert d.n_accepted == 1 and d.n_ignored == 1


def test_bad_input_is_refused_or_ignored_clearly():
    brain = Brain(BrainParams(task=TaskParams(arena=ARENA)), own_id=1)
    with pytest.raises(ValueError, match="non-finite yaw_rad"):
        brain.step(0.1, own_at(0.1, yaw=float("nan")), [])
    _, d = brain.step(0.2, own_at(0.2), [rx(7, 1, 0.15, rssi=float("inf")), rx(8, 1, 0.16)])
    assert d.n_ignored == 1 and brain.neighbour_ids == (8,)
    assert np.isfinite(brain.state.x).all()


def test_sequence_numbers_wrap_like_the_wire_format():
    assert seq_newer(0, 2**32 - 1) and seq_newer(5, 3) and not seq_newer(3, 5)
    assert not seq_newer(7, 7) and not seq_newer(2**31 + 1, 0)
    brain = Brain(BrainParams(task=TaskParams(arena=ARENA)), own_id=1)
    brain.step(0.1, own_at(0.1), [rx(7, 2**32 - 1, 0.05)])
    _, d = brain.step(0.2, own_at(0.2), [rx(7, 0, 0.15)])
    assert d.n_accepted == 1


def test_capacity_is_respected_and_a_freed_slot_is_reused():
    brain = Brain(BrainParams(task=TaskParams(arena=ARENA), n_slots=2), own_id=1)
    _, d = brain.step(0.1, own_at(0.1), [rx(3, 1, 0.01), rx(4, 1, 0.02), rx(5, 1, 0.03)])
    assert brain.neighbour_ids == (3, 4) and d.n_no_slot == 1
    for k in range(2, 30):  # 3 keeps talking; 4 goes silent; 5 keeps trying
        t = 0.1 * k
        _, d = brain.step(t, own_at(t), [rx(3, k, t - 0.01), rx(5, k, t - 0.005)])
    assert brain.neighbour_ids == (3, 5)
    assert 5 in {n.sender_id for n in d.neighbours}


def test_each_neighbour_predicts_by_the_time_between_its_own_messages():
    params = BrainParams(task=TaskParams(arena=ARENA), init_guess="one_metre")
    brain = Brain(params, own_id=1)
    m = params.models
    times_rx = [0.05, 0.33, 0.41, 0.9]  # irregular, and unrelated to the step times
    x = P = None
    step_t = 0.1
    for seq, t_rx in enumerate(times_rx, start=1):
        while step_t < t_rx:
            step_t += 0.1
        own = own_at(step_t, vx=0.3, vy=-0.1, yaw=0.4)
        r = rx(2, seq, t_rx, rssi=-60.0 - 3 * seq, vx=-0.1, vy=0.2, yaw=1.0)
        _, diag = brain.step(step_t, own, [r])
        z = m.own.measure([0.3, -0.1], [-0.1, 0.2], 1.0, 0.4, 1.0, 1.0)
        if x is None:
            x, P = ekf.initial_state(z, m.own)
        else:
            x, P = ekf.predict(x, P, t_rx - times_rx[seq - 2], m.process)
        upd = ekf.update(x, P, [ekf.Observation(m.own, z), ekf.Observation(m.rssi, [r.rssi_dbm])])
        x, P = upd.x, upd.P
        assert diag.neighbours[0].x == pytest.approx(x, abs=1e-12)
        assert diag.neighbours[0].P == pytest.approx(P, abs=1e-12)


def test_brain_params_reject_bad_values():
    with pytest.raises(ValueError, match="n_slots"):
        BrainParams(n_slots=0)
    with pytest.raises(ValueError, match="silence_timeout_s"):
        BrainParams(silence_timeout_s=0.0)
    with pytest.raises(ValueError, match="init_guess"):
        BrainParams(init_guess="anywhere")
    assert BrainParams(task=TaskParams(arena=Arena.square(3.0))).epsilon_alpha_m == pytest.approx(
        1.5 * math.tan(0.85) - 0.2 - 1.5
    )


def test_command_speed_is_clamped():
    p = BrainParams(task=TaskParams(arena=ARENA, v_nominal_mps=3.0), max_command_speed_mps=2.0)
    cmd, _ = Brain(p, 1).step(0.0, own_at(0.0), [])
    assert math.hypot(cmd.vx_body_mps, cmd.vy_body_mps) == pytest.approx(2.0)


def fly_swarm(params, n, duration_s, seed, measure="uwb", singles=None, yaw_rate=0.0):
    """Three (or n) drones in the arena, each with its Brain; radio at 5 Hz, control at 10 Hz.

    The BatchBrain (drone i, slot j = drone j) flies them; when `singles` is given, the same
    inputs also go to n single Brains (sender id = drone index + 10) and their commands are
    returned next to the batched ones. Returns (min distance, rule counts, batched cmds, singles).
    """
    rng = np.random.default_rng(seed)
    side = params.task.arena.side_m
    corners = np.array([[0.3, 0.3], [0.3, side - 0.3], [side - 0.3, side - 0.3]])[:n]
    pos, vel = corners.copy(), np.zeros((n, 2))
    yaw0, height = rng.uniform(-math.pi, math.pi, n), np.full(n, 1.0)
    batch = BatchBrain(params, (n,), n)
    others = ~np.eye(n, dtype=bool)
    seq = np.zeros(n, dtype=np.int64)
    cmd_ne = np.zeros((n, 2))
    counts = np.zeros(len(Rule), dtype=np.int64)
    min_dist, cmds_batch, cmds_single = np.inf, [], []
    dt = 0.05
    for k in range(int(round(duration_s / dt))):
        t = k * dt
        yaw = yaw0 + yaw_rate * t
        if k % 2 == 0:
            vb = ne_to_body(vel, yaw) + 0.05 * rng.normal(size=(n, 2))
            own = OwnArrays(vb[:, 0], vb[:, 1], yaw, height, pos[:, 0], pos[:, 1])
            sending = np.arange(n) % 2 == (k // 2) % 2
            seq += sending
            delivered = others & sending[None, :] & (rng.random((n, n)) > 0.1)  # 10 % loss
            dist = np.linalg.norm(pos[None] - pos[:, None], axis=-1)
            rssi = np.full((n, n), np.nan)
            rng_m = np.full((n, n), np.nan)
            if measure == "uwb":
                rng_m = dist + 0.1 * rng.normal(size=(n, n))
            else:
                rssi = -63.0 - 20 * np.log10(np.maximum(dist, 0.05)) + 5 * rng.normal(size=(n, n))
            t_rx = t - 0.02 * rng.random((n, n))

            def per_link(a):
                return np.broadcast_to(np.asarray(a)[None, :], (n, n))

            rx_arr = ReceptionArrays(
                delivered,
                per_link(seq),
                per_link(vb[:, 0]),
                per_link(vb[:, 1]),
                per_link(yaw),
                per_link(height),
                t_rx,
                rssi,
                rng_m,
            )
            out = batch.step(t, own, rx_arr)
            np.add.at(counts, out.rule, 1)
            cmd_ne = body_to_ne(out.command_body_mps, yaw)
            if singles is not None:
                cmds_batch.append(out.command_body_mps.copy())
                row = []
                for i, brain in enumerate(singles):
                    recs = [
                        Reception(
                            NeighbourMessage(j + 10, int(seq[j]), vb[j, 0], vb[j, 1], yaw[j], 1.0),
                            t_rx[i, j],
                            None if np.isnan(rssi[i, j]) else rssi[i, j],
                            None if np.isnan(rng_m[i, j]) else rng_m[i, j],
                        )
                        for j in np.flatnonzero(delivered[i])
                    ]
                    own_i = OwnState(t, vb[i, 0], vb[i, 1], yaw[i], 1.0, pos[i, 0], pos[i, 1])
                    cmd, _ = brain.step(t, own_i, recs)
                    row.append([cmd.vx_body_mps, cmd.vy_body_mps, cmd.rule])
                cmds_single.append(row)
        pos, vel = step(pos, vel, cmd_ne, dt)
        min_dist = min(min_dist, np.linalg.norm(pos[None] - pos[:, None], axis=-1)[others].min())
    return min_dist, counts, np.array(cmds_batch), np.array(cmds_single)


@pytest.mark.parametrize("policy", ["paper", "combined"])
def test_batched_brain_gives_the_same_commands_as_single_brains(policy):
    params = BrainParams(task=TaskParams(arena=ARENA, policy=policy))
    singles = [Brain(params, own_id=i + 10) for i in range(3)]
    _, counts, batched, single = fly_swarm(params, 3, 15.0, seed=11, singles=singles)
    assert batched.shape == (150, 3, 2)
    assert single[..., :2] == pytest.approx(batched, abs=1e-9)
    assert counts[Rule.M2] > 0 and counts[Rule.M1] > 0  # both rules were exercised


@pytest.mark.parametrize("seed", [1, 3])
def test_three_drones_with_uwb_estimates_do_not_collide(seed):
    # The paper's policy collides now and then even with UWB (mostly at the borders, where M1
    # overrides the cones: the paper saw the same); the combined policy must not, with UWB
    # ranges (0.1 m noise), random headings, slow yawing and 10 % message loss.
    params = BrainParams(
        task=TaskParams(arena=ARENA, policy="combined"), cones=ConeParams(radius_m=0.1)
    )
    min_dist, counts, _, _ = fly_swarm(params, 3, 45.0, seed=seed, measure="uwb", yaw_rate=0.05)
    assert min_dist > 0.2
    assert counts[Rule.M2] > 20 and counts[Rule.M1] > 20


def test_a_reconfiguration_that_reshapes_the_filters_starts_an_empty_bank():
    """More hypotheses or slots: a new bank (neighbours re-learned); other changes keep it."""
    import dataclasses

    params = BrainParams(task=TaskParams(arena=ARENA))
    brain = Brain(params, own_id=1)
    brain.step(0.1, own_at(0.1), [rx(3, 1, 0.05)])
    assert brain.neighbour_ids == (3,)
    brain.params = dataclasses.replace(params, gate_chi2=6.6)  # same shape: the bank stays
    assert brain.neighbour_ids == (3,) and brain.backend.name in ("numpy", "numba")
    brain.params = dataclasses.replace(params, hypotheses=4)
    assert brain.neighbour_ids == () and brain.state.hx.shape == (params.n_slots, 4, 10)
    _, d = brain.step(0.2, own_at(0.2), [rx(3, 2, 0.15)])
    assert d.created == (3,)
