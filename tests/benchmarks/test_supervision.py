"""A benchmark killed mid-run (SIGTERM as `timeout` sends, or SIGKILL) leaves no child running.

`benchmarks/daemon_latency.py` starts `swarmlink vehicle` and `swarmlink fly`; once both run,
the benchmark is signalled and every process it started must be gone soon after (by PID).
"""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from sitl_harness.fullstack.processes import pid_alive, supervised_popen
from tests.conftest import wait_until

ROOT = Path(__file__).resolve().parents[2]


def descendants(pid: int) -> set[int]:
    """Every live process below `pid` (children, their children, ...), from /proc."""
    found: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            tasks = os.listdir(f"/proc/{p}/task")
        except FileNotFoundError:
            continue
        for tid in tasks:
            try:
                kids = Path(f"/proc/{p}/task/{tid}/children").read_text().split()
            except FileNotFoundError:
                continue
            for k in map(int, kids):
                if k not in found:
                    found.add(k)
                    todo.append(k)
    return found


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except FileNotFoundError:
        return ""


@pytest.mark.parametrize("sig", [signal.SIGTERM, signal.SIGKILL], ids=["sigterm", "sigkill"])
def test_a_killed_benchmark_leaves_no_child(tmp_path, sig):
    log = (tmp_path / "bench.log").open("wb")
    bench = supervised_popen(
        [sys.executable, str(ROOT / "benchmarks" / "daemon_latency.py"), "--quick"],
        cwd=ROOT,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    started: set[int] = set()
    try:

        def both_running() -> bool:
            started.update(descendants(bench.pid))
            names = [_cmdline(p) for p in started]
            return any(" vehicle " in n for n in names) and any(" fly " in n for n in names)

        wait_until(
            both_running,
            60.0,
            "the benchmark to start its vehicle and daemon",
            alive=lambda: bench.poll() is None,
            detail=lambda: (tmp_path / "bench.log").read_text()[-2000:],
        )
        bench.send_signal(sig)
        bench.wait(timeout=60)
        left = lambda: [p for p in started if pid_alive(p)]  # noqa: E731
        wait_until(lambda: not left(), 30.0, "the benchmark's children to end", detail=left)
    finally:
        if bench.poll() is None:
            bench.kill()
            bench.wait()
        log.close()
        for pid in started:
            if pid_alive(pid):
                os.kill(pid, signal.SIGKILL)
