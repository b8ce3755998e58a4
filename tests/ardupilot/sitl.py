"""Stock ArduPilot Copter SITL for the `ardupilot` test tier: find it, boot it fast, talk to it.

The binary is `SWARMLINK_ARDUPILOT_BIN` or, when unset, `../shared/sitl/arducopter` from the
project root, with the `copter.parm` beside it as defaults (`SWARMLINK_ARDUPILOT_DEFAULTS`
overrides); tests skip with that reason only where neither exists. Each instance runs in its own
working directory (its eeprom.bin; shared/ is read-only on CI) with `--serial0 tcp:0` (it boots
without waiting for a client) and is booted through its SERIAL2 ground link at SIM_SPEEDUP 10
until its EKF has a position, then set back to real time (`SpeedupBoot`, what `swarmlink sim`
does through its truth bridge).
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

os.environ.setdefault("MAVLINK20", "1")

from pymavlink import mavutil  # noqa: E402

from sitl_harness.fullstack.ardupilot_boot import (  # noqa: E402
    MAV_PARAM_TYPE_REAL32,
    SPEEDUP_PARAM,
    SpeedupBoot,
)

ROOT = Path(__file__).resolve().parents[2]
SHARED_BINARY = ROOT.parent / "shared" / "sitl" / "arducopter"
#: ArduCopter custom modes used here
GUIDED, LOITER, BRAKE = 4, 5, 17
MAV_CMD_SET_MESSAGE_INTERVAL = 511


def find_binary() -> tuple[Path | None, Path | None, str]:
    """(binary, defaults, why not): the SITL the tier runs on, or the reason it cannot."""
    env = os.environ.get("SWARMLINK_ARDUPILOT_BIN")
    binary = Path(env) if env else SHARED_BINARY
    if not binary.is_file():
        where = "SWARMLINK_ARDUPILOT_BIN" if env else str(SHARED_BINARY)
        return None, None, f"no ArduPilot SITL binary ({where} does not exist)"
    env_defaults = os.environ.get("SWARMLINK_ARDUPILOT_DEFAULTS")
    defaults = Path(env_defaults) if env_defaults else binary.with_name("copter.parm")
    return binary, (defaults if defaults.is_file() else None), ""


@dataclass
class Ports:
    serial0: int
    serial1: int
    serial2: int


class Sitl:
    """One ArduPilot SITL instance in `workdir`, booted; `gcs` is a pymavlink link on SERIAL2."""

    def __init__(self, workdir: Path, instance: int, sysid: int = 1,
                 home: str = "52.0,4.37,0,0") -> None:  # fmt: skip
        binary, defaults, why = find_binary()
        if binary is None:
            raise RuntimeError(why)
        workdir.mkdir(parents=True, exist_ok=True)
        if not os.access(binary, os.X_OK):  # a copy of shared/ without the run bit
            local = workdir / "arducopter"
            shutil.copy2(binary, local)
            local.chmod(0o755)
            binary = local
        self.binary, self.defaults, self.workdir = binary, defaults, workdir
        self.instance, self.sysid, self.home = instance, sysid, home
        base = 5760 + 10 * instance
        self.ports = Ports(base, base + 2, base + 3)
        self.proc: subprocess.Popen[bytes] | None = None
        self.gcs: Any = None
        self.boot_s = float("nan")  #: wall seconds from start to booted

    # -- life cycle ---------------------------------------------------------------------------

    def start(self, wipe: bool = True) -> Sitl:
        argv = [str(self.binary), "--model", "+", "--speedup", "1", f"-I{self.instance}",
                "--home", self.home, "--sysid", str(self.sysid), "--serial0", "tcp:0"]  # fmt: skip
        if wipe:
            argv.append("-w")
        if self.defaults is not None:
            argv += ["--defaults", str(self.defaults)]
        log = open(self.workdir / "arducopter.log", "ab")  # noqa: SIM115 - the child holds it
        self.proc = subprocess.Popen(argv, cwd=self.workdir, stdout=log, stderr=subprocess.STDOUT,
                                     start_new_session=True)  # fmt: skip
        log.close()
        t0 = time.monotonic()
        self.gcs = self.connect(self.ports.serial2)
        self.boot()
        self.boot_s = time.monotonic() - t0
        return self

    def connect(self, port: int, timeout_s: float = 30.0, **kw: Any) -> Any:
        """A pymavlink GCS link (system 255) to one of its TCP ports, once it answers."""
        deadline = time.monotonic() + timeout_s
        while True:
            self.check()
            try:
                link = mavutil.mavlink_connection(
                    f"tcp:127.0.0.1:{port}", source_system=kw.pop("source_system", 255),
                    source_component=kw.pop("source_component", 190), autoreconnect=False, **kw,
                )  # fmt: skip
                break
            except (ConnectionRefusedError, OSError):
                if time.monotonic() > deadline:
                    raise
                time.sleep(0.1)
        if link.wait_heartbeat(timeout=timeout_s) is None:
            raise AssertionError(f"no heartbeat from ArduPilot on TCP {port}")
        return link

    def boot(self, timeout_s: float = 60.0) -> None:
        """SIM_SPEEDUP 10 until the EKF's position flows, then real time (SpeedupBoot)."""
        boot = SpeedupBoot(10.0, 1.0)
        deadline = time.monotonic() + timeout_s
        last_request = -1e9
        while not boot.done:
            now = time.monotonic()
            if now > deadline:
                raise AssertionError(f"ArduPilot SITL not booted in {timeout_s} s")
            if now - last_request > 1.0:
                self.request_streams(self.gcs)
                last_request = now
            value = boot.param_set_due(now)
            if value is not None:
                self.gcs.mav.param_set_send(self.sysid, 1, SPEEDUP_PARAM.encode(), value,
                                            MAV_PARAM_TYPE_REAL32)  # fmt: skip
            msg = self.gcs.recv_match(blocking=True, timeout=0.2)
            if msg is not None:
                boot.feed(msg)

    def request_streams(self, link: Any, rate_hz: float = 10.0) -> None:
        for msg_id in (
            32,
            33,
            30,
            1,
        ):  # LOCAL_POSITION_NED, GLOBAL_POSITION_INT, ATTITUDE, SYS_STATUS
            link.mav.command_long_send(self.sysid, 1, MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id,
                                       1e6 / rate_hz, 0, 0, 0, 0, 0)  # fmt: skip

    def check(self) -> None:
        if self.proc is not None and self.proc.poll() is not None:
            tail = (self.workdir / "arducopter.log").read_text(errors="replace")[-2000:]
            raise AssertionError(f"arducopter exited {self.proc.returncode}: {tail}")

    def kill(self) -> None:
        """SIGKILL the autopilot (a crash); the GCS link is closed."""
        if self.gcs is not None:
            self.gcs.close()
            self.gcs = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait(timeout=10)

    def stop(self) -> None:
        if self.gcs is not None:
            self.gcs.close()
            self.gcs = None
        if self.proc is not None and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)

    # -- the pilot's side (a GCS on SERIAL2) ----------------------------------------------------

    def set_mode(self, custom_mode: int) -> None:
        self.gcs.mav.command_long_send(self.sysid, 1, 176, 0, 1, custom_mode, 0, 0, 0, 0, 0)

    def arm(self) -> None:
        self.gcs.mav.command_long_send(self.sysid, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)

    def takeoff(self, height_m: float) -> None:
        self.gcs.mav.command_long_send(self.sysid, 1, 22, 0, 0, 0, 0, 0, 0, 0, height_m)
