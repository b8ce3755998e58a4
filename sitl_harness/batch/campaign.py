"""Monte-Carlo campaigns: run a campaign file's cells across worker processes, resumably.

`swarmlink campaign FILE --out DIR [--jobs J] [--variants a,b]` expands the file into cells
(variant, configuration, team size), runs each cell's runs as one batch
(`sitl_harness.batch.simulator`) across J processes, and stores one row per run in
`DIR/results.sqlite` the moment it finishes. With `--scheduler tcp://HOST:8786` (a running Dask
cluster) or `--cluster local:N` (a Dask LocalCluster) the runs go out in batches of Dask tasks
instead (`sitl_harness.batch.cluster`); a campaign may be resumed with any executor.
Run it again after a kill and only the missing runs are simulated. `swarmlink campaign report DIR`
writes the summary, tables and figures (`sitl_harness.batch.report`).

This module holds the execution, the progress line and the CLI. What a campaign file means
(schema, loading, seeds) is in `sitl_harness.batch.campaign_file`; the results database (one row per
run, resume) in `sitl_harness.batch.store`.
"""

from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import logging
import math
import multiprocessing as mp
import os
import queue as queue_mod
import signal
import sys
import time
import traceback
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

from sitl_harness.batch.campaign_file import Campaign, CellTask, load_campaign
from sitl_harness.batch.simulator import resolved
from sitl_harness.batch.store import RESULTS_FILE, ResultStore
from sitl_harness.errors import CampaignConfigError, HarnessError, ResultsError

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------ running


class Progress:
    """The campaign's progress on stderr: rich's progress bar on a terminal, a plain line every
    10 s when not (the same text the bar shows).

    The ETA is an upper bound from the work left: every run not finished yet is assumed to fly
    to its time limit, at the cost per simulated run-second measured so far (runs that collide
    early make it shrink faster than the bar fills).
    """

    def __init__(self, tasks: Sequence[CellTask], label: str, stream: Any = None) -> None:
        self.label = label
        self.total = sum(len(t.runs) for t in tasks)
        self.done = 0
        self.stream = stream or sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.t0 = time.monotonic()
        self._last_print = -math.inf
        self._duration = {t.key: t.cell.sim.duration_s for t in tasks}
        self._left = {t.key: len(t.runs) for t in tasks}  # runs not finished, per cell
        self._t = {t.key: 0.0 for t in tasks}  # simulated time reached, per cell
        self._finished_run_s = 0.0
        self.cluster: Any = None  #: cluster.ClusterStats when running on Dask
        self._bar: Any = None  #: (rich Progress, its task id) once shown on a terminal

    def status(self, cluster: Any) -> None:
        """The cluster's state changed (workers connected, tasks retried)."""
        self.cluster = cluster
        if self.done < self.total:  # the last run already showed the final line
            self._maybe_show()

    def tick(self, key: tuple[str, int, int], t_s: float) -> None:
        """A worker's cell has reached simulated time `t_s`."""
        self._t[key] = t_s
        self._maybe_show()

    def advance(self, key: tuple[str, int, int] | None = None, sim_time_s: float = 0.0) -> None:
        """One run finished after `sim_time_s` of simulated flight."""
        self.done += 1
        if key is not None:
            self._left[key] -= 1
            self._finished_run_s += sim_time_s
        self._maybe_show()

    def _maybe_show(self) -> None:
        now = time.monotonic()
        if self.done >= self.total or now - self._last_print >= (0.2 if self.tty else 10.0):
            self._last_print = now
            self._show(now)

    def eta_s(self, now: float) -> float:
        flown = self._finished_run_s + sum(self._left[k] * self._t[k] for k in self._left)
        left = sum(n * (self._duration[k] - self._t[k]) for k, n in self._left.items())
        return (now - self.t0) / flown * left if flown > 0 else math.inf

    def _show(self, now: float) -> None:
        elapsed = now - self.t0
        cluster = ""
        if self.cluster is not None:
            cluster = f"  {self.cluster.workers} workers, {self.cluster.retried} tasks retried"
        eta = f"ETA <= {_fmt_s(self.eta_s(now))}{cluster}"
        if self.tty:
            self._show_bar(eta)
            return
        frac = self.done / self.total if self.total else 1.0
        bar = "#" * int(30 * frac) + "." * (30 - int(30 * frac))
        text = (
            f"{self.label} [{bar}] {self.done}/{self.total} runs  {elapsed:5.0f} s elapsed  {eta}"
        )
        print(text, file=self.stream, flush=True)

    def _show_bar(self, eta: str) -> None:
        """The bar on a terminal (rich, redrawn in place); left on screen once every run is in."""
        if self._bar is None:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, TextColumn, TimeElapsedColumn
            from rich.progress import Progress as Bar

            console = Console(file=self.stream, force_terminal=True, highlight=False)
            bar = Bar(
                TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                TextColumn("runs"), TimeElapsedColumn(), TextColumn("{task.fields[eta]}"),
                console=console, auto_refresh=False, redirect_stdout=False, redirect_stderr=False,
            )  # fmt: skip
            self._bar = bar, bar.add_task(self.label, total=self.total, eta=eta)
            bar.start()
        bar, task = self._bar
        bar.update(task, completed=self.done, eta=eta)
        bar.refresh()
        if self.done >= self.total:
            self.close()

    def close(self) -> None:
        """Stop redrawing the bar (it stays on screen); plain lines need nothing."""
        if self._bar is not None:
            self._bar[0].stop()
            self._bar = None


def _fmt_s(s: float) -> str:
    if not math.isfinite(s):
        return "--"
    return f"{int(s // 60)}m{int(s % 60):02d}s"


_QUEUE: Any = None


def _init_worker(q: Any) -> None:
    """Worker start-up: keep the queue; die with the parent (a killed campaign leaves no
    orphans computing on)."""
    global _QUEUE
    _QUEUE = q
    if sys.platform.startswith("linux") and not isinstance(q, _LocalQueue):
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
        if os.getppid() == 1:  # the parent died before prctl took effect
            os._exit(1)


def _run_task(task: CellTask) -> None:
    """Worker: simulate one cell, reporting every run through the queue as it finishes."""
    from sitl_harness.batch.simulator import simulate

    try:
        simulate(
            task.cell,
            task.seeds,
            on_run_done=lambda i, m: _QUEUE.put(("run", task.key, task.runs[i], m)),
            on_tick=lambda t_s: _QUEUE.put(("tick", task.key, None, t_s)),
        )
        _QUEUE.put(("done", task.key, None, None))
    except BaseException:  # report, do not hang the parent
        _QUEUE.put(("error", task.key, None, traceback.format_exc()))


def _cost(task: CellTask) -> float:
    """Rough relative cost, to start the longest cells first."""
    roomy = task.cell.arena_side_m / task.cell.diameter_m
    return len(task.runs) * task.team_size**2 * (roomy if task.cell.avoidance else 1.0)


def run_campaign(
    campaign: Campaign,
    out_dir: str | Path,
    jobs: int = 1,
    quiet: bool = False,
    scheduler: str | None = None,
    cluster_workers: int | None = None,
    task_s: float | None = None,
) -> dict[str, Any]:
    """Simulate every run missing from `out_dir`; returns {"simulated", "skipped", "wall_s"}.

    Local worker processes (`jobs`) by default; on Dask with `scheduler` (a running scheduler's
    address) or `cluster_workers` (a LocalCluster of that many processes), in batches of about
    `task_s` seconds of work per task (default `cluster.TARGET_TASK_S`).
    """
    store = ResultStore(out_dir)
    t0 = time.monotonic()
    progress: Progress | None = None
    try:
        store.set_meta("campaign_file", str(campaign.path))
        store.set_meta("campaign", campaign.spec.model_dump())
        store.set_meta("sweeps", campaign.sweep_meta())
        todo: list[tuple[CellTask, str]] = []
        skipped = 0
        for task in campaign.tasks:
            params_json = json.dumps(resolved(task.cell), sort_keys=True)
            store.check_params(task, params_json)
            done = store.done_runs(task.key)
            missing = [i for i, r in enumerate(task.runs) if r not in done]
            skipped += len(task.runs) - len(missing)
            if missing:
                sub = dataclasses.replace(
                    task,
                    runs=tuple(task.runs[i] for i in missing),
                    seeds=tuple(task.seeds[i] for i in missing),
                )
                todo.append((sub, params_json))
        todo.sort(key=lambda tp: -_cost(tp[0]))
        total = sum(len(t.runs) for t, _ in todo)
        by_key = {t.key: (t, p) for t, p in todo}
        progress = None if quiet else Progress([t for t, _ in todo], campaign.spec.campaign.name)
        on_dask = scheduler is not None or cluster_workers is not None
        if on_dask:
            where = scheduler or f"a Dask LocalCluster of {cluster_workers} process(es)"
        else:
            where = f"{jobs} process(es)"
        if not quiet:
            print(
                f"campaign {campaign.spec.campaign.name}: {total} runs to simulate in "
                f"{len(todo)} cells ({skipped} already in {store.dir / RESULTS_FILE}), on {where}",
                file=sys.stderr,
            )
        if todo and on_dask:
            _execute_dask(
                campaign, todo, by_key, store, progress, scheduler, cluster_workers, task_s
            )
        elif todo:
            _execute(todo, by_key, store, progress, jobs)
        return {"simulated": total, "skipped": skipped, "wall_s": time.monotonic() - t0}
    finally:
        if progress is not None:
            progress.close()
        store.close()


def _execute(
    todo: list[tuple[CellTask, str]],
    by_key: dict[tuple[str, int, int], tuple[CellTask, str]],
    store: ResultStore,
    progress: Progress | None,
    jobs: int,
) -> None:
    n_jobs = max(1, min(jobs, len(todo)))
    if n_jobs == 1:  # in-process: no pickling, same code path for the results
        _init_worker(_LocalQueue(store, by_key, progress))
        for task, _ in todo:
            _run_task(task)
            _QUEUE.raise_errors()
        return
    ctx = mp.get_context("spawn")
    q = ctx.Queue()
    pool = ctx.Pool(n_jobs, initializer=_init_worker, initargs=(q,))
    try:
        for task, _ in todo:
            pool.apply_async(_run_task, (task,))
        pool.close()
        pending = len(todo)
        while pending:
            try:
                kind, key, run, payload = q.get(timeout=1.0)
            except queue_mod.Empty:
                continue
            if kind == "run":
                task, params_json = by_key[key]
                store.add(task, run, params_json, payload)
                if progress:
                    progress.advance(key, payload["sim_time_s"])
            elif kind == "tick":
                if progress:
                    progress.tick(key, payload)
            elif kind == "done":
                pending -= 1
            else:
                raise RuntimeError(f"cell {key} failed in a worker:\n{payload}")
        pool.join()
    finally:
        pool.terminate()


def campaign_digest(campaign: Campaign) -> str:
    """A digest of the campaign's meaning (its validated file), naming its Dask tasks."""
    text = json.dumps(campaign.spec.model_dump(), sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()


def _execute_dask(
    campaign: Campaign,
    todo: list[tuple[CellTask, str]],
    by_key: dict[tuple[str, int, int], tuple[CellTask, str]],
    store: ResultStore,
    progress: Progress | None,
    scheduler: str | None,
    cluster_workers: int | None,
    task_s: float | None,
) -> None:
    from sitl_harness.batch import cluster  # dask only when asked for

    target_s = cluster.TARGET_TASK_S if task_s is None else task_s
    batches = [b for task, _ in todo for b in cluster.split_batches(task, target_s)]
    client, local = cluster.open_client(scheduler, cluster_workers)
    try:
        runner = cluster.DaskRunner(client, campaign_digest(campaign))

        def on_batch(batch: CellTask, results: list[tuple[int, dict[str, Any]]]) -> None:
            task, params_json = by_key[batch.key]
            for run, metrics in results:
                store.add(task, run, params_json, metrics)
                if progress:
                    progress.advance(batch.key, metrics["sim_time_s"])

        runner.run(batches, on_batch, progress.status if progress else None)
    finally:
        client.close()
        if local is not None:
            local.close()


class _LocalQueue:
    """The in-process stand-in for the worker queue: stores rows straight away."""

    def __init__(self, store: ResultStore, by_key: dict, progress: Progress | None) -> None:
        self.store, self.by_key, self.progress = store, by_key, progress
        self.error: str | None = None

    def put(self, item: tuple[str, Any, Any, Any]) -> None:
        kind, key, run, payload = item
        if kind == "run":
            task, params_json = self.by_key[key]
            self.store.add(task, run, params_json, payload)
            if self.progress:
                self.progress.advance(key, payload["sim_time_s"])
        elif kind == "tick":
            if self.progress:
                self.progress.tick(key, payload)
        elif kind == "error":
            self.error = f"cell {key} failed:\n{payload}"

    def raise_errors(self) -> None:
        if self.error:
            raise RuntimeError(self.error)


# ---------------------------------------------------------------------------------------- CLI


def configure(parser: argparse.ArgumentParser) -> None:
    """`swarmlink campaign [run] FILE --out DIR [--jobs J] [--variants a,b]` and `report DIR`."""
    sub = parser.add_subparsers(dest="action", metavar="{run,report}")
    run_p = sub.add_parser("run", help="run (or resume) a campaign file (the default action)")
    run_p.add_argument("file", type=Path, help="campaign TOML, e.g. configs/campaigns/paper.toml")
    run_p.add_argument("--out", type=Path, required=True, help="results directory")
    run_p.add_argument("--jobs", type=int, default=mp.cpu_count(), help="worker processes")
    where = run_p.add_mutually_exclusive_group()
    where.add_argument(
        "--scheduler", metavar="tcp://HOST:8786", help="run on this running Dask scheduler"
    )
    where.add_argument(
        "--cluster", metavar="local:N", help="run on a Dask LocalCluster of N worker processes"
    )
    run_p.add_argument(
        "--task-seconds", type=float, default=None, metavar="S",
        help="on Dask: seconds of work per task (default 2; 0.5-5 is sensible)",
    )  # fmt: skip
    run_p.add_argument("--variants", default=None, help="comma-separated subset of variants")
    run_p.add_argument("--report", action="store_true", help="write the report when done")
    rep_p = sub.add_parser("report", help="summary.json, tables and figures of a results dir")
    rep_p.add_argument("dir", type=Path, help="results directory of a campaign")
    rep_p.add_argument("--no-figures", action="store_true", help="skip the PNG figures")
    rep_p.add_argument(
        "--pcrb", type=int, default=0, metavar="N",
        help="localization RMSE over the PCRB from the first N runs of every cell (re-simulated)",
    )  # fmt: skip
    rep_p.add_argument(
        "--pcrb-seconds", type=float, default=60.0, metavar="S",
        help="fly the first S seconds of those runs [60]",
    )  # fmt: skip
    rep_p.add_argument(
        "--pcrb-after", type=float, default=20.0, metavar="S",
        help="compare after S seconds (converged) [20]",
    )  # fmt: skip

    original = parser.parse_known_args

    def parse_known_args(args: Iterable[str] | None = None, namespace: Any = None) -> Any:
        argv = list(sys.argv[1:] if args is None else args)
        if argv and argv[0] not in ("run", "report", "-h", "--help"):
            argv = ["run", *argv]  # `swarmlink campaign FILE ...` means `run FILE ...`
        return original(argv, namespace)

    parser.parse_known_args = parse_known_args  # type: ignore[method-assign]


def run(args: argparse.Namespace) -> int:
    """Entry point of `swarmlink campaign`; exit code 2 for a bad file or directory."""
    from sitl_harness.batch import report

    try:
        if args.action == "report":
            if args.pcrb < 0 or not 0 <= args.pcrb_after < args.pcrb_seconds:
                print("need --pcrb >= 0 and 0 <= --pcrb-after < --pcrb-seconds", file=sys.stderr)
                return 2
            report.write_report(
                args.dir, figures=not args.no_figures, pcrb_runs=args.pcrb,
                pcrb_seconds=args.pcrb_seconds, pcrb_after_s=args.pcrb_after,
            )  # fmt: skip
            return 0
        if args.action != "run":
            print("usage: swarmlink campaign [run] FILE --out DIR | report DIR", file=sys.stderr)
            return 2
        if args.jobs < 1:
            print("--jobs must be >= 1", file=sys.stderr)
            return 2
        cluster_workers = None
        if args.cluster is not None:
            kind, _, count = args.cluster.partition(":")
            if kind != "local" or not count.isdigit() or int(count) < 1:
                print(f"--cluster {args.cluster!r}: use local:N, e.g. local:4", file=sys.stderr)
                return 2
            cluster_workers = int(count)
        variants = args.variants.split(",") if args.variants else None
        campaign = load_campaign(args.file, variants)
        res = run_campaign(
            campaign, args.out, jobs=args.jobs, scheduler=args.scheduler,
            cluster_workers=cluster_workers, task_s=args.task_seconds,
        )  # fmt: skip
        print(
            f"{res['simulated']} runs simulated, {res['skipped']} already done, "
            f"{res['wall_s']:.1f} s; results in {args.out / RESULTS_FILE}"
        )
        if args.report:
            report.write_report(args.out)
        return 0
    except (CampaignConfigError, ResultsError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    except HarnessError as exc:  # the cluster cannot be reached, a batch failed on it
        print(f"error: {exc}", file=sys.stderr)
        return 1
