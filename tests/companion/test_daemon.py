"""The companion daemon against the built-in vehicle (`swarmlink vehicle`) in other processes.

Real MAVLink over UDP on loopback; the daemon either runs as `swarmlink fly` (to be killed) or
in-process (to be stopped and inspected). Assertions are on the daemon's flight log and on the
vehicle's own telemetry time (time_boot_ms), never on the test's wall clock.
"""

from __future__ import annotations

import asyncio
import math
import os
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.config import drone_config, write_config
from companion.daemon import Daemon
from companion.errors import DaemonError, VehicleNotFoundError
from companion.flightlog import read_flightlog
from sitl_harness.fullstack.processes import supervised_popen
from tests.conftest import free_port
from tests.conftest import until as shared_until

REPO = Path(__file__).resolve().parents[2]
ENV = {**os.environ, "PYTHONPATH": str(REPO), "PYTHONUNBUFFERED": "1"}


# -- processes ---------------------------------------------------------------------------------


class Output:
    """Collects a child's output lines from a thread (so its pipe never fills)."""

    def __init__(self, proc: subprocess.Popen[str]) -> None:
        self.lines: list[str] = []
        self._cond = threading.Condition()
        self._thread = threading.Thread(target=self._read, args=(proc,), daemon=True)
        self._thread.start()

    def _read(self, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            with self._cond:
                self.lines.append(line)
                self._cond.notify_all()
        with self._cond:
            self.lines.append("")  # EOF marker
            self._cond.notify_all()

    def wait_for(self, text: str, timeout_s: float) -> None:
        """Return once a line contains `text`; fail with the child's output otherwise."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not any(text in line for line in self.lines):
                remaining = deadline - time.monotonic()
                if remaining <= 0 or (self.lines and self.lines[-1] == ""):
                    raise AssertionError(f"no {text!r}; output: {''.join(self.lines)[-2000:]}")
                self._cond.wait(min(remaining, 0.5))


class Procs:
    """Child processes of one test, killed by PID when the test ends (whatever happens)."""

    def __init__(self) -> None:
        self.children: list[subprocess.Popen[str]] = []
        self.output: dict[int, Output] = {}

    def start(self, args: list[str], ready: str | None, timeout_s: float = 30.0):
        proc = supervised_popen(
            [sys.executable, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            text=True, env=ENV, cwd=REPO, start_new_session=True,
        )  # fmt: skip
        self.children.append(proc)
        self.output[proc.pid] = Output(proc)
        if ready is not None:
            self.output[proc.pid].wait_for(ready, timeout_s)
        return proc

    def vehicle(self, port: int, node: int = 1, home: str = "2,2", *extra: str):
        return self.start(
            ["-m", "swarmlink", "vehicle", "--flavour", "ardupilot",
             "--mavlink", f"udpin:127.0.0.1:{port}", "--id", str(node), "--home", home, *extra],
            ready="listening",
        )  # fmt: skip

    def kill(self, proc: subprocess.Popen[str]) -> None:
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=10)

    def close(self) -> None:
        for proc in self.children:
            if proc.poll() is None:
                os.kill(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        for proc in self.children:
            if proc.stdout is not None:
                self.output[proc.pid]._thread.join(5.0)
                proc.stdout.close()


@pytest.fixture
def procs() -> Iterator[Procs]:
    p = Procs()
    try:
        yield p
    finally:
        p.close()


# -- a plain pymavlink observer of the vehicle ------------------------------------------------


class Observer:
    """A second MAVLink client of the vehicle: reads its telemetry with the vehicle's own time."""

    def __init__(self, port: int) -> None:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        self.mavutil = mavutil
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=250, source_component=190
        )

    def ping(self) -> None:
        m = self.mavutil.mavlink
        self.conn.mav.heartbeat_send(m.MAV_TYPE_GCS, m.MAV_AUTOPILOT_INVALID, 0, 0, 0)

    def samples(self, duration_s: float) -> Iterator[tuple[float, float, float, float]]:
        """(vehicle time s, north, east, speed) from LOCAL_POSITION_NED for `duration_s`."""
        end = time.monotonic() + duration_s
        next_ping = 0.0
        while time.monotonic() < end:
            if time.monotonic() > next_ping:
                self.ping()
                next_ping = time.monotonic() + 0.5
            msg = self.conn.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=0.2)
            if msg is not None:
                yield msg.time_boot_ms / 1000.0, msg.x, msg.y, math.hypot(msg.vx, msg.vy)

    def close(self) -> None:
        self.conn.close()


def _config(tmp_path: Path, port: int, **over):
    sections = {
        "autopilot": {"connection": f"udpout:127.0.0.1:{port}", "connect_timeout_s": 20.0},
        "radio": {"spec": f"mem:solo{port}/1"},
        "flight": {"arm_and_takeoff": True, "takeoff_height_m": 1.0},
        "log": {"path": str(tmp_path / "flight-{node}.mcap"), "flush_interval_s": 0.25},
    }
    for key, value in over.items():
        sections[key] = {**sections.get(key, {}), **value}
    return drone_config(1, **sections)


def _topics(path: Path, topic: str) -> list[dict]:
    return [r.data for r in read_flightlog(path, {topic})]


def _in_order(kinds: list[str], wanted: list[str]) -> bool:
    """`wanted` appear in `kinds` in this order (other events, e.g. a brief stall, between)."""
    it = iter(kinds)
    return all(any(k == w for k in it) for w in wanted)


# -- tests -------------------------------------------------------------------------------------


def test_fly_follows_commands_and_vehicle_stops_3s_after_sigkill(tmp_path, procs):
    port = free_port(socket.SOCK_DGRAM)
    procs.vehicle(port)
    # the paper's method: its commands hold still without neighbours (the default's start weave
    # turns them for 4 s), so "the vehicle follows each command 1.2 s later" can be checked
    cfg = _config(tmp_path, port, task={"method": "paper"})
    cfg_path = write_config(cfg, tmp_path / "drone.toml")
    daemon = procs.start(
        ["-m", "swarmlink", "fly", "--config", str(cfg_path)], ready="started: node 1 flying"
    )
    obs = Observer(port)
    try:
        # wait (by the vehicle's clock) until it has flown at nominal speed for 1.5 s
        cruising_since = None
        for t_v, _, _, speed in obs.samples(30.0):
            if abs(speed - 0.5) < 0.05:
                cruising_since = cruising_since if cruising_since is not None else t_v
                if t_v - cruising_since > 1.5:
                    break
            else:
                cruising_since = None
        assert cruising_since is not None, "the vehicle never cruised at the nominal 0.5 m/s"
        procs.kill(daemon)
        t_kill_v = t_v
        after = []
        for sample in obs.samples(7.0):
            after.append(sample)
            if sample[3] < 0.05:
                break
    finally:
        obs.close()
    moving = [s for s in after if s[3] > 0.3]
    stopped = [s for s in after if s[3] < 0.05]
    assert moving and stopped, after[:: max(1, len(after) // 20)]
    # ArduPilot GUIDED keeps the last velocity for 3 s, then stops (vehicle time)
    assert moving[-1][0] - t_kill_v > 2.3
    assert 2.5 < stopped[0][0] - t_kill_v < 5.0

    # the log of the killed daemon reads back: commands and the states that followed them
    log_path = tmp_path / "flight-1.mcap"
    cmds, states = _topics(log_path, "/command"), _topics(log_path, "/own_state")
    events = [e["kind"] for e in _topics(log_path, "/event")]
    assert _in_order(events, ["link_up", "radio_up", "guided", "armed", "airborne"]), events
    assert len(cmds) > 20 and len(states) > 40
    assert all(c["state_age_s"] <= 0.5 for c in cmds)
    followed = 0
    for c in cmds:
        later = [s for s in states if s["t_s"] > c["t_s"] + 1.2]
        if later:
            s = later[0]
            vn = s["vx_body_mps"] * math.cos(s["yaw_rad"]) - s["vy_body_mps"] * math.sin(
                s["yaw_rad"]
            )
            ve = s["vx_body_mps"] * math.sin(s["yaw_rad"]) + s["vy_body_mps"] * math.cos(
                s["yaw_rad"]
            )
            followed += math.hypot(vn - c["vn_mps"], ve - c["ve_mps"]) < 0.1
    checked = sum(1 for c in cmds if c["t_s"] + 1.2 < states[-1]["t_s"])
    assert followed >= 0.7 * checked, (followed, checked)


async def test_link_loss_is_noticed_logged_and_survived(tmp_path, procs):
    port = free_port(socket.SOCK_DGRAM)
    vehicle = procs.vehicle(port)
    cfg = _config(tmp_path, port, autopilot={"link_timeout_s": 0.25}, safety={"stale_state_s": 0.3})
    daemon = Daemon(cfg)
    run = asyncio.create_task(daemon.run())

    async def until(cond, what: str, timeout_s: float = 30.0) -> None:
        alive = lambda: run.result() if run.done() else None  # noqa: E731 (raises if it failed)
        await shared_until(cond, timeout_s, what, alive=alive, detail=lambda: daemon.stats)

    try:
        await until(lambda: daemon.stats.setpoints >= 10, "setpoints")
        lost_before = daemon.stats.links_lost  # a loaded machine can stall the vehicle briefly
        t_kill = daemon.clock()
        procs.kill(vehicle)
        await until(lambda: daemon.stats.links_lost > lost_before, "link loss")
        await until(lambda: not daemon.autopilot.link_ok, "link down")
        sent_at_loss = daemon.stats.setpoints
        await asyncio.sleep(1.0)
        assert daemon.stats.setpoints == sent_at_loss  # nothing commanded into the void
        # a new vehicle on the same endpoint; a pilot takes off with it, the daemon resumes
        procs.vehicle(port, 1, "1,1")
        await until(lambda: daemon.autopilot.link_ok, "link back")
        from companion.autopilot import open_autopilot

        async with open_autopilot(f"udpout:127.0.0.1:{port}") as pilot:
            await pilot.wait_ready(20.0)
            await pilot.set_guided()
            await pilot.arm()
            await pilot.takeoff(1.0)
            await until(lambda: daemon.stats.setpoints >= sent_at_loss + 10, "resumed setpoints")
            daemon.stop("test done")
            await asyncio.wait_for(run, 30.0)
            await until(lambda: pilot.latest is not None and pilot.latest.mode == "LAND", "LAND")
    finally:
        if not run.done():
            daemon.stop("test teardown")
            await asyncio.wait_for(run, 30.0)

    log_path = tmp_path / "flight-1.mcap"
    events = _topics(log_path, "/event")
    kinds = [e["kind"] for e in events]
    lost = next(i for i, e in enumerate(events) if e["kind"] == "link_lost" and e["t_s"] > t_kill)
    restored = kinds.index("link_restored", lost)
    assert lost < kinds.index("commanding_stopped", lost) < restored
    assert kinds.index("commanding_resumed", restored) > restored
    assert kinds[-2:] == ["stopping", "shutdown_action"]
    delay = events[lost]["detail"]["detection_delay_s"]
    # the daemon's own measurement of its detection delay: never before the timeout, and not a
    # polling period after it (generous margin: a loaded machine)
    assert 0.25 <= delay <= 0.5, delay
    assert events[lost]["detail"]["link_timeout_s"] == 0.25
    t_lost, t_back = events[lost]["t_s"], events[restored]["t_s"]
    # the link comes back with the new vehicle's own fresh state, never the old one again
    back = events[restored]["detail"]
    assert back["state_t_s"] > t_lost and not back["armed"] and back["mode"] != "GUIDED", back
    cmds = _topics(log_path, "/command")
    assert not [c for c in cmds if t_lost <= c["t_s"] <= t_back]
    assert [c for c in cmds if c["t_s"] > t_back]
    assert all(c["state_age_s"] <= 0.3 for c in cmds)


async def test_no_vehicle_fails_fast_with_a_clear_message(tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    cfg = _config(tmp_path, port, autopilot={"connect_timeout_s": 0.5})
    with pytest.raises(
        VehicleNotFoundError, match=f"no autopilot heartbeat on udpout:127.0.0.1:{port}"
    ):
        await Daemon(cfg).run()
    kinds = [e["kind"] for e in _topics(tmp_path / "flight-1.mcap", "/event")]
    assert kinds == ["no_vehicle"]


async def test_a_vehicle_without_a_position_is_told_apart_from_no_vehicle(tmp_path):
    # "autopilot answers" (connect_timeout_s) and "autopilot has a position"
    # (position_timeout_s) are separate waits with their own message
    from tests.companion.autopilot.test_mavlink import BootingAutopilot

    port = free_port(socket.SOCK_DGRAM)
    boot = BootingAutopilot(port)
    try:
        cfg = _config(tmp_path, port, autopilot={"connect_timeout_s": 5.0,
                                                 "position_timeout_s": 1.5})  # fmt: skip
        with pytest.raises(VehicleNotFoundError, match="reported no position .* within 1.5 s"):
            await Daemon(cfg).run()
    finally:
        boot.close()
    kinds = [e["kind"] for e in _topics(tmp_path / "flight-1.mcap", "/event")]
    assert kinds == ["no_position"]


def test_fly_without_a_vehicle_exits_3(tmp_path):
    port = free_port(socket.SOCK_DGRAM)
    cfg = write_config(
        _config(tmp_path, port, autopilot={"connect_timeout_s": 0.5}), tmp_path / "d.toml"
    )
    proc = subprocess.run(
        [sys.executable, "-m", "swarmlink", "fly", "--config", str(cfg)],
        capture_output=True, text=True, env=ENV, timeout=60,
    )  # fmt: skip
    assert proc.returncode == 3, proc.stderr
    assert "no autopilot heartbeat" in proc.stderr


async def test_radio_failure_restarts_the_driver_and_the_daemon_flies_on(tmp_path, procs):
    from companion import protocol
    from companion.core.types import NeighbourMessage
    from radio_drivers.memory import MemoryMedium

    port = free_port(socket.SOCK_DGRAM)
    procs.vehicle(port)
    cfg = _config(tmp_path, port, flight={"arm_and_takeoff": False})
    medium = MemoryMedium.named(f"solo{port}")
    daemon = Daemon(cfg)
    run = asyncio.create_task(daemon.run())
    neighbour = medium.radio("9")
    seq = protocol.sequence_start(time.time())

    async def heard_after(n: int) -> None:
        nonlocal seq
        deadline = time.monotonic() + 30.0
        while daemon.stats.received <= n:
            assert not run.done(), run
            assert time.monotonic() < deadline, daemon.stats
            await neighbour.send(daemon.codec.encode(NeighbourMessage(9, seq, 0.1, 0, 0, 1.0)))
            seq += 1
            await asyncio.sleep(0.05)

    try:
        await asyncio.wait_for(daemon.ready.wait(), 30.0)
        await neighbour.open()
        await heard_after(3)
        first = daemon.radio
        first.fail(RuntimeError("USB dongle unplugged"))  # what a driver does when it dies
        deadline = time.monotonic() + 30.0
        while daemon.stats.radio_restarts < 1:
            assert not run.done() and time.monotonic() < deadline, daemon.stats
            await asyncio.sleep(0.05)
        assert daemon.radio is not first and daemon.radio.is_open and not first.is_open
        await heard_after(daemon.stats.received + 3)
        sent = daemon.stats.transmitted
        while daemon.stats.transmitted < sent + 2:  # the transmit loop uses the new driver
            assert not run.done() and time.monotonic() < deadline, daemon.stats
            await asyncio.sleep(0.05)
    finally:
        daemon.stop("test done")
        await asyncio.wait_for(run, 30.0)
        await neighbour.close()
    kinds = [e["kind"] for e in _topics(tmp_path / "flight-1.mcap", "/event")]
    assert kinds.index("radio_error") < len(kinds) - 1 - kinds[::-1].index("radio_up")
    assert kinds.count("radio_up") == 2 and kinds[-2:] == ["stopping", "shutdown_action"]


def test_default_autopilot_gets_the_configured_limits_and_arena_origin(tmp_path):
    from companion.daemon import _default_autopilot

    cfg = _config(
        tmp_path, 14550, arena={"origin_north_m": 1.5, "origin_east_m": -2.0},
        autopilot={"link_timeout_s": 0.7}, rates={"control_hz": 20.0},
    )  # fmt: skip
    ap = _default_autopilot(cfg)
    assert ap.origin_ne_m == (1.5, -2.0)
    assert ap.link_timeout_s == 0.7 and ap.setpoint_rate_hz == 20.0
    assert ap.setpoint_hold_s == pytest.approx(3.0 / 20.0)  # a stale setpoint is not repeated
    assert ap.max_speed_mps == pytest.approx(cfg.safety.max_speed_mps)


async def test_daemon_flies_px4_through_the_mavsdk_backend(tmp_path, procs):
    pytest.importorskip("mavsdk.asyncio")
    port = free_port(socket.SOCK_DGRAM)
    procs.start(
        ["-m", "swarmlink", "vehicle", "--flavour", "px4", "--mavlink",
         f"udpin:127.0.0.1:{port}", "--id", "1", "--home", "2,2"],
        ready="listening",
    )  # fmt: skip
    cfg = _config(
        tmp_path, port, autopilot={"connection": f"udpout://127.0.0.1:{port}", "backend": "mavsdk"},
        safety={"shutdown_action": "handback"},
    )  # fmt: skip
    await Daemon(cfg).run(duration_s=3.0)
    log_path = tmp_path / "flight-1.mcap"
    kinds = [e["kind"] for e in _topics(log_path, "/event")]
    assert _in_order(kinds, ["link_up", "radio_up", "guided", "armed", "airborne", "started",
                             "stopping", "shutdown_action"]), kinds  # fmt: skip
    assert not [k for k in kinds if "fail" in k or "error" in k], kinds
    # handed back in PX4's Hold (AUTO.LOITER), as the vehicle itself reported
    assert _topics(log_path, "/event")[-1]["detail"]["mode"] == "AUTO.LOITER"
    states, cmds = _topics(log_path, "/own_state"), _topics(log_path, "/command")
    assert len(cmds) > 20 and all(c["state_age_s"] <= 0.5 for c in cmds)
    t_stop = next(e["t_s"] for e in _topics(log_path, "/event") if e["kind"] == "stopping")
    flying = [s for s in states if cmds[0]["t_s"] + 1.5 < s["t_s"] < t_stop]
    assert flying and all(s["mode"] == "OFFBOARD" and s["armed"] for s in flying)
    cruising = [
        s for s in flying if abs(math.hypot(s["vx_body_mps"], s["vy_body_mps"]) - 0.5) < 0.1
    ]
    assert len(cruising) >= 0.5 * len(flying)  # the nominal 0.5 m/s, apart from turns


def test_a_radio_that_cannot_open_never_arms_the_vehicle(tmp_path, procs):
    # start-up order: with arm_and_takeoff, everything that can fail at start (log, keys,
    # radio, Brain) is checked before the vehicle is touched; a zenoh radio with no router
    port = free_port(socket.SOCK_DGRAM)
    procs.vehicle(port)
    nowhere = free_port(socket.SOCK_STREAM)
    cfg = _config(
        tmp_path, port, radio={"spec": f"zenoh:solo/1?connect=tcp/127.0.0.1:{nowhere}&timeout_s=1"}
    )
    obs = Observer(port)
    heartbeats: list[int] = []
    done = threading.Event()

    def watch() -> None:  # every vehicle heartbeat while the daemon tries to start
        while not done.is_set():
            obs.ping()
            hb = obs.conn.recv_match(type="HEARTBEAT", blocking=True, timeout=0.2)
            if hb is not None and hb.get_srcComponent() == 1:
                heartbeats.append(hb.base_mode)

    watcher = threading.Thread(target=watch, daemon=True)
    watcher.start()
    try:
        cfg_path = write_config(cfg, tmp_path / "drone.toml")
        proc = subprocess.run(
            [sys.executable, "-m", "swarmlink", "fly", "--config", str(cfg_path)],
            capture_output=True, text=True, env=ENV, timeout=60,
        )  # fmt: skip
        time.sleep(1.5)  # a heartbeat after the daemon is gone: still disarmed
    finally:
        done.set()
        watcher.join(5.0)
        obs.close()
    assert proc.returncode == 3, proc.stderr
    assert "cannot start: radio zenoh:solo/1" in proc.stderr and "cannot reach" in proc.stderr
    armed_flag = obs.mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED
    assert len(heartbeats) >= 2 and not [b for b in heartbeats if b & armed_flag], heartbeats
    kinds = [e["kind"] for e in _topics(tmp_path / "flight-1.mcap", "/event")]
    assert kinds == ["link_up", "radio_error"], kinds  # no guided, armed, take-off or action


async def test_a_failed_takeoff_still_ends_with_the_shutdown_action(tmp_path, procs):
    port = free_port(socket.SOCK_DGRAM)
    procs.vehicle(port)
    cfg = _config(tmp_path, port, flight={"takeoff_height_m": 50.0, "takeoff_timeout_s": 0.5})
    with pytest.raises(DaemonError, match="cannot start: take-off failed"):
        await Daemon(cfg).run()
    kinds = [e["kind"] for e in _topics(tmp_path / "flight-1.mcap", "/event")]
    assert _in_order(kinds, ["link_up", "guided", "armed", "takeoff_failed", "shutdown_action"])
    assert kinds[-1] == "shutdown_action" and "airborne" not in kinds


async def test_stopping_never_hangs_on_a_swallowed_cancellation():
    # Python 3.11's wait_for can swallow a cancellation that coincides with its result; a loop
    # that lost one goes on running: the daemon's teardown cancels again until it ends
    swallowed = []

    async def loop_that_loses_one_cancel() -> None:
        while True:
            try:
                await asyncio.sleep(0.01)
            except asyncio.CancelledError:
                if swallowed:
                    raise
                swallowed.append(True)

    task = asyncio.create_task(loop_that_loses_one_cancel())
    await asyncio.sleep(0.02)
    await asyncio.wait_for(Daemon._cancel([task]), 10.0)
    assert swallowed and task.cancelled()
