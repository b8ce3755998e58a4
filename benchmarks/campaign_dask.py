"""What running a campaign on Dask costs and gains on this machine.

Runs the same campaign (configs/campaigns/tiny.toml with `--runs` runs per cell) into fresh
directories with each executor and reports runs per second, wall time including each executor's
start-up (process pool spawn, LocalCluster start):

- `local_processes`: the default executor, `--jobs W` worker processes;
- `local_cluster_W`: a Dask LocalCluster of W single-threaded worker processes, and of 1;
- `dask_overhead`: local_cluster_W wall / local_processes wall - 1 (target <= 0.10), and
  `dask_overhead_after_startup` with the LocalCluster's start-up and shutdown
  (`cluster_startup_s`, measured on its own) taken out: what a long campaign pays;
- `scaling_efficiency`: runs/s with W workers / (W x runs/s with 1);
- `per_task_overhead_ms`: a LocalCluster's round trip per no-op task, submitted in the same
  bounded window the campaign uses (what a batch of runs must outweigh).

Every executor must store the same rows (checked: `rows_equal`). The 1-minute load average is
recorded before and after: on a shared machine the numbers move with it. Prints one JSON object.

    .venv/bin/python benchmarks/campaign_dask.py [--runs 24] [--workers 2] [--tasks 300]
"""

from __future__ import annotations

import argparse
import json
import os
import sqlite3
import sys
import tempfile
import time
from pathlib import Path

from sitl_harness.batch.campaign import run_campaign
from sitl_harness.batch.campaign_file import load_campaign

ROOT = Path(__file__).resolve().parents[1]
TINY = ROOT / "configs" / "campaigns" / "tiny.toml"


def _rows(out: Path) -> list[tuple]:
    with sqlite3.connect(out / "results.sqlite") as db:
        cols = [r[1] for r in db.execute("PRAGMA table_info(runs)") if r[1] != "finished_utc"]
        return db.execute(
            f"SELECT {', '.join(cols)} FROM runs ORDER BY variant, config, team_size, run"
        ).fetchall()


def _timed(campaign_path: Path, out: Path, **executor: object) -> tuple[float, list[tuple]]:
    t0 = time.perf_counter()
    res = run_campaign(load_campaign(campaign_path), out, quiet=True, **executor)  # type: ignore[arg-type]
    wall = time.perf_counter() - t0
    assert res["skipped"] == 0, res
    return wall, _rows(out)


def cluster_startup_s(workers: int) -> float:
    """Seconds to start a LocalCluster of `workers` processes, connect, and close it again."""
    from distributed import Client, LocalCluster

    t0 = time.perf_counter()
    with LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
        host="127.0.0.1",
    ) as cluster, Client(cluster) as client:  # fmt: skip
        client.submit(int, 0).result()
    return time.perf_counter() - t0


def per_task_overhead_ms(n_tasks: int, workers: int) -> float:
    """Round trip per no-op task on a LocalCluster, `2 x workers` tasks in flight."""
    from distributed import Client, LocalCluster, as_completed

    with LocalCluster(
        n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None,
        host="127.0.0.1",
    ) as cluster, Client(cluster) as client:  # fmt: skip
        client.submit(int, 0).result()  # warm
        t0 = time.perf_counter()
        window = as_completed()
        sent = 0
        for _ in range(min(2 * workers, n_tasks)):
            window.add(client.submit(int, sent, pure=False))
            sent += 1
        for _ in window:
            if sent < n_tasks:
                window.add(client.submit(int, sent, pure=False))
                sent += 1
        return (time.perf_counter() - t0) / n_tasks * 1000.0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=24, help="runs per cell of the tiny campaign")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--tasks", type=int, default=300, help="no-op tasks for the overhead")
    args = parser.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="campaign_dask-"))
    campaign = tmp / "campaign.toml"
    campaign.write_text(TINY.read_text().replace("runs = 4", f"runs = {args.runs}"))
    n_runs = load_campaign(campaign).n_runs
    load_before = os.getloadavg()[0]
    w = args.workers
    print(f"{n_runs} runs per executor in {tmp}", file=sys.stderr)
    local_s, rows = _timed(campaign, tmp / "local", jobs=w)
    print(f"local processes: {local_s:.1f} s", file=sys.stderr)
    cluster_s, rows_w = _timed(campaign, tmp / "cluster_w", cluster_workers=w)
    print(f"LocalCluster of {w}: {cluster_s:.1f} s", file=sys.stderr)
    one_s, rows_1 = _timed(campaign, tmp / "cluster_1", cluster_workers=1)
    print(f"LocalCluster of 1: {one_s:.1f} s", file=sys.stderr)
    overhead_ms = per_task_overhead_ms(args.tasks, w)
    startup_w, startup_1 = cluster_startup_s(w), cluster_startup_s(1)
    out = {
        "runs": n_runs,
        "workers": w,
        "cpu_count": os.cpu_count(),
        "local_processes_runs_per_s": n_runs / local_s,
        f"local_cluster_{w}_runs_per_s": n_runs / cluster_s,
        "local_cluster_1_runs_per_s": n_runs / one_s,
        "dask_overhead": cluster_s / local_s - 1.0,
        f"cluster_startup_s_{w}_workers": startup_w,
        "cluster_startup_s_1_worker": startup_1,
        "dask_overhead_after_startup": (cluster_s - startup_w) / local_s - 1.0,
        "scaling_efficiency": (n_runs / cluster_s) / (w * n_runs / one_s),
        "scaling_efficiency_after_startup": ((one_s - startup_1) / (cluster_s - startup_w)) / w,
        "per_task_overhead_ms": overhead_ms,
        "rows_equal": rows == rows_w == rows_1,
        "load_avg_1min_before": load_before,
        "load_avg_1min_after": os.getloadavg()[0],
    }
    print(json.dumps(out, indent=2))
    return 0 if out["rows_equal"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
