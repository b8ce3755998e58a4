"""MAVProxy, a stock GCS, on real ArduPilot's SERIAL2 with `swarmlink fly` on SERIAL0: it sees the
companion (1:191) through ArduPilot's routing, lists and sets its parameters, and its `mode`
takes the vehicle back for good."""

from __future__ import annotations

import contextlib
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from tests.ardupilot.daemon_proc import ENV, Fly, fly_config, records
from tests.ardupilot.sitl import Sitl
from tests.companion.test_daemon import Output

MAVPROXY = str(Path(sys.executable).with_name("mavproxy.py"))
if not Path(MAVPROXY).exists():
    MAVPROXY = shutil.which("mavproxy.py") or MAVPROXY
pytestmark = pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy is not installed")


class Console:
    """MAVProxy with its console on a pipe, typed into at an operator's pace."""

    def __init__(self, master: str, workdir: Path) -> None:
        self.proc = subprocess.Popen(
            [MAVPROXY, "--master", master, "--source-system", "255", "--nowait",
             "--default-modules=param,mode", f"--state-basedir={workdir}"],
            cwd=workdir, env=ENV, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, start_new_session=True,
        )  # fmt: skip
        self.out = Output(self.proc)

    def type(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        time.sleep(0.5)

    def wait(self, text: str, timeout_s: float = 20.0) -> None:
        self.out.wait_for(text, timeout_s)

    def close(self) -> None:
        with contextlib.suppress(BrokenPipeError, OSError):
            assert self.proc.stdin is not None
            self.proc.stdin.close()
        with contextlib.suppress(ProcessLookupError):
            self.proc.kill()
        self.proc.wait(timeout=10)
        self.out._thread.join(timeout=5)  # it read to the end: the pipe can be closed
        assert self.proc.stdout is not None
        self.proc.stdout.close()


def test_mavproxy_sees_sets_and_takes_back_the_companion_on_ardupilot(tmp_path: Path) -> None:
    sitl = Sitl(tmp_path / "sitl", instance=8).start()
    sitl.gcs.close()  # booted: SERIAL2 is MAVProxy's from here on
    sitl.gcs = None
    fly = Fly(fly_config(tmp_path, sitl, "mp", flight={"arm_and_takeoff": True}),
              tmp_path / "fly.log")  # fmt: skip
    gcs = Console(f"tcp:127.0.0.1:{sitl.ports.serial2}", tmp_path)
    try:
        gcs.wait("Detected vehicle 1:191", 30)  # routed by ArduPilot from SERIAL0
        gcs.type("set target_component 191")
        gcs.wait("SWL: commanding", 60)  # the daemon took off and commands
        gcs.type("param fetch")
        gcs.wait("Received 6 parameters")
        gcs.type("param show SWL_SPEED")
        gcs.wait("SWL_SPEED        0.5")
        gcs.type("param set SWL_SPEED 0.8")
        gcs.wait("SWL: SWL_SPEED 0.5 -> 0.8")
        gcs.type("set target_component 1")  # the vehicle: the operator takes it
        gcs.type("mode BRAKE")
        gcs.wait("BRAKE")
        time.sleep(3.0)  # the daemon must not take it back
        fly.check()
        assert fly.stop(signal.SIGINT) == 0
    finally:
        fly.stop()
        gcs.close()
        sitl.stop()
    events = records(tmp_path / "mp.mcap", "/event")
    left = next(e for e in events if e["kind"] == "commanding_stopped"
                and e["message"] == "not_guided")  # fmt: skip
    assert [e for e in events if e["kind"] == "param_set"][0]["detail"]["name"] == "SWL_SPEED"
    after = [c for c in records(tmp_path / "mp.mcap", "/command") if c["t_s"] > left["t_s"]]
    assert not after, after[:3]  # never resumed while BRAKE held it
    states = [s for s in records(tmp_path / "mp.mcap", "/own_state") if s["t_s"] > left["t_s"]]
    assert states and all(s["mode"] == "BRAKE" for s in states[5:])
