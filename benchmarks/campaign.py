"""Speed of the batch simulator on the paper campaign; prints one JSON object.

The slice: every avoidance cell of configs/campaigns/paper.toml (12 configurations x {2, 3}
MAVs x 100 runs), flown for the first `--slice-s` simulated seconds with `--jobs` processes,
exactly as `swarmlink campaign` runs them. From it:

- `drone_seconds_per_wall_second`: simulated drone-seconds per wall-clock second of the slice;
- `projected_paper_campaign_s`: the wall time of the whole avoidance campaign (500 s runs),
  projected pessimistically: every run still flying at the end of the slice is assumed to fly
  the full 500 s, at the per-run cost measured in the slice;
- `projected_paper_campaign_cpu_s` / `projected_on_idle_cores_s`: the same projection in CPU
  seconds (the worker processes' own time, robust on a shared, loaded machine), and divided by
  the number of jobs: the wall time on otherwise idle cores;
- `brain_share`: the share of one cell's CPU time spent inside the Brain (BatchBrain.step),
  measured in-process on configuration 11 with 3 MAVs: the rest is the world (channel,
  dynamics, noise, recording, metrics).
- `backend`: the core's path (compiled numba kernels or numpy); unless `--no-numpy`, the same
  slice is run again on the numpy reference (`SWARMLINK_NO_NUMBA=1` in the workers) and
  `numpy` holds its figures, `compiled_vs_numpy_cpu` the CPU ratio, and `identical_rows` how
  many result rows (every column but the finish time) are bit-identical between the two.

    .venv/bin/python benchmarks/campaign.py [--slice-s 10] [--jobs 2]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import resource
import tempfile
import time
from pathlib import Path

from companion.core import compiled
from sitl_harness.batch import simulator as batch
from sitl_harness.batch.campaign import run_campaign
from sitl_harness.batch.campaign_file import load_campaign
from sitl_harness.batch.store import ResultStore

PAPER = Path(__file__).resolve().parents[1] / "configs" / "campaigns" / "paper.toml"


class _TimedBrain(batch.BrainDecider):
    spent_s = 0.0

    def step(self, *args, **kwargs):  # type: ignore[no-untyped-def]
        t0 = time.process_time()
        try:
            return super().step(*args, **kwargs)
        finally:
            _TimedBrain.spent_s += time.process_time() - t0


def _brain_share(campaign, slice_s: float) -> float:
    task = next(t for t in campaign.tasks if t.config == 11 and t.team_size == 3)
    cell = dataclasses.replace(
        task.cell, sim=dataclasses.replace(task.cell.sim, duration_s=slice_s)
    )
    _TimedBrain.spent_s = 0.0
    t0 = time.process_time()
    batch.simulate(cell, task.seeds, decider_factory=_TimedBrain)
    return _TimedBrain.spent_s / (time.process_time() - t0)


def _cpu_s() -> float:
    """CPU time of this process and its finished children (the campaign's worker processes)."""
    own, kids = (
        resource.getrusage(resource.RUSAGE_SELF),
        resource.getrusage(resource.RUSAGE_CHILDREN),
    )
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def _run_slice(sliced, jobs: int, numpy: bool) -> tuple[float, float, list]:
    """Wall and CPU seconds of the slice and its result rows (numpy: the reference path)."""
    old = os.environ.get(compiled.NO_NUMBA_ENV)
    if numpy:
        os.environ[compiled.NO_NUMBA_ENV] = "1"  # the spawned workers take the numpy path
    try:
        with tempfile.TemporaryDirectory() as tmp:
            t0, cpu0 = time.monotonic(), _cpu_s()
            run_campaign(sliced, tmp, jobs=jobs, quiet=True)
            wall_s, cpu_s = time.monotonic() - t0, _cpu_s() - cpu0
            store = ResultStore(tmp, create=False)
            rows = store.rows()
            store.close()
    finally:
        if old is None:
            os.environ.pop(compiled.NO_NUMBA_ENV, None)
        else:
            os.environ[compiled.NO_NUMBA_ENV] = old
    return wall_s, cpu_s, rows


def _key(row) -> tuple:
    return tuple(row[k] for k in ("variant", "config", "team_size", "run"))


def _same(a, b) -> bool:
    return all(a[k] == b[k] for k in a.keys() if k != "finished_utc")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--slice-s", type=float, default=10.0, help="simulated seconds per run")
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--no-numpy", action="store_true", help="skip the numpy reference run")
    args = ap.parse_args()

    full = load_campaign(PAPER, ["avoidance"])
    duration_s = full.tasks[0].cell.sim.duration_s
    sliced = dataclasses.replace(
        full,
        tasks=tuple(
            dataclasses.replace(
                t,
                cell=dataclasses.replace(
                    t.cell, sim=dataclasses.replace(t.cell.sim, duration_s=args.slice_s)
                ),
            )
            for t in full.tasks
        ),
    )
    wall_s, cpu_s, rows = _run_slice(sliced, args.jobs, numpy=False)
    drone_s = sum(json.loads(r["metrics"])["sim_time_s"] * r["team_size"] for r in rows)
    run_s = sum(json.loads(r["metrics"])["sim_time_s"] for r in rows)
    alive = sum(1 for r in rows if not r["collided"])
    # pessimistic: survivors fly to the end at the slice's mean cost per simulated run-second
    cost_per_run_s = wall_s / run_s
    projected_s = wall_s + alive * (duration_s - args.slice_s) * cost_per_run_s
    projected_cpu_s = cpu_s + alive * (duration_s - args.slice_s) * cpu_s / run_s
    out = {
        "backend": "compiled" if compiled.enabled() else "numpy",
        "drone_seconds_per_wall_second": round(drone_s / wall_s, 1),
        "projected_paper_campaign_s": round(projected_s, 1),
        "slice_wall_s": round(wall_s, 2),
        "slice_cpu_s": round(cpu_s, 2),
        "projected_paper_campaign_cpu_s": round(projected_cpu_s, 1),
        "projected_on_idle_cores_s": round(projected_cpu_s / args.jobs, 1),
    }
    if not args.no_numpy:
        np_wall, np_cpu, np_rows = _run_slice(sliced, args.jobs, numpy=True)
        ref = {_key(r): r for r in np_rows}
        out["numpy"] = {
            "slice_wall_s": round(np_wall, 2),
            "slice_cpu_s": round(np_cpu, 2),
            "projected_paper_campaign_cpu_s": round(
                np_cpu + alive * (duration_s - args.slice_s) * np_cpu / run_s, 1
            ),
        }
        out["compiled_vs_numpy_cpu"] = round(np_cpu / cpu_s, 2)
        out["identical_rows"] = f"{sum(_same(r, ref[_key(r)]) for r in rows)} of {len(rows)}"
    _brain_share(full, 0.5)  # load (or compile) the kernels in this process outside the share
    with compiled.use_numpy():
        out["numpy_brain_share"] = round(_brain_share(full, args.slice_s), 3)
    print(
        json.dumps(
            out
            | {
                "load_average_1min": round(os.getloadavg()[0], 1),
                "slice_sim_s": args.slice_s,
                "slice_runs": len(rows),
                "runs_flying_after_slice": alive,
                "jobs": args.jobs,
                "brain_share": round(_brain_share(full, args.slice_s), 3),
            }
        )
    )


if __name__ == "__main__":
    main()
