from pathlib import Path

import numpy as np
import pytest

from sitl_harness.dynamics import Dynamics, GuidedParams, MulticopterParams, step


def test_tracks_command_with_first_order_lag():
    params = MulticopterParams(tau_s=0.35, max_accel_mps2=100.0)
    pos, vel = np.zeros(2), np.zeros(2)
    for _ in range(35):  # 0.35 s = one time constant at 100 Hz
        pos, vel = step(pos, vel, [1.0, 0.0], 0.01, params)
    assert vel[0] == pytest.approx(1 - np.exp(-1), abs=1e-6)
    for _ in range(500):
        pos, vel = step(pos, vel, [1.0, 0.0], 0.01, params)
    assert vel == pytest.approx([1.0, 0.0], abs=1e-6)


def test_acceleration_limit_and_speed_clamp():
    params = MulticopterParams(tau_s=0.1, max_accel_mps2=2.0, max_speed_mps=3.0)
    _, vel = step(np.zeros(2), np.zeros(2), [10.0, 0.0], 0.1, params)
    assert np.linalg.norm(vel) == pytest.approx(0.2)  # 2 m/s^2 * 0.1 s
    pos, vel = np.zeros(2), np.zeros(2)
    for _ in range(200):
        pos, vel = step(pos, vel, [0.0, -10.0], 0.05, params)
    assert vel == pytest.approx([0.0, -3.0], abs=1e-9)


def test_batched_matches_single():
    rng = np.random.default_rng(1)
    pos, vel, cmd = rng.normal(size=(3, 4, 5, 2))
    bp, bv = step(pos, vel, cmd, 0.05)
    for i in range(4):
        for j in range(5):
            p, v = step(pos[i, j], vel[i, j], cmd[i, j], 0.05)
            assert np.array_equal(p, bp[i, j]) and np.array_equal(v, bv[i, j])


def test_bad_params_refused():
    with pytest.raises(ValueError):
        MulticopterParams(tau_s=0.0)


# -- the model fitted to ArduPilot SITL (GUIDED velocity steps) ----------------------------------

DATA = Path(__file__).parent / "data" / "ardupilot_guided_velocity_steps.csv"


def _replay(dyn: Dynamics, t_s, cmd_ne):
    """Fly recorded commands (held between samples) from rest; velocity at the sample times."""
    h = 0.02
    grid = np.arange(0.0, t_s[-1] + h, h)
    idx = np.clip(np.searchsorted(t_s, grid, side="right") - 1, 0, t_s.size - 1)
    dyn.start(np.zeros(2), np.zeros(2))
    vel = np.empty((grid.size, 2))
    for k in range(grid.size):
        vel[k] = dyn.vel_ne_mps
        dyn.advance(cmd_ne[idx[k]], h)
    return np.stack([np.interp(t_s, grid, vel[:, i]) for i in range(2)], axis=-1)


def test_fitted_model_reproduces_the_recorded_ardupilot_steps():
    # Stated error (fitted: 0.032 m/s RMSE, worst step 0.098 m/s): over the 84 s log the
    # velocity RMSE is below 0.04 m/s and within 3 s of every step (0.5 to 4 m/s) the velocity is
    # never more than 0.11 m/s off; the paper's first-order lag (tau 0.35 s) is 5x worse in RMSE.
    d = np.genfromtxt(DATA, delimiter=",", names=True)
    t = d["t_s"]
    cmd = np.stack([d["cmd_vn_mps"], d["cmd_ve_mps"]], axis=-1)
    meas = np.stack([d["vn_mps"], d["ve_mps"]], axis=-1)
    fitted = np.linalg.norm(_replay(Dynamics("ardupilot"), t, cmd) - meas, axis=-1)
    paper = np.linalg.norm(_replay(Dynamics("paper"), t, cmd) - meas, axis=-1)
    rmse = float(np.sqrt(np.mean(fitted**2)))
    assert rmse < 0.04
    assert float(np.sqrt(np.mean(paper**2))) > 5 * rmse
    starts = np.nonzero(np.any(np.diff(cmd, axis=0) != 0, axis=-1))[0] + 1
    assert starts.size == 18
    for i in starts:
        window = (t >= t[i]) & (t < t[i] + 3.0)
        assert fitted[window].max() < 0.11, t[i]


def test_guided_model_dead_time_then_rise_and_steady_start():
    p = GuidedParams()
    dyn = Dynamics("ardupilot", guided=p)
    dyn.start(np.zeros(2), np.zeros(2))
    for _ in range(p.delay_substeps):
        dyn.advance([0.5, 0.0], p.substep_s)
    assert np.all(dyn.vel_ne_mps == 0.0)  # nothing moves within the dead time
    dyn.advance([0.5, 0.0], 1.0)
    assert 0.3 < dyn.vel_ne_mps[0] < 0.5 and dyn.vel_ne_mps[1] == 0.0
    dyn.advance([0.5, 0.0], 10.0)
    assert dyn.vel_ne_mps == pytest.approx([0.5, 0.0], abs=1e-3)
    steady = Dynamics("ardupilot")
    steady.start([[1.0, 2.0]], [[0.3, -0.4]])
    steady.advance([[0.3, -0.4]], 1.0)
    assert steady.vel_ne_mps == pytest.approx(np.array([[0.3, -0.4]]), abs=1e-12)
    assert steady.pos_ne_m == pytest.approx(np.array([[1.3, 1.6]]), abs=1e-9)


def test_guided_model_limits_acceleration_and_speed():
    p = GuidedParams()
    dyn = Dynamics("ardupilot", guided=p)
    dyn.start(np.zeros(2), np.zeros(2))
    v_prev = dyn.vel_ne_mps.copy()
    for _ in range(300):
        dyn.advance([0.0, 20.0], p.substep_s)
        dv = np.linalg.norm(dyn.vel_ne_mps - v_prev) / p.substep_s
        assert dv <= p.max_accel_mps2 + 1e-9
        v_prev = dyn.vel_ne_mps.copy()
    assert np.linalg.norm(dyn.vel_ne_mps) <= p.max_speed_mps + 1e-9


def test_guided_model_same_whatever_the_callers_step():
    # one 0.1 s call = five 0.02 s calls = ten 0.01 s calls (time waits for a whole sub-step)
    rng = np.random.default_rng(3)
    cmds = rng.normal(size=(30, 2))
    runs = []
    for dt, n in ((0.1, 1), (0.02, 5), (0.01, 10)):
        dyn = Dynamics("ardupilot")
        dyn.start(np.zeros(2), np.zeros(2))
        for c in cmds:
            for _ in range(n):
                dyn.advance(c, dt)
        runs.append(np.concatenate([dyn.pos_ne_m, dyn.vel_ne_mps]))
    assert runs[0] == pytest.approx(runs[1], abs=1e-9)
    assert runs[0] == pytest.approx(runs[2], abs=1e-9)


def test_guided_batch_matches_single_and_select_keeps_rows():
    rng = np.random.default_rng(4)
    pos, vel = rng.normal(size=(2, 3, 4, 2))
    cmds = rng.normal(size=(10, 3, 4, 2))
    batch = Dynamics("ardupilot")
    batch.start(pos, vel)
    for c in cmds[:5]:
        batch.advance(c, 0.1)
    batch.select(np.array([0, 2]))
    for c in cmds[5:]:
        batch.advance(c[[0, 2]], 0.1)
    for bi, i in enumerate((0, 2)):
        for j in range(4):
            one = Dynamics("ardupilot")
            one.start(pos[i, j], vel[i, j])
            for c in cmds:
                one.advance(c[i, j], 0.1)
            assert np.array_equal(one.pos_ne_m, batch.pos_ne_m[bi, j])
            assert np.array_equal(one.vel_ne_mps, batch.vel_ne_mps[bi, j])


def test_paper_dynamics_is_the_first_order_step_bit_for_bit():
    rng = np.random.default_rng(5)
    pos, vel, cmd = rng.normal(size=(3, 6, 2))
    dyn = Dynamics("paper")
    dyn.start(pos, vel)
    dyn.advance(cmd, 0.1)
    p, v = step(pos, vel, cmd, 0.1)
    assert np.array_equal(dyn.pos_ne_m, p) and np.array_equal(dyn.vel_ne_mps, v)


def test_bad_guided_params_and_names_refused():
    with pytest.raises(ValueError):
        GuidedParams(damping=0.0)
    with pytest.raises(ValueError):
        GuidedParams(natural_freq_radps=100.0)  # too fast for the 50 Hz sub-step
    with pytest.raises(ValueError):
        Dynamics("px5")  # type: ignore[arg-type]
