"""Campaigns on Dask, with real clusters: a LocalCluster, and a `dask scheduler` with two
`dask worker` processes on loopback started here (one SIGKILLed mid-campaign; the client killed
mid-campaign and the campaign resumed by another executor)."""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

pytest.importorskip("distributed")

from sitl_harness.batch.campaign import run_campaign  # noqa: E402
from sitl_harness.batch.campaign_file import load_campaign  # noqa: E402
from sitl_harness.batch.cluster import batch_key, split_batches  # noqa: E402

ROOT = Path(__file__).resolve().parents[3]
TINY = ROOT / "configs" / "campaigns" / "tiny.toml"
#: the tiny campaign with more runs: enough batches to kill something in the middle
LONGER = {"runs = 4": "runs = 6"}


def _rows(out: Path) -> list[tuple]:
    """Every stored run, all columns but the wall-clock time it was stored."""
    path = out / "results.sqlite"
    if not path.exists():
        return []
    with sqlite3.connect(path) as db:
        try:
            cols = [r[1] for r in db.execute("PRAGMA table_info(runs)") if r[1] != "finished_utc"]
            return db.execute(
                f"SELECT {', '.join(cols)} FROM runs ORDER BY variant, config, team_size, run"
            ).fetchall()
        except sqlite3.OperationalError:  # the store is still being created
            return []


def _longer(tmp_path: Path) -> Path:
    text = TINY.read_text()
    for a, b in LONGER.items():
        assert a in text
        text = text.replace(a, b)
    path = tmp_path / "longer.toml"
    path.write_text(text)
    return path


@pytest.fixture(scope="module")
def longer_reference(tmp_path_factory):
    """The longer campaign run uninterrupted in this process (local executor): its rows."""
    d = tmp_path_factory.mktemp("reference")
    run_campaign(load_campaign(_longer(d)), d / "out", jobs=1, quiet=True)
    return _rows(d / "out")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class DaskProcesses:
    """A `dask scheduler` and `dask worker`s on 127.0.0.1, as separate processes (PIDs kept)."""

    def __init__(self, log_dir: Path) -> None:
        self.port = _free_port()
        self.address = f"tcp://127.0.0.1:{self.port}"
        self.log_dir = log_dir
        self.procs: dict[str, subprocess.Popen] = {}

    def _start(self, name: str, *args: str) -> subprocess.Popen:
        log = (self.log_dir / f"{name}.log").open("wb")
        proc = subprocess.Popen(
            [sys.executable, "-m", "dask", *args], stdout=log, stderr=subprocess.STDOUT,
            cwd=ROOT, env=dict(os.environ), start_new_session=True,
        )  # fmt: skip
        log.close()
        self.procs[name] = proc
        return proc

    def start(self, n_workers: int) -> None:
        self._start(
            "scheduler", "scheduler", "--host", "127.0.0.1", "--port", str(self.port),
            "--no-dashboard",
        )  # fmt: skip
        for i in range(n_workers):
            self._start(
                f"worker{i}", "worker", self.address, "--nthreads", "1", "--no-nanny",
                "--no-dashboard", "--host", "127.0.0.1", "--name", f"w{i}",
            )  # fmt: skip
        from distributed import Client

        with Client(self.address, timeout="30s") as client:
            client.wait_for_workers(n_workers, timeout=60)

    def kill(self, name: str) -> None:
        proc = self.procs[name]
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)

    def stop(self) -> None:
        for proc in reversed(list(self.procs.values())):
            if proc.poll() is None:
                proc.terminate()
        for proc in self.procs.values():
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()


@pytest.fixture
def dask_cluster(tmp_path):
    procs = DaskProcesses(tmp_path)
    try:
        procs.start(2)
        yield procs
    finally:
        procs.stop()


def _campaign_process(campaign: Path, out: Path, log: Path, *options: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "swarmlink", "campaign", str(campaign), "--out", str(out)]
    with log.open("wb") as fh:
        return subprocess.Popen([*cmd, *options], cwd=ROOT, stdout=fh, stderr=subprocess.STDOUT)


def _wait_rows(out: Path, n: int, proc: subprocess.Popen, log: Path, timeout_s: float = 60) -> None:
    deadline = time.monotonic() + timeout_s
    while len(_rows(out)) < n:
        assert proc.poll() is None, log.read_text()
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.05)


_KEYS = """
import json, sys
from sitl_harness.batch.campaign_file import load_campaign
from sitl_harness.batch.cluster import batch_key, split_batches
campaign = load_campaign(sys.argv[1])
print(json.dumps([[batch_key("abc", b) for b in split_batches(t, target_s=0.2)]
                  for t in campaign.tasks]))
"""


def test_batches_cover_each_cell_once_with_stable_keys():
    campaign = load_campaign(TINY)
    keys = []
    for task in campaign.tasks:
        batches = split_batches(task, target_s=0.2)
        assert sum((b.runs for b in batches), ()) == task.runs
        assert sum((b.seeds for b in batches), ()) == task.seeds
        keys.append([batch_key("abc", b) for b in batches])
        assert len(set(keys[-1])) == len(keys[-1])
    assert len(split_batches(campaign.tasks[0], target_s=100.0)) == 1
    # stable: another process, with other string hashes, names every batch the same
    seed = "2" if os.environ.get("PYTHONHASHSEED") == "1" else "1"
    other = subprocess.run(
        [sys.executable, "-c", _KEYS, str(TINY)], cwd=ROOT, capture_output=True, text=True,
        env={**os.environ, "PYTHONHASHSEED": seed}, check=True,
    )  # fmt: skip
    assert json.loads(other.stdout) == keys


def test_local_cluster_results_equal_a_local_run_row_for_row(tmp_path):
    campaign = load_campaign(TINY)
    run_campaign(campaign, tmp_path / "local", jobs=1, quiet=True)
    res = run_campaign(campaign, tmp_path / "dask", cluster_workers=2, quiet=True, task_s=0.3)
    assert res["simulated"] == 20
    local = _rows(tmp_path / "local")
    assert len(local) == 20 and _rows(tmp_path / "dask") == local


def test_a_killed_worker_loses_nothing(tmp_path, dask_cluster, longer_reference):
    campaign, out, log = _longer(tmp_path), tmp_path / "out", tmp_path / "campaign.log"
    proc = _campaign_process(
        campaign, out, log, "--scheduler", dask_cluster.address, "--task-seconds", "0.3"
    )
    try:
        _wait_rows(out, 3, proc, log)
        dask_cluster.kill("worker0")  # busy: more tasks are in flight than there are workers
        assert proc.wait(timeout=120) == 0, log.read_text()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    rows = _rows(out)
    assert len(rows) == len(longer_reference) == 30
    assert rows == longer_reference  # nothing lost, nothing twice, same numbers
    assert "tasks retried" in log.read_text()


def test_killed_client_resumes_with_another_executor_running_only_the_missing_runs(
    tmp_path, dask_cluster, longer_reference
):
    campaign, out, log = _longer(tmp_path), tmp_path / "out", tmp_path / "campaign.log"
    proc = _campaign_process(
        campaign, out, log, "--scheduler", dask_cluster.address, "--task-seconds", "0.3"
    )
    try:
        _wait_rows(out, 3, proc, log)
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    stored = len(_rows(out))
    assert 3 <= stored < 30
    res = run_campaign(load_campaign(campaign), out, jobs=1, quiet=True)  # local processes
    assert res["skipped"] == stored and res["simulated"] == 30 - stored
    assert _rows(out) == longer_reference
    # and back on the cluster: nothing left to do
    again = run_campaign(load_campaign(campaign), out, scheduler=dask_cluster.address, quiet=True)
    assert again["simulated"] == 0 and again["skipped"] == 30
