"""The truth bridge prefers SIMSTATE (the simulator's own state) over the autopilot's EKF.

The built-in vehicle sends no SIMSTATE, so a pymavlink process (`simstate_sitl`) plays the
part of ArduPilot SITL, with and without SIMSTATE, against the real bridge process and a real
zenoh router; the converter is checked against `ne_to_lat_lon` at its degE7 resolution.
"""

from __future__ import annotations

import math
import sys

import pytest

from sitl_harness.fullstack.launchers import M_PER_DEG_LAT, lat_lon_to_ne, ne_to_lat_lon
from sitl_harness.fullstack.processes import ChildSpec, Supervisor
from sitl_harness.fullstack.run import free_ports
from sitl_harness.truth import TruthPose
from tests.sitl_harness.fullstack import simstate_sitl as sitl


@pytest.mark.parametrize("origin", [(52.0, 4.37), (-33.9, 151.2), (64.1, -21.9)])
def test_lat_lon_to_ne_inverts_ne_to_lat_lon_to_the_degE7_resolution(origin):
    step_m = 1e-7 * M_PER_DEG_LAT  # one degE7 of latitude: ~1.1 cm
    for north_m, east_m in [(0.0, 0.0), (3.6, 0.4), (-12.5, 40.0), (250.0, -75.0)]:
        lat, lon = ne_to_lat_lon(north_m, east_m, origin)
        assert lat_lon_to_ne(lat, lon, origin) == pytest.approx((north_m, east_m), abs=1e-6)
        back = lat_lon_to_ne(round(lat * 1e7) * 1e-7, round(lon * 1e7) * 1e-7, origin)
        assert abs(back[0] - north_m) <= step_m / 2 + 1e-6
        assert abs(back[1] - east_m) <= step_m / 2 * math.cos(math.radians(origin[0])) + 1e-6


def _bridge_poses(tmp_path, simstate: bool) -> tuple[list[TruthPose], str]:
    mav_port, zenoh_port = free_ports(2)
    python, home = sys.executable, "10,20"
    flag = ["--simstate"] if simstate else []
    with (
        sitl.truth_router(zenoh_port, "t", "7") as (endpoint, poses),
        Supervisor(tmp_path / "logs") as sup,
    ):
        fake = sup.start(ChildSpec("sitl", [
            python, "-m", "tests.sitl_harness.fullstack.simstate_sitl", str(mav_port), home,
            *flag,
        ]))  # fmt: skip
        sup.wait_for_log(fake, "listening", 60)
        bridge = sup.start(ChildSpec("bridge", [
            python, "-m", "sitl_harness.fullstack.launchers", "truth-bridge",
            "--mavlink", f"tcp:127.0.0.1:{mav_port}", "--node", "7", "--home", home,
            "--swarm", "t", "--zenoh", endpoint,
            "--origin", ",".join(repr(v) for v in sitl.ORIGIN),
        ]))  # fmt: skip
        expect = "the simulator's own state" if simstate else "truth falls back"
        sup.wait_for_log(bridge, expect, 60)
        sup.wait_until(lambda: len(poses) >= 10, 60, "10 truth poses from the bridge")
        return list(poses), bridge.log_path.read_text()


def test_the_bridge_takes_simstate_for_position_and_yaw_when_it_arrives(tmp_path):
    poses, log = _bridge_poses(tmp_path, simstate=True)
    step_m = 1e-7 * M_PER_DEG_LAT
    for pose in poses[-5:]:  # the true pose, not the EKF's (0.4 m, -0.3 m off)
        assert pose.north_m == pytest.approx(10 + sitl.TRUE_NE_M[0], abs=step_m)
        assert pose.east_m == pytest.approx(20 + sitl.TRUE_NE_M[1], abs=step_m)
        assert pose.yaw_rad == pytest.approx(sitl.TRUE_YAW_RAD, abs=1e-6)
        # what SIMSTATE does not carry comes from LOCAL_POSITION_NED
        assert pose.height_m == pytest.approx(sitl.HEIGHT_M, abs=1e-6)
        assert (pose.vn_mps, pose.ve_mps) == pytest.approx((sitl.VN_MPS, sitl.VE_MPS), abs=1e-6)
        assert pose.armed
    assert "falls back" not in log


def test_the_bridge_falls_back_to_local_position_ned_and_says_so(tmp_path):
    poses, log = _bridge_poses(tmp_path, simstate=False)
    for pose in poses[-5:]:
        assert pose.north_m == pytest.approx(10 + 1.5 + 0.4, abs=1e-5)
        assert pose.east_m == pytest.approx(20 + 2.5 - 0.3, abs=1e-5)
        assert pose.yaw_rad == pytest.approx(sitl.EKF_YAW_RAD, abs=1e-6)
        assert pose.height_m == pytest.approx(sitl.HEIGHT_M, abs=1e-6) and not pose.armed
    assert "LOCAL_POSITION_NED, the autopilot's EKF estimate" in log
