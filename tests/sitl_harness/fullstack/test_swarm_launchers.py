"""Launchers: the command lines of real SITLs, and the truth bridge over a real MAVLink link.

ArduPilot and PX4 binaries are not on this machine: their full runs are skipped unless
SWARMLINK_ARDUPILOT_BIN / SWARMLINK_PX4_BIN name them. The truth bridge that serves them is
exercised against the built-in vehicle, which speaks MAVLink like ArduPilot.
"""

from __future__ import annotations

import io
import os
import sys
from pathlib import Path

import pytest

from sitl_harness.errors import ParameterError
from sitl_harness.fullstack.launchers import (
    ArduPilotLauncher,
    BuiltinLauncher,
    DroneSlot,
    LaunchContext,
    Px4Launcher,
    ne_to_lat_lon,
)
from sitl_harness.fullstack.processes import ChildSpec, Supervisor
from sitl_harness.fullstack.run import free_ports, run_sim
from sitl_harness.fullstack.scenario import Scenario
from tests.sitl_harness.fullstack.simstate_sitl import truth_router


def _fake_binary(tmp_path: Path) -> Path:
    exe = tmp_path / "arducopter"
    exe.write_text("#!/bin/sh\nexit 0\n")
    exe.chmod(0o755)
    return exe


def test_ardupilot_command_lines(tmp_path):
    ctx = LaunchContext("s", "tcp/127.0.0.1:7447", tmp_path)
    with pytest.raises(ParameterError, match="not an executable"):
        ArduPilotLauncher(ctx, tmp_path / "missing")
    launcher = ArduPilotLauncher(ctx, _fake_binary(tmp_path), defaults=tmp_path / "copter.parm")
    slot = DroneSlot(2, 3, (3.6, 0.4), 0.0)
    sitl, bridge = launcher.autopilot_children(slot)
    argv = list(sitl.argv)
    assert argv[argv.index("--sysid") + 1] == "3" and "-I2" in argv and "-w" in argv
    lat, lon = ne_to_lat_lon(3.6, 0.4)
    assert argv[argv.index("--home") + 1].startswith(f"{lat:.8f},{lon:.8f},")
    assert sitl.cwd == tmp_path / "ardupilot" / "instance2" and sitl.cwd.is_dir()
    assert launcher.daemon_connection(slot) == "tcp:127.0.0.1:5780"
    assert "tcp:127.0.0.1:5782" in bridge.argv  # its spare serial port
    assert launcher.ground_connection(slot) == "tcp:127.0.0.1:5783"  # SERIAL2: the ground's
    assert launcher.arena_origin(slot) == {"origin_north_m": 3.6, "origin_east_m": 0.4}
    assert not launcher.truth_before_daemons  # it boots only once its daemon connects
    with pytest.raises(ParameterError, match="PX4 SITL binary"):
        Px4Launcher(ctx, tmp_path / "px4")


def test_px4_command_lines(tmp_path):
    ctx = LaunchContext("s", "tcp/127.0.0.1:7447", tmp_path)
    (tmp_path / "build" / "bin").mkdir(parents=True)
    px4 = _fake_binary(tmp_path / "build" / "bin")
    launcher = Px4Launcher(ctx, px4)
    slot = DroneSlot(1, 2, (0.4, 3.6), 0.0)
    sitl, bridge = launcher.autopilot_children(slot)
    assert list(sitl.argv) == [str(px4), "-i", "1", "-d", str(tmp_path / "build" / "etc")]
    assert sitl.env["PX4_SIM_MODEL"] == "sihsim_quadx" and sitl.cwd.is_dir()
    assert launcher.daemon_connection(slot) == "udpin://0.0.0.0:14541"
    assert launcher.backend == "mavsdk" and "udpout:127.0.0.1:18571" in bridge.argv
    assert launcher.ground_connection(slot) is None  # its GCS link feeds the truth bridge


def test_builtin_vehicle_gets_a_gcs_port_for_the_ground(tmp_path):
    ctx = LaunchContext("s", "tcp/127.0.0.1:7447", tmp_path)
    slot = DroneSlot(1, 2, (0.4, 3.6), 0.0)
    launcher = BuiltinLauncher(ctx, [5001, 5002], gcs_ports=[6001, 6002])
    (vehicle,) = launcher.autopilot_children(slot)
    argv = list(vehicle.argv)
    assert argv[argv.index("--gcs") + 1] == "tcpin:127.0.0.1:6002"
    assert launcher.ground_connection(slot) == "tcp:127.0.0.1:6002"
    assert launcher.daemon_connection(slot) == "tcp:127.0.0.1:5002"
    (bare,) = BuiltinLauncher(ctx, [5001, 5002]).autopilot_children(slot)
    assert "--gcs" not in bare.argv


def test_truth_bridge_publishes_a_vehicle_pose(tmp_path):
    mav_port, zenoh_port = free_ports(2)
    python = sys.executable
    with (
        truth_router(zenoh_port, "b", "7") as (endpoint, poses),
        Supervisor(tmp_path / "logs") as sup,
    ):
        vehicle = sup.start(
            ChildSpec("vehicle", [python, "-m", "swarmlink", "vehicle", "--flavour",
                      "ardupilot", "--mavlink", f"tcpin:127.0.0.1:{mav_port}", "--id", "7",
                      "--home", "1.0,2.0"])
        )  # fmt: skip
        sup.wait_for_log(vehicle, "listening", 60)
        sup.start(
            ChildSpec("bridge", [python, "-m", "sitl_harness.fullstack.launchers",
                                "truth-bridge",
                      "--mavlink", f"tcp:127.0.0.1:{mav_port}", "--node", "7",
                      "--home", "10,20", "--swarm", "b", "--zenoh", endpoint])
        )  # fmt: skip
        sup.wait_until(lambda: len(poses) >= 10, 60, "10 truth poses from the bridge")
    pose = poses[-1]
    # the built-in vehicle already reports the arena frame; the bridge adds its --home offset
    assert (pose.north_m, pose.east_m) == pytest.approx((11.0, 22.0), abs=0.05)
    assert pose.node == "7" and not pose.armed and abs(pose.height_m) < 0.1


@pytest.mark.ardupilot
@pytest.mark.skipif(not os.environ.get("SWARMLINK_ARDUPILOT_BIN"), reason="no ArduPilot SITL")
def test_ardupilot_swarm_flies(tmp_path):  # pragma: no cover - needs the binary
    binary = Path(os.environ["SWARMLINK_ARDUPILOT_BIN"])
    defaults = os.environ.get("SWARMLINK_ARDUPILOT_DEFAULTS")  # e.g. .../copter.parm
    scenario = Scenario(
        drones=2, duration_s=20.0, autopilot="ardupilot", live="plain", boot_timeout_s=180.0,
        ardupilot={"binary": binary, "defaults": Path(defaults) if defaults else None},
    )  # fmt: skip
    stream = io.StringIO()
    result = run_sim(scenario, tmp_path / "run", stream)
    assert result.exit_code == 0, (result.error, stream.getvalue())
    assert all(v > 3.0 for v in result.metrics["distance_flown_m"].values())
    # the ground link on SERIAL2: each companion's heartbeat, routed by ArduPilot from SERIAL0
    from companion.flightlog import read_flightlog

    records = read_flightlog(tmp_path / "run" / "ground.mcap", {"/mavlink/HEARTBEAT"})
    assert {r.data["sysid"] for r in records if r.data["compid"] == 191} == {1, 2}


@pytest.mark.skipif(not os.environ.get("SWARMLINK_PX4_BIN"), reason="no PX4 SITL")
def test_px4_swarm_flies(tmp_path):  # pragma: no cover - needs the binary
    scenario = Scenario(
        drones=2, duration_s=20.0, autopilot="px4", live="plain", boot_timeout_s=180.0,
        px4={"binary": Path(os.environ["SWARMLINK_PX4_BIN"])},
    )  # fmt: skip
    result = run_sim(scenario, tmp_path / "run", io.StringIO())
    assert result.exit_code == 0, result.error
    assert all(v > 3.0 for v in result.metrics["distance_flown_m"].values())
