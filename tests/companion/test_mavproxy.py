"""MAVProxy, a real stock GCS, on the built-in vehicle's GCS port; `swarmlink fly` on the other.

The vehicle routes between its ports as ArduPilot does, so MAVProxy hears the companion
(component 191) through it. Driven through its console on a pipe, as an operator would type:
`set target_component 191` selects the companion (MAVProxy shows texts and heartbeats only of the
selected component), `param fetch/show/set` use its parameter module, `long MAV_CMD_USER_1`
its command module. Checked on MAVProxy's own output and on the daemon's flight log; how the
daemon flies what a GCS sets (speed, pause, the pilot's mode) is tests/companion/test_gcs.py's.
"""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from companion.config import write_config
from tests.companion.test_daemon import (  # noqa: F401 - procs: the fixture
    ENV,
    Output,
    Procs,
    _config,
    _topics,
    procs,
)
from tests.conftest import free_port

MAVPROXY = str(Path(sys.executable).with_name("mavproxy.py"))
if not Path(MAVPROXY).exists():
    MAVPROXY = shutil.which("mavproxy.py") or MAVPROXY
pytestmark = pytest.mark.skipif(not Path(MAVPROXY).exists(), reason="MAVProxy is not installed")


class MavProxy:
    """A MAVProxy process whose console is a pipe; every line it prints is kept."""

    def __init__(self, children: Procs, port: int, workdir: Path) -> None:
        self.proc = subprocess.Popen(
            [MAVPROXY, "--master", f"udpout:127.0.0.1:{port}", "--source-system", "255",
             "--nowait", "--default-modules=param,cmdlong,mode", f"--state-basedir={workdir}"],
            cwd=workdir, env=ENV, stdin=subprocess.PIPE, stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT, text=True, start_new_session=True,
        )  # fmt: skip
        children.children.append(self.proc)  # killed by PID when the test ends
        self.out = Output(self.proc)
        children.output[self.proc.pid] = self.out

    def type(self, line: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(line + "\n")
        self.proc.stdin.flush()
        time.sleep(0.5)  # at an operator's pace: MAVProxy reads its console line by line

    def wait(self, text: str, timeout_s: float = 20.0) -> None:
        self.out.wait_for(text, timeout_s)

    def text(self) -> str:
        return "".join(self.out.lines)

    def close(self) -> None:
        """Quit MAVProxy (its console closes); the fixture kills it if it lingers."""
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(BrokenPipeError):
                self.proc.stdin.close()


def test_mavproxy_sees_sets_and_commands_the_companion(
    tmp_path: Path,
    procs: Procs,  # noqa: F811
) -> None:
    # what only MAVProxy adds to tests/companion/test_gcs.py (which checks the flying): that a
    # stock GCS finds the routed companion, and that its own param and command modules work
    port, gcs_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    procs.vehicle(port, 1, "2,2", "--gcs", f"udpin:127.0.0.1:{gcs_port}")
    cfg_path = write_config(_config(tmp_path, port), tmp_path / "drone.toml")
    daemon = procs.start(
        ["-m", "swarmlink", "fly", "--config", str(cfg_path)], ready="commanding_started"
    )
    gcs = MavProxy(procs, gcs_port, tmp_path)
    try:
        gcs.wait("online system 1")  # MAVProxy has its vehicle (component 1) ...
        gcs.wait("Detected vehicle 1:191")  # ... and the companion component, routed by it
        gcs.type("set target_component 191")
        gcs.type("watch HEARTBEAT")
        gcs.wait("type : 18")  # MAV_TYPE_ONBOARD_CONTROLLER ...
        gcs.wait("system_status : 4")  # ... ACTIVE: it is commanding
        gcs.type("watch NONE")
        gcs.type("param fetch")
        gcs.wait("Received 6 parameters")
        gcs.type("param show SWL*")
        gcs.wait("SWL_SPEED        0.5")
        gcs.type("param set SWL_SPEED 0.8")
        gcs.wait("SWL: SWL_SPEED 0.5 -> 0.8")  # the companion's STATUSTEXT
        gcs.type("param set SWL_SPEED 50")
        gcs.wait("Failed to set SWL_SPEED to 50")  # refused: the current value came back
        gcs.type("long MAV_CMD_USER_1")
        gcs.wait("USER_1: ACCEPTED")
        gcs.wait("SWL: stopped commanding: paused")
        gcs.type("long MAV_CMD_USER_2")
        gcs.wait("USER_2: ACCEPTED")
        gcs.wait("SWL: commanding again")
        os.kill(daemon.pid, signal.SIGINT)
        daemon.wait(timeout=30)
    finally:
        gcs.close()
    events = _topics(tmp_path / "flight-1.mcap", "/event")
    set_by = [(e["detail"]["name"], e["detail"]["new"], e["detail"]["source"])
              for e in events if e["kind"] == "param_set"]  # fmt: skip
    assert set_by == [("SWL_SPEED", 0.8, "255/230")]  # MAVProxy's own system and component
    refused = [e["detail"]["name"] for e in events if e["kind"] == "param_refused"]
    assert refused and set(refused) == {"SWL_SPEED"}  # MAVProxy retries a set that failed
    stopped = [e["message"] for e in events if e["kind"] == "commanding_stopped"]
    assert stopped[:1] == ["paused"]
