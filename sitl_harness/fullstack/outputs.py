"""What a finished `swarmlink sim` run leaves: its data on one grid, metrics.json, report.png.

`load_run_arrays` reads truth.mcap and every droneN.mcap back onto one time grid (t = 0 when the
last drone reached its take-off height); `write_outputs` turns them into metrics.json (the shared
`ground.metrics.run_metrics` plus the run's facts) and report.png. The numbers are written
even when the picture cannot be drawn, and a run without enough truth still gets its facts.
"""

from __future__ import annotations

import json
import logging
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from companion.core.types import Rule
from companion.flightlog import read_flightlog
from companion.jsonsafe import json_safe
from ground.metrics import rule_counts, run_metrics, square_arena
from sitl_harness.errors import SimError
from sitl_harness.fullstack.launchers import DroneSlot
from sitl_harness.fullstack.processes import ChildExit
from sitl_harness.fullstack.report import NO_COMMAND, plot_report
from sitl_harness.fullstack.scenario import Scenario
from sitl_harness.fullstack.truthlog import read_truth, resample

__all__ = [
    "GRID_DT_S",
    "MAX_SAMPLE_AGE_S",
    "RunArrays",
    "daemon_arrays",
    "load_run_arrays",
    "write_outputs",
]

log = logging.getLogger(__name__)

#: estimates and commands older than this on the metrics grid count as missing
MAX_SAMPLE_AGE_S = 1.0
#: metrics grid step
GRID_DT_S = 0.05


def write_outputs(
    sc: Scenario,
    out_dir: Path,
    slots: Sequence[DroneSlot],
    ended_by: str,
    error: str | None,
    t0: float | None,
    t_end: float,
    exits: Sequence[ChildExit],
    timing_s: Mapping[str, float | None],
) -> tuple[dict[str, Any], dict[str, Path]]:
    """Write metrics.json (and report.png when it can be drawn) for a finished run.

    `t0`/`t_end` bound the metrics window on the recorder's monotonic clock (None: from the
    first truth). Returns the metrics written and the files made ({"metrics": ..., "report": ...}).
    """
    t_out = time.monotonic()
    nodes = [slot.name for slot in slots]
    files: dict[str, Path] = {}
    facts = _run_facts(sc, slots, ended_by, error, exits)
    metrics: dict[str, Any] = {}
    try:
        data = load_run_arrays(out_dir, nodes, t0, t_end)
    except SimError as exc:
        data = None
        facts["error"] = facts["error"] or str(exc)
    if data is not None:
        metrics = _flight_metrics(sc, data, nodes, facts)
        pairs = metrics["pairs"]
        try:  # the numbers are written even when the picture cannot be drawn
            files["report"] = plot_report(
                out_dir / "report.png", data.t_s, data.pos_ne_m, nodes, square_arena(sc.arena_m),
                sc.diameter_m, pairs, data.rules, metrics["collisions"],
                title=f"swarmlink sim: {sc.drones} {sc.autopilot} drones, "
                f"{sc.arena_m:g} m arena, {sc.radio}, seed {sc.seed}"
                f"{'' if sc.avoidance else ', NO avoidance'} ({ended_by})",
            )  # fmt: skip
        except ImportError as exc:
            facts["report_error"] = f"{exc}: install the plots with pip install 'swarmlink[sim]'"
        except Exception as exc:
            log.exception("drawing report.png failed")
            facts["report_error"] = repr(exc)
        for q in pairs:  # the series are in the picture, not in the JSON
            q.pop("range_err_m", None)
            q.pop("bearing_err_rad", None)
            q["rx_node"], q["tx_node"] = nodes[q["rx"]], nodes[q["tx"]]
    out = {**metrics, **facts}
    out["timing_s"] = {**timing_s, "outputs": time.monotonic() - t_out}
    path = out_dir / "metrics.json"
    path.write_text(json.dumps(json_safe(out), indent=2, allow_nan=False) + "\n", encoding="utf-8")
    files["metrics"] = path
    return out, files


def _run_facts(
    sc: Scenario,
    slots: Sequence[DroneSlot],
    ended_by: str,
    error: str | None,
    exits: Sequence[ChildExit],
) -> dict[str, Any]:
    """What a run was and how it ended, known even when nothing was recorded."""
    return {
        "ended_by": ended_by,
        "error": error,
        "drones": sc.drones,
        "nodes": [slot.name for slot in slots],
        "autopilot": sc.autopilot,
        "radio": sc.radio,
        "avoidance": sc.avoidance,
        "mavlink_signing": sc.signs_mavlink,
        "arena_m": sc.arena_m,
        "diameter_m": sc.diameter_m,
        "seed": sc.seed,
        "homes_ne_m": [list(s.home_ne_m) for s in slots],
        "processes": [
            {
                "name": e.name,
                "pid": e.pid,
                "returncode": e.returncode,
                "forced": e.forced,
                "cpu_s": e.cpu_s,
                "run_s": e.run_s,
            }
            for e in exits
        ],
    }


def _flight_metrics(
    sc: Scenario, data: RunArrays, nodes: list[str], facts: dict[str, Any]
) -> dict[str, Any]:
    """`run_metrics` of the recorded flight (pair series kept for the picture); adds to `facts`
    the distance each drone flew and the grid's time base."""
    metrics = run_metrics(
        data.t_s, data.pos_ne_m, data.yaw_rad, sc.diameter_m, square_arena(sc.arena_m),
        data.est_rel_body_m, data.est_valid, data.rules, with_series=True,
    )  # fmt: skip
    # count commands actually sent (the grid resamples them), with the shared function
    metrics["rule_counts"] = rule_counts(data.command_rules)
    for ev in metrics["collisions"]:
        ev["nodes"] = [nodes[k] for k in ev["pair"]]
    steps = np.linalg.norm(np.diff(data.pos_ne_m, axis=0), axis=-1)
    flown = steps.sum(axis=0).tolist()
    facts["distance_flown_m"] = dict(zip(nodes, flown, strict=True))
    facts["t0_monotonic_s"] = data.t0_monotonic_s
    facts["recorded_s"] = float(data.t_s[-1])
    return metrics


@dataclass(frozen=True)
class RunArrays:
    """A finished run's data on one time grid (t = 0 at `t0_monotonic_s`), for the metrics."""

    t0_monotonic_s: float
    t_s: np.ndarray  #: (T,)
    pos_ne_m: np.ndarray  #: (T, N, 2) truth
    yaw_rad: np.ndarray  #: (T, N) truth
    est_rel_body_m: np.ndarray  #: (T, N, N, 2) what drone i estimated of drone j
    est_valid: np.ndarray  #: (T, N, N)
    rules: np.ndarray  #: (T, N) Rule codes, NO_COMMAND before the first command
    command_rules: np.ndarray  #: (K,) rule code of every command sent inside the grid's window


def load_run_arrays(
    out_dir: Path,
    nodes: list[str],
    t_start_s: float | None = None,
    t_end_s: float | None = None,
    dt_s: float = GRID_DT_S,
) -> RunArrays:
    """Read a run's truth.mcap and droneN.mcap files back onto one grid (recorder clock).

    The grid spans [t_start_s, t_end_s] (default: wherever every node has truth). Raises
    SimError when there is not enough truth to build it.
    """
    truth_path = Path(out_dir) / "truth.mcap"
    tracks = read_truth(truth_path) if truth_path.exists() else {}
    missing = [n for n in nodes if n not in tracks or len(tracks[n].rx_t_s) < 2]
    if missing:
        raise SimError(f"no truth recorded for drone(s) {', '.join(missing)}")
    try:
        grid = resample(tracks, dt_s, nodes, t_start_s, t_end_s)
    except ValueError as exc:
        raise SimError(f"the truth tracks cannot be put on one grid: {exc}") from None
    if grid.t_s.size < 2:
        raise SimError("the run recorded less than two truth samples in its time window")
    est, valid, rules, commands = daemon_arrays(Path(out_dir), nodes, grid.t_s)
    return RunArrays(
        float(grid.t_s[0]), grid.t_s - grid.t_s[0], grid.pos_ne_m, grid.yaw_rad, est, valid, rules,
        commands,
    )  # fmt: skip


def daemon_arrays(
    out_dir: Path, nodes: list[str], grid_t_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each daemon's estimates and rules from its flight log `droneN.mcap`, held onto the grid.

    Returns est_rel_body_m (T, N, N, 2), est_valid (T, N, N) (an estimate counts for
    MAX_SAMPLE_AGE_S after it was logged), rules (T, N) (NO_COMMAND before a drone's first
    command) and the rule codes of every command sent within the grid's time span (K,).
    Flight-log times are the daemons' monotonic clocks, the recorder's clock too.
    """
    n, t = len(nodes), np.asarray(grid_t_s, dtype=float)
    est = np.zeros((t.size, n, n, 2))
    valid = np.zeros((t.size, n, n), dtype=bool)
    rules = np.full((t.size, n), NO_COMMAND, dtype=int)
    index = {int(node): k for k, node in enumerate(nodes)}
    sent: list[int] = []
    for i, node in enumerate(nodes):
        path = out_dir / f"drone{node}.mcap"
        if not path.exists():
            continue
        per_j: dict[int, list[tuple[float, float, float]]] = {}
        commands: list[tuple[float, int]] = []
        for rec in read_flightlog(path, {"/estimate", "/command"}):
            d = rec.data
            if rec.topic == "/estimate":
                j = index.get(int(d.get("sender_id", -1)))
                x, y = d.get("x_m"), d.get("y_m")
                if j is not None and j != i and x is not None and y is not None:
                    per_j.setdefault(j, []).append((float(d["t_s"]), float(x), float(y)))
            elif rec.topic == "/command":
                name = str(d.get("rule", "NONE")).upper()
                code = Rule[name].value if name in Rule.__members__ else Rule.NONE.value
                commands.append((float(d["t_s"]), code))
        for j, rows in per_j.items():
            arr = np.array(sorted(rows))
            k = np.searchsorted(arr[:, 0], t, side="right") - 1
            ok = (k >= 0) & (t - arr[np.maximum(k, 0), 0] <= MAX_SAMPLE_AGE_S)
            est[:, i, j] = arr[np.maximum(k, 0), 1:3]
            valid[:, i, j] = ok
        if commands:
            arr = np.array(sorted(commands))
            k = np.searchsorted(arr[:, 0], t, side="right") - 1
            rules[:, i] = np.where(k >= 0, arr[np.maximum(k, 0), 1], NO_COMMAND).astype(int)
            inside = (arr[:, 0] >= t[0]) & (arr[:, 0] <= t[-1])
            sent.extend(arr[inside, 1].astype(int).tolist())
    return est, valid, rules, np.asarray(sent, dtype=int)
