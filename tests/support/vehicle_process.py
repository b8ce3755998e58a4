"""Test helper: run `swarmlink vehicle` as a real child process, wait for it, always clean up."""

from __future__ import annotations

import contextlib
import os
import queue
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

from sitl_harness.fullstack.processes import supervised_popen

ROOT = Path(__file__).resolve().parents[2]


@dataclass
class VehicleProcess:
    """A running vehicle: its Popen and every line it printed so far."""

    popen: subprocess.Popen[str]
    lines: list[str] = field(default_factory=list)
    _q: queue.Queue[str] = field(default_factory=queue.Queue)

    def wait_for_line(self, text: str, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        for line in self.lines:
            if text in line:
                return line
        while time.monotonic() < deadline:
            try:
                line = self._q.get(timeout=0.1)
            except queue.Empty:
                if self.popen.poll() is not None and self._q.empty():
                    break
                continue
            self.lines.append(line)
            if text in line:
                return line
        raise AssertionError(f"vehicle never printed {text!r}; output:\n" + "".join(self.lines))

    def kill(self) -> None:
        if self.popen.poll() is None:
            self.popen.kill()
        self.popen.wait(timeout=10)

    def stop(self) -> int:
        """SIGINT, as the supervisor does; returns the exit code."""
        if self.popen.poll() is None:
            self.popen.send_signal(signal.SIGINT)
            try:
                self.popen.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.popen.kill()
                self.popen.wait(timeout=10)
        return self.popen.returncode


@contextlib.contextmanager
def running_vehicle(
    flavour: str, mavlink: str, node_id: int = 1, *extra: str
) -> Iterator[VehicleProcess]:
    """Start a vehicle, wait for its ready line, and stop (or kill) it when the block ends."""
    argv = [sys.executable, "-m", "swarmlink", "vehicle", "--flavour", flavour,
            "--mavlink", mavlink, "--id", str(node_id), *extra]  # fmt: skip
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    popen = supervised_popen(argv, cwd=ROOT, env=env, stdout=subprocess.PIPE,
                             stderr=subprocess.STDOUT, text=True)  # fmt: skip
    proc = VehicleProcess(popen)

    def pump() -> None:
        assert popen.stdout is not None
        for line in popen.stdout:
            proc._q.put(line)

    reader = threading.Thread(target=pump, daemon=True)
    reader.start()
    try:
        proc.wait_for_line("listening on", 30.0)
        yield proc
    finally:
        proc.stop()
        reader.join(timeout=5)
        if popen.stdout is not None:
            popen.stdout.close()
