"""Campaigns on Dask: batches of runs as tasks on a cluster, results stored by the client.

`swarmlink campaign FILE --out DIR --scheduler tcp://HOST:8786` uses a running cluster (stock
`dask scheduler` and `dask worker tcp://HOST:8786` processes); `--cluster local:N` starts a
`LocalCluster` of N single-threaded worker processes. Every worker must import this same
swarmlink (the simulator's code decides the results).

- Each cell's missing runs are cut into **batches** worth about `TARGET_TASK_S` of work each (the
  simulator runs a batch in lock-step; a run's result does not depend on its batch). A batch's
  task key names the campaign, the cell and its seeds, so a resubmitted batch is the same task.
- At most `in_flight` tasks are submitted at a time (twice the cluster's worker threads); the
  next goes out as one finishes, so a campaign of 10^6 runs never holds 10^6 futures.
- Workers only simulate: they never open the store. The client writes each batch's runs to
  SQLite as its result arrives (one transaction per batch).
- A worker that dies takes its running tasks with it; the scheduler runs them elsewhere (the
  progress line counts them as retried). Nothing is stored twice: the client stores a batch
  once, when its result arrives, and a run's row has one primary key.
- Ctrl-C cancels every submitted task on the cluster; rows stored so far stay, complete, and a
  rerun (on the cluster or locally) simulates only the missing runs.
"""

from __future__ import annotations

import hashlib
import json
import math
import threading
from collections import Counter
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, replace
from typing import Any

from distributed import Client, LocalCluster, as_completed, get_worker

from sitl_harness.batch.campaign_file import CellTask
from sitl_harness.batch.simulator import simulate
from sitl_harness.errors import HarnessError

__all__ = [
    "TARGET_TASK_S",
    "ClusterError",
    "DaskRunner",
    "batch_key",
    "estimated_run_s",
    "open_client",
    "simulate_batch",
    "split_batches",
]

#: the work one task should carry (seconds on one core): long enough to hide what a task
#: costs the scheduler, short enough that a lost worker loses little and the load balances
TARGET_TASK_S = 2.0
#: CPU time measured on a 2-core x86 machine (December 2026): per 0.1 s tick, a batch costs about
#: TICK_S, plus RUN_TICK_S * team_size**2 per run in it (the lock-step batch is cheap per run:
#: cutting a cell into many small batches costs far more than it balances)
TICK_S, RUN_TICK_S = 3e-3, 0.05e-3
#: worker-event topic: a worker announces each batch it starts (the client counts repeats)
START_TOPIC = "swarmlink-batch-start"


class ClusterError(HarnessError):
    """The Dask cluster cannot be reached or started, or a batch failed on it."""


def estimated_run_s(task: CellTask, batch_size: int) -> float:
    """Upper bound of the seconds a batch of `batch_size` runs of `task`'s cell takes."""
    ticks = task.cell.sim.n_ticks
    return ticks * (TICK_S + RUN_TICK_S * batch_size * task.team_size**2)


def split_batches(task: CellTask, target_s: float = TARGET_TASK_S) -> list[CellTask]:
    """`task`'s runs cut into batches of about `target_s` of work each (at least one run)."""
    n = len(task.runs)
    if n == 0:
        return []
    ticks = task.cell.sim.n_ticks
    per_run = ticks * RUN_TICK_S * task.team_size**2
    size = max(1, int((target_s - ticks * TICK_S) / per_run)) if per_run > 0 else n
    n_batches = math.ceil(n / min(size, n))
    size = math.ceil(n / n_batches)  # even batches
    return [
        replace(task, runs=task.runs[i : i + size], seeds=task.seeds[i : i + size])
        for i in range(0, n, size)
    ]


def batch_key(campaign_digest: str, task: CellTask) -> str:
    """The Dask key of one batch: campaign, cell and the batch's seeds."""
    seeds = hashlib.sha256(json.dumps([task.runs, task.seeds]).encode()).hexdigest()[:16]
    variant = "".join(c if c.isalnum() or c in "._=-" else "_" for c in task.variant)
    return f"swarmlink-{campaign_digest[:12]}-{variant}-c{task.config}-m{task.team_size}-{seeds}"


def simulate_batch(task: CellTask) -> list[tuple[int, dict[str, Any]]]:
    """Worker side: simulate a batch; (run index, metrics) of each of its runs."""
    try:
        worker = get_worker()
    except ValueError:  # called outside a worker (tests, the local executor)
        worker = None
    if worker is not None:
        worker.log_event(START_TOPIC, {"key": worker.get_current_task()})
    metrics = simulate(task.cell, task.seeds)
    return list(zip(task.runs, metrics, strict=True))


def open_client(scheduler: str | None, local_workers: int | None) -> tuple[Client, Any]:
    """A Client of `scheduler` (tcp://HOST:PORT) or of a new LocalCluster of `local_workers`
    single-threaded processes; returns (client, cluster or None). Raises ClusterError."""
    try:
        if scheduler is not None:
            return Client(scheduler, timeout="10s"), None
        cluster = LocalCluster(
            n_workers=local_workers or 1,
            threads_per_worker=1,
            processes=True,
            dashboard_address=None,
            host="127.0.0.1",
        )
        return Client(cluster), cluster
    except (OSError, TimeoutError, RuntimeError) as exc:  # RuntimeError: a worker did not start
        where = scheduler or f"a LocalCluster of {local_workers} workers"
        raise ClusterError(f"cannot connect to {where}: {exc}") from exc


@dataclass
class ClusterStats:
    """What the progress line shows of the cluster."""

    workers: int = 0
    retried: int = 0


class DaskRunner:
    """Runs batches on a Dask client, a bounded number in flight; stores through `on_batch`."""

    def __init__(self, client: Client, campaign_digest: str, in_flight: int | None = None):
        self.client = client
        self.digest = campaign_digest
        self._in_flight = in_flight
        self._starts: Counter[str] = Counter()
        self._lock = threading.Lock()
        self.stats = ClusterStats()

    def _on_start(self, event: Any) -> None:
        _, msg = event
        with self._lock:
            self._starts[msg["key"]] += 1
            self.stats.retried = sum(n - 1 for n in self._starts.values() if n > 1)

    def workers(self) -> int:
        """Workers connected to the scheduler now."""
        return len(self.client.scheduler_info(n_workers=-1).get("workers", {}))

    def in_flight(self) -> int:
        if self._in_flight is not None:
            return self._in_flight
        threads = sum(self.client.nthreads().values())
        return max(2, 2 * threads)

    def run(
        self,
        batches: Sequence[CellTask],
        on_batch: Callable[[CellTask, list[tuple[int, dict[str, Any]]]], None],
        on_status: Callable[[ClusterStats], None] | None = None,
    ) -> None:
        """Simulate `batches`, calling `on_batch(batch, results)` in the caller's thread as each
        finishes. KeyboardInterrupt cancels every submitted task, then propagates."""
        self.client.subscribe_topic(START_TOPIC, self._on_start)
        todo: Iterator[CellTask] = iter(batches)
        by_key: dict[str, CellTask] = {}
        futures = as_completed(with_results=True)
        submitted = []

        def submit_next() -> bool:
            batch = next(todo, None)
            if batch is None:
                return False
            key = batch_key(self.digest, batch)
            by_key[key] = batch
            fut = self.client.submit(simulate_batch, batch, key=key, retries=0)
            submitted.append(fut)
            futures.add(fut)
            return True

        try:
            for _ in range(self.in_flight()):
                if not submit_next():
                    break
            self.stats.workers = self.workers()
            if on_status:
                on_status(self.stats)
            for fut, result in futures:
                on_batch(by_key.pop(fut.key), result)
                fut.release()
                submit_next()
                self.stats.workers = self.workers()
                if on_status:
                    on_status(self.stats)
        except (KeyboardInterrupt, HarnessError):
            self.client.cancel([f for f in submitted if not f.done()], force=True)
            raise
        except Exception as exc:  # a batch raised, or its workers kept dying (KilledWorker)
            self.client.cancel([f for f in submitted if not f.done()], force=True)
            raise ClusterError(describe_error(exc)) from exc
        finally:
            self.client.unsubscribe_topic(START_TOPIC)


def describe_error(exc: BaseException) -> str:
    """A batch's failure, as the user should read it."""
    return f"a batch failed on the cluster: {type(exc).__name__}: {exc}"
