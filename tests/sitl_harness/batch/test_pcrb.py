"""The posterior Cramer-Rao bound: closed forms in linear cases, and below the filters' errors."""

import numpy as np
import pytest

from companion.core.models import ProcessModel
from companion.core.state import N_STATE, PSI_I, VX_I, X, Y
from sitl_harness.batch.pcrb import (
    cell_models,
    information_recursion,
    information_step,
    pair_bound_m,
    position_errors_m,
    run_bounds,
    true_process,
)
from sitl_harness.batch.simulator import Cell, SimParams, simulate
from sitl_harness.channel import ChannelParams


def test_static_linear_state_gains_one_measurement_of_information_per_step():
    # x constant (F = I, Q = 0), z = H x + v: J_k = J0 + k H^T R^-1 H exactly
    rng = np.random.default_rng(1)
    n, m, T = 3, 2, 12
    H = rng.normal(size=(m, n))
    R = np.diag([0.5, 2.0])
    J0 = np.diag([0.1, 0.2, 0.3])
    Js = information_recursion(
        J0, np.broadcast_to(np.eye(n), (T, n, n)), np.zeros((n, n)),
        np.broadcast_to(H, (T, m, n)), R, np.ones(T, bool),
    )  # fmt: skip
    for k in range(T + 1):
        assert Js[k] == pytest.approx(J0 + k * H.T @ np.linalg.inv(R) @ H, rel=1e-9)


def test_scalar_random_walk_reaches_the_riccati_steady_state():
    # x_{k+1} = x_k + w (var q), z = x + v (var r): the steady prediction variance p solves
    # p = q + p r / (p + r), i.e. p = (q + sqrt(q^2 + 4 q r)) / 2, and J = 1 / p + 1 / r
    q, r = 0.3, 2.0
    J = np.array([[1e-3]])
    for _ in range(200):
        J = information_step(J, np.eye(1), np.array([[q]]), np.eye(1), np.array([[r]]))
    p = (q + np.sqrt(q * q + 4 * q * r)) / 2
    assert J[0, 0] == pytest.approx(1 / p + 1 / r, rel=1e-12)
    # without measurements the information only decays
    J2 = information_step(J, np.eye(1), np.array([[q]]), None, None)
    assert J2[0, 0] == pytest.approx(1 / (1 / J[0, 0] + q), rel=1e-12)


class _Linear:
    """A measurement or process model that is linear: fixed rows `H` (or F = I), noise `var`."""

    def __init__(self, var, rows=()) -> None:
        self.noise_var = np.asarray(var, dtype=float)
        self._H = np.zeros((len(rows), N_STATE))
        for r, col in enumerate(rows):
            self._H[r, col] = 1.0

    def jacobian(self, x, dt_s=None):
        x = np.asarray(x)
        if dt_s is not None:  # the process: F = I on every tick
            return np.broadcast_to(np.eye(N_STATE), (*x.shape[:-1], N_STATE, N_STATE))
        return np.broadcast_to(self._H, (*x.shape[:-1], *self._H.shape))


class _Models:
    def __init__(self, own, uwb) -> None:
        self.own, self.uwb = own, uwb


def test_pair_bound_takes_one_predict_and_one_update_per_message_and_holds_between():
    # F = I and a "range" that measures x and y directly (variance r): per axis the scalar
    # recursion J <- 1 / (1 / J + q) + 1 / r, once per message (every P ticks), from the prior
    # J0 = 1 / 5^2, the bound sqrt(2 / J) held on the ticks between messages
    P, T, q, r = 3, 20, 0.04, 0.09
    own = _Linear(np.full(8, 0.2**2), rows=range(2, N_STATE))  # every state but x, y
    uwb = _Linear([r, r], rows=(X, Y))
    process = _Linear(np.r_[q, q, np.full(N_STATE - 2, 1e-6)])
    ticks = np.arange(T)
    sends = ticks % P == 1
    bound = pair_bound_m(np.zeros((T, N_STATE)), sends, 0.1, "uwb", _Models(own, uwb),
                         process=process)  # fmt: skip
    J, want = 1 / 5.0**2, []
    for k in ticks:
        if k > 0 and sends[k]:
            J = 1 / (1 / J + q) + 1 / r
        want.append(np.sqrt(2 / J))
    assert bound == pytest.approx(np.array(want), rel=1e-9)
    assert len(set(np.round(bound, 12))) == 1 + sends[1:].sum()  # changes on messages only


def test_true_process_is_the_truths_change_over_one_message():
    P, T, a, w = 4, 41, 0.01, 0.3
    x = np.zeros((T, N_STATE))
    x[:, VX_I] = a * np.arange(T)  # one velocity ramps: a * P per message
    x[:, PSI_I] = np.angle(np.exp(1j * w * np.arange(T)))  # a yaw that turns (and wraps)
    proc = true_process(x, P)
    # RMS over the four velocity states (one moves) and the two yaws (one turns)
    assert proc.sigma_qv == pytest.approx(a * P / 2, rel=1e-9)
    assert proc.sigma_qpsi == pytest.approx(w * P / np.sqrt(2), rel=1e-9)
    assert (proc.sigma_qp, proc.sigma_qz) == (1e-4, 1e-4)
    still = true_process(np.zeros((T, N_STATE)), P)
    assert (still.sigma_qv, still.sigma_qpsi) == (1e-3, 1e-3)  # the floor: no zero noise
    assert true_process(x[:P], P) == ProcessModel(1e-4, 1e-3, 1e-3, 1e-4)  # too short a run


def test_position_errors_are_the_distance_between_estimate_and_truth():
    pos = np.zeros((3, 2, 2))
    pos[:, 1] = [3.0, 4.0]  # 5 m apart
    run = {"pos_ne_m": pos, "pairs": [{"rx": 0, "tx": 1, "range_err_m": [0.5, 0.0, np.nan],
                                       "bearing_err_rad": [0.0, 0.2, 0.0]}]}  # fmt: skip
    err = position_errors_m(run, 0, 1)
    assert err[:2] == pytest.approx([0.5, 2 * 5.0 * np.sin(0.1)], rel=1e-12)  # chord of 0.2 rad
    assert np.isnan(err[2])


def test_cell_models_carry_the_cells_true_noises_or_none_where_no_bound_applies():
    sim = SimParams(sigma_v_mps=0.3, sigma_psi_rad=0.1, sigma_z_m=0.4)
    ch = ChannelParams(pn_dbm=-60.0, gamma=2.5, rssi_noise_db=3.0, uwb_noise_m=0.05)
    m = cell_models(Cell(4.0, 0.1, 2, sim=sim, channel=ch))
    assert (m.own.sigma_v_mps, m.own.sigma_psi_rad, m.own.sigma_z_m) == (0.3, 0.1, 0.4)
    assert (m.rssi.pn_dbm, m.rssi.gamma, m.rssi.sigma_dbm, m.uwb.sigma_m) == (-60, 2.5, 3, 0.05)
    for bad in (
        ChannelParams(measure="both"),
        ChannelParams(rssi_noise_db=0.0),
        ChannelParams(measure="uwb", uwb_noise_m=0.0),
    ):
        assert cell_models(Cell(4.0, 0.1, 2, channel=bad)) is None, bad
    assert cell_models(Cell(4.0, 0.1, 2, sim=SimParams(sigma_v_mps=0.0))) is None


#: the bound's RMS per pair of the cell below (the paper's models along these seeds' truths)
BOUND_M = {"uwb": 0.307, "rssi": 0.740}


@pytest.mark.parametrize("measure", ["uwb", "rssi"])
def test_bound_is_below_every_filters_error(measure):
    # 2 MAVs of 0.1 m in a 4 m arena (the paper's config 4, no collisions to cut runs short),
    # the paper's filter: after 10 s its position RMSE over 6 seeds is above the bound, per pair
    sim = SimParams(duration_s=40.0, yaw_rad=(0.0, 1.0))
    cell = Cell(4.0, 0.1, 2, sim=sim, channel=ChannelParams(measure=measure, uwb_noise_m=0.1))
    runs = simulate(cell, list(range(1, 7)), with_series=True)
    errs, bounds = {}, {}
    for run in runs:
        for pair, (err, bound) in run_bounds(
            run, sim.height_m, sim.control_dt_s, sim.ticks_per_message, measure
        ).items():
            t = np.asarray(run["t_s"])
            late = (t > 10.0) & np.isfinite(err)
            errs.setdefault(pair, []).append(err[late])
            bounds.setdefault(pair, []).append(bound[late])
    for pair in errs:
        rmse = np.sqrt(np.mean(np.concatenate(errs[pair]) ** 2))
        bound = np.sqrt(np.mean(np.concatenate(bounds[pair]) ** 2))
        assert bound == pytest.approx(BOUND_M[measure], rel=0.05), (pair, bound)
        assert bound < rmse, (pair, bound, rmse)


SMALL_CAMPAIGN = """
[campaign]
name = "bound_check"
seed = 5
runs = 2
team_sizes = [2]
[[configs]]
id = 4
arena_side_m = 4.0
diameter_m = 0.1
[defaults]
sim = { duration_s = 15.0 }
brain = { method = "paper" }
[variants.rssi]
[variants.uwb]
channel = { measure = "uwb" }
"""


def test_campaign_report_adds_the_bound_ratio_of_every_cell(tmp_path):
    """`campaign report --pcrb N`: each cell with estimates gets RMSE/PCRB from its first N runs
    (re-flown from their stored seeds: the same as computing it directly), a column and a PNG."""
    import json

    from sitl_harness.batch.campaign import run_campaign
    from sitl_harness.batch.campaign_file import load_campaign
    from sitl_harness.batch.pcrb import cell_bound_ratio
    from sitl_harness.batch.report import _bound_ratios
    from swarmlink.cli import main

    path = tmp_path / "small.toml"
    path.write_text(SMALL_CAMPAIGN)
    campaign = load_campaign(path)
    out = tmp_path / "tiny"
    run_campaign(campaign, out, jobs=1, quiet=True)
    argv = ["campaign", "report", str(out), "--no-figures", "--pcrb", "1", "--pcrb-seconds", "15"]
    assert main([*argv, "--pcrb-after", "5"]) == 0
    summary = json.loads((out / "summary.json").read_text())
    assert len(summary) == 2 and all(s["pcrb_runs"] == 1 for s in summary)
    task = next(t for t in campaign.tasks if t.variant == "rssi")
    direct = cell_bound_ratio(task.cell, list(task.seeds[:1]), 15.0, 5.0)
    row = next(s for s in summary if s["variant"] == "rssi")
    assert row["pcrb_ratio"] == pytest.approx(direct.ratio, rel=1e-12)
    assert row["pcrb_ratio"] > 1.0  # the paper's EKF does not beat the bound on RSSI
    assert "RMSE/PCRB" in (out / "tables.txt").read_text()
    assert _bound_ratios(tmp_path, summary).stat().st_size > 10_000  # pcrb.png
    assert main([*argv, "--pcrb-after", "30"]) == 2  # nothing left to compare: refused
