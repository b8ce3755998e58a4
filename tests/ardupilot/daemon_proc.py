"""A `swarmlink fly` process for one ArduPilot SITL instance, and its flight log afterwards."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path
from typing import Any

from companion.config import drone_config, write_config
from companion.configfile import merge_overrides
from companion.flightlog import read_flightlog
from tests.ardupilot.sitl import ROOT, Sitl

ENV = {**os.environ, "PYTHONPATH": str(ROOT), "PYTHONUNBUFFERED": "1"}


def fly_config(tmp_path: Path, sitl: Sitl, name: str, **over: Any) -> Path:
    """A daemon config on the SITL's SERIAL0, alone on a mem radio, in the middle of a 4 m room
    around its home (the autopilot's local origin)."""
    sections: dict[str, Any] = {
        "autopilot": {
            "connection": f"tcp:127.0.0.1:{sitl.ports.serial0}",
            "connect_timeout_s": 30.0,
        },  # fmt: skip
        "radio": {"spec": f"mem:{name}/1"},
        "flight": {"arm_and_takeoff": False, "takeoff_height_m": 1.5, "takeoff_timeout_s": 60.0},
        "arena": {
            "north_min_m": 0.0,
            "north_max_m": 4.0,
            "east_min_m": 0.0,
            "east_max_m": 4.0,
            "origin_north_m": 2.0,
            "origin_east_m": 2.0,
        },  # fmt: skip
        "log": {"path": str(tmp_path / f"{name}.mcap"), "flush_interval_s": 0.25},
        "safety": {"shutdown_action": "handback"},
        "task": {"method": "paper"},  # straight legs: easy to see it follow and stop
    }
    cfg = drone_config(sitl.sysid, **merge_overrides(sections, over))
    return write_config(cfg, tmp_path / f"{name}.toml")


class Fly:
    """`swarmlink fly --config PATH` with its output in a file; stopped by PID."""

    def __init__(self, config: Path, log: Path) -> None:
        self.log_path = log
        out = open(log, "w")  # noqa: SIM115 - the child holds it
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "swarmlink", "fly", "--config", str(config)],
            cwd=ROOT, env=ENV, stdout=out, stderr=subprocess.STDOUT, start_new_session=True,
        )  # fmt: skip
        out.close()

    def check(self) -> None:
        if self.proc.poll() is not None:
            raise AssertionError(
                f"the daemon exited {self.proc.returncode}: {self.output()[-3000:]}"
            )

    def output(self) -> str:
        return self.log_path.read_text(errors="replace")

    def stop(self, sig: int = signal.SIGINT, timeout_s: float = 30.0) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
            try:
                self.proc.wait(timeout=timeout_s)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        return self.proc.returncode


def records(path: Path, topic: str) -> list[dict[str, Any]]:
    return [r.data for r in read_flightlog(path, {topic})]
