"""Replay a full-stack run's setpoints through the simulator's vehicle model; print JSON.

For each drone of a `swarmlink sim` run directory, the daemon's /command records (the NE
velocity it sent, held until the next one) are flown through `sitl_harness.dynamics.guided_step`
(the ArduPilot-fitted model the built-in vehicle and the batch simulator fly) from the drone's
recorded velocity, and the model's velocity is compared with what the vehicle really did
(`truth.mcap`'s velocity: ArduPilot's LOCAL_POSITION_NED, or the built-in vehicle's own state)
from 1 s after the first command on: RMS and 99th percentile of the velocity error, and the mean
speed. On an ArduPilot run this says how well the model follows the real autopilot in flight, not
only on the fitted steps (`scripts/fit_dynamics.py`).

Usage: `.venv/bin/python scripts/replay_commands.py RUN_DIR [RUN_DIR ...]`
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
from typing import Any

import numpy as np

from companion.flightlog import read_flightlog
from sitl_harness.dynamics import GuidedParams, guided_start, guided_step
from sitl_harness.fullstack.truthlog import read_truth


def replay_drone(run: Path, node: str, params: GuidedParams | None = None) -> dict[str, Any]:
    """Model-vs-vehicle velocity error of one drone of `run` (see the module docstring)."""
    params = params or GuidedParams()
    cmds = [r.data for r in read_flightlog(run / f"drone{node}.mcap", {"/command"})]
    if len(cmds) < 2:
        return {"node": node, "error": "fewer than two commands"}
    t_cmd = np.array([c["t_s"] for c in cmds])
    u = np.array([[c["vn_mps"], c["ve_mps"]] for c in cmds])
    truth = read_truth(run / "truth.mcap")[node]
    h = params.substep_s
    grid = np.arange(t_cmd[0], t_cmd[-1], h)
    held = np.clip(np.searchsorted(t_cmd, grid, side="right") - 1, 0, len(t_cmd) - 1)
    v_true = np.stack(
        [np.interp(grid, truth.rx_t_s, truth.vn_mps), np.interp(grid, truth.rx_t_s, truth.ve_mps)],
        axis=-1,
    )
    state = guided_start(np.zeros(2), v_true[0], params)
    v_model = np.empty_like(v_true)
    for i in range(grid.size):
        v_model[i] = state.vel_ne_mps
        state = guided_step(state, u[held[i]], h, params)
    keep = grid > t_cmd[0] + 1.0
    err = np.linalg.norm(v_model[keep] - v_true[keep], axis=-1)
    return {
        "node": node,
        "velocity_error_rms_mps": float(np.sqrt(np.mean(err**2))),
        "velocity_error_p99_mps": float(np.percentile(err, 99)),
        "mean_speed_mps": float(np.linalg.norm(v_true[keep], axis=-1).mean()),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("runs", nargs="+", type=Path, help="swarmlink sim output directories")
    args = parser.parse_args(argv)
    out = []
    for run in args.runs:
        if not (run / "truth.mcap").is_file():
            continue  # not a run directory
        nodes = sorted(p.stem[len("drone") :] for p in run.glob("drone*.mcap"))
        out.append({"run": str(run), "drones": [replay_drone(run, n) for n in nodes]})
    print(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
