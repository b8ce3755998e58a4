"""Fit the simulated vehicle's velocity response to stock ArduPilot Copter SITL; print JSON.

The log (`ardupilot_guided_velocity_steps.csv`, described in the shared FACTS.md) holds 84 s of
GUIDED velocity steps (north/east 0.5, 1, 2 m/s, reversals, diagonals) sent at 10 Hz and the
autopilot's LOCAL_POSITION_NED velocity at ~52 Hz. The script replays the recorded commands
through `sitl_harness.dynamics.guided_step` (the very model the batch simulator and the built-in
vehicle fly) and fits its parameters by least squares on the velocity (scipy's trust-region
solver), for a few dead times (whole sub-steps). It prints the fitted parameters, the velocity RMSE
over the whole log for the fitted model and for the paper's first-order lag, and per step the
largest error in the first 3 s; with `--plot` it draws every step of the log with both models.

Usage: `.venv/bin/python scripts/fit_dynamics.py [--csv PATH] [--plot FILE.png] [--out FILE]`
(the committed numbers are `GuidedParams`' defaults; the committed plot is
docs/figures/ardupilot_velocity_fit.png).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl_harness.dynamics import Dynamics, GuidedParams, MulticopterParams

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_CSV = ROOT / "tests" / "sitl_harness" / "data" / "ardupilot_guided_velocity_steps.csv"
STEP_WINDOW_S = 3.0  #: how long after each command change the step error is measured
FIT_NAMES = (
    "natural_freq_radps",
    "damping",
    "max_accel_mps2",
    "max_jerk_mps3",
    "tail_fraction",
    "tail_tau_s",
)


def load_log(path: Path) -> dict[str, NDArray[np.float64]]:
    data = np.genfromtxt(path, delimiter=",", names=True)
    return {name: np.asarray(data[name], dtype=float) for name in data.dtype.names}


def replay(log: dict[str, NDArray[np.float64]], dyn: Dynamics) -> NDArray[np.float64]:
    """Fly the recorded commands (held between log samples) from rest; velocity (T, 2) at the
    log's sample times."""
    t = log["t_s"]
    cmd = np.stack([log["cmd_vn_mps"], log["cmd_ve_mps"]], axis=-1)
    h = dyn.guided.substep_s
    grid = np.arange(0.0, t[-1] + h, h)
    idx = np.clip(np.searchsorted(t, grid, side="right") - 1, 0, t.size - 1)
    dyn.start(np.zeros(2), np.array([log["vn_mps"][0], log["ve_mps"][0]]))
    vel = np.empty((grid.size, 2))
    for k, g in enumerate(grid):
        vel[k] = dyn.vel_ne_mps
        if k + 1 < grid.size:
            dyn.advance(cmd[idx[k]], h)
        del g
    return np.stack([np.interp(t, grid, vel[:, i]) for i in range(2)], axis=-1)


def measured(log: dict[str, NDArray[np.float64]]) -> NDArray[np.float64]:
    return np.stack([log["vn_mps"], log["ve_mps"]], axis=-1)


def step_starts(log: dict[str, NDArray[np.float64]]) -> NDArray[np.intp]:
    cn, ce = log["cmd_vn_mps"], log["cmd_ve_mps"]
    return np.nonzero((np.diff(cn) != 0) | (np.diff(ce) != 0))[0] + 1


def errors(log: dict[str, NDArray[np.float64]], vel: NDArray[np.float64]) -> dict[str, Any]:
    """Velocity RMSE over the log and per step the largest error within `STEP_WINDOW_S`."""
    err = np.linalg.norm(vel - measured(log), axis=-1)
    t = log["t_s"]
    steps = []
    for i in step_starts(log):
        window = (t >= t[i]) & (t < t[i] + STEP_WINDOW_S)
        change = np.hypot(
            log["cmd_vn_mps"][i] - log["cmd_vn_mps"][i - 1],
            log["cmd_ve_mps"][i] - log["cmd_ve_mps"][i - 1],
        )
        steps.append(
            {
                "t_s": round(float(t[i]), 3),
                "change_mps": round(float(change), 3),
                "max_error_mps": round(float(err[window].max()), 4),
                "rmse_mps": round(float(np.sqrt(np.mean(err[window] ** 2))), 4),
            }
        )
    return {"rmse_mps": round(float(np.sqrt(np.mean(err**2))), 4), "steps": steps}


#: search bounds of the fitted parameters (same order as FIT_NAMES)
BOUNDS = ([1.0, 0.3, 0.5, 1.0, 0.0, 0.1], [20.0, 3.0, 6.0, 100.0, 0.5, 5.0])
DEAD_TIMES_S = (0.16, 0.18)  #: whole 20 ms sub-steps around the ~0.2 s seen in the log


def fit(log: dict[str, NDArray[np.float64]]) -> tuple[GuidedParams, float]:
    """Least squares on the velocity over the whole log, per dead time; the best fit."""
    from scipy.optimize import least_squares

    meas = measured(log)
    start = GuidedParams()
    best: tuple[float, GuidedParams] | None = None
    for dead in DEAD_TIMES_S:

        def params_of(x: NDArray[np.float64], dead: float = dead) -> GuidedParams:
            values = dict(zip(FIT_NAMES, map(float, x), strict=True))
            return dataclasses.replace(start, dead_time_s=dead, **values)

        def residuals(x: NDArray[np.float64]) -> NDArray[np.float64]:
            return (replay(log, Dynamics("ardupilot", guided=params_of(x))) - meas).ravel()

        x0 = np.clip([getattr(start, n) for n in FIT_NAMES], *BOUNDS)
        res = least_squares(residuals, x0, bounds=BOUNDS, diff_step=1e-3, max_nfev=12)
        rmse = float(np.sqrt(2 * np.mean(res.fun**2)))  # per sample, over both axes' norm
        p = params_of(res.x)
        print(f"dead time {dead:.2f} s: rmse {rmse:.4f} m/s, {p}", file=sys.stderr)
        if best is None or rmse < best[0]:
            best = (rmse, p)
    assert best is not None
    return best[1], best[0]


def plot(
    log: dict[str, NDArray[np.float64]], curves: dict[str, NDArray[np.float64]], out: Path
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t, meas = log["t_s"], measured(log)
    starts = step_starts(log)
    cols = 6
    rows = int(np.ceil(starts.size / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(3.0 * cols, 2.4 * rows), squeeze=False)
    for ax, i in zip(axes.flat, starts, strict=False):
        window = (t >= t[i] - 0.3) & (t < t[i] + STEP_WINDOW_S)
        axis = int(
            abs(log["cmd_ve_mps"][i] - log["cmd_ve_mps"][i - 1])
            > abs(log["cmd_vn_mps"][i] - log["cmd_vn_mps"][i - 1])
        )
        tt = t[window] - t[i]
        cmd = (log["cmd_vn_mps"], log["cmd_ve_mps"])[axis][window]
        ax.step(tt, cmd, where="post", color="0.6", lw=1, label="command")
        ax.plot(tt, meas[window, axis], "k", lw=2, label="ArduPilot SITL")
        for (name, vel), style in zip(curves.items(), ("C0--", "C3-"), strict=True):
            ax.plot(tt, vel[window, axis], style, lw=1.3, label=name)
        ax.set_title(f"t={t[i]:.1f} s, {'NE'[axis]}", fontsize=9)
        ax.grid(alpha=0.3)
    for ax in axes.flat[starts.size :]:
        ax.axis("off")
    axes.flat[0].legend(fontsize=7)
    fig.supxlabel("time after the step (s)")
    fig.supylabel("velocity (m/s)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=90)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--csv", type=Path, default=DEFAULT_CSV)
    ap.add_argument("--plot", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=None)
    ap.add_argument("--no-fit", action="store_true", help="evaluate GuidedParams() as committed")
    args = ap.parse_args(argv)
    log = load_log(args.csv)
    if args.no_fit:
        params, _ = GuidedParams(), None
    else:
        params, _ = fit(log)
    fitted = replay(log, Dynamics("ardupilot", guided=params))
    paper = replay(log, Dynamics("paper", paper=MulticopterParams()))
    report = {
        "csv": str(args.csv),
        "fitted": {k: round(v, 4) for k, v in dataclasses.asdict(params).items()},
        "fitted_errors": errors(log, fitted),
        "paper_first_order_errors": errors(log, paper),
    }
    text = json.dumps(report, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    if args.plot:
        plot(log, {"paper lag 0.35 s": paper, "fitted": fitted}, args.plot)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
