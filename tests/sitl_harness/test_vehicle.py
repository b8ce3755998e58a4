"""`swarmlink vehicle` as a real process: pymavlink clients, link loss and return, truth on zenoh.

Every vehicle and client here is a separate process on loopback ports from `free_port()`; the
waits are generous polls, and timings are only bounded loosely (a loaded machine is slow).
"""

from __future__ import annotations

import asyncio
import math
import socket
import subprocess
import sys
import time

import pytest

from companion.autopilot.errors import LinkLostError
from companion.autopilot.mavlink import MavlinkAutopilot
from sitl_harness.fullstack.processes import supervised_popen
from swarmlink.cli import main as swarmlink_main
from tests.conftest import free_port, until
from tests.support.vehicle_process import ROOT, running_vehicle

UDP = socket.SOCK_DGRAM

PYMAVLINK_CLIENT = r"""
import os, sys, time
os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil
m = mavutil.mavlink_connection(sys.argv[1], source_system=1, source_component=191)
m.mav.heartbeat_send(18, 8, 0, 0, 4)            # udpout: speak first so the vehicle hears us
hb = m.wait_heartbeat(timeout=30)
ts, tc = hb.get_srcSystem(), hb.get_srcComponent()  # target_component stays 0 otherwise
def command(cmd, *p, result=0):  # an ACK carries no sequence: one with another result can be
    p = list(p) + [0] * (7 - len(p))  # the late answer to a retry of the previous same-id command
    seen = []
    for attempt in range(10):
        m.mav.command_long_send(ts, tc, cmd, attempt, *p)
        ack = m.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        if ack is not None and ack.command == cmd:
            if ack.result == result:
                return
            seen.append(ack.result)
    raise SystemExit(f"no COMMAND_ACK {result} for {cmd}: {seen}")
def requested(name):  # a late ACK of an earlier 512 can end `command` before the message came
    return m.messages.get(name) or m.recv_match(type=name, blocking=True, timeout=10)
command(512, 148)                                # REQUEST_MESSAGE AUTOPILOT_VERSION
assert requested("AUTOPILOT_VERSION").capabilities & 8192  # MAVLINK2
command(512, 242)                                # REQUEST_MESSAGE HOME_POSITION
home = requested("HOME_POSITION")
assert (round(home.x, 3), round(home.y, 3)) == (2.0, 3.0) and abs(home.latitude - 52e7) < 1e3
command(511, 32, 50000)                          # LOCAL_POSITION_NED at 20 Hz
command(511, 12345, 50000, result=3)             # no such message: UNSUPPORTED
command(31337, result=3)                         # no such command: UNSUPPORTED
command(22, 0, 0, 0, 0, 0, 0, 1.5, result=4)     # take-off before GUIDED and arming: FAILED
command(176, 1, 4)                               # DO_SET_MODE GUIDED
command(400, 1)                                  # arm
command(22, 0, 0, 0, 0, 0, 0, 1.5)               # take off to 1.5 m
while True:                                      # as on ArduPilot: a setpoint during the
    lp = m.recv_match(type="LOCAL_POSITION_NED", blocking=True, timeout=1.0)  # take-off would
    if lp is not None and -lp.z > 1.45:          # override it, so wait until it is done
        break
print("took off", flush=True)
while True:                                      # 1 m/s north, heading 0, at 10 Hz
    m.mav.set_position_target_local_ned_send(0, ts, tc, 1, 2503, 0, 0, 0, 1.0, 0, 0,
                                             0, 0, 0, 0.0, 0)
    m.mav.heartbeat_send(18, 8, 0, 0, 4)
    time.sleep(0.1)
"""


async def test_pymavlink_client_flies_ardupilot_vehicle_which_stops_3s_after_client_dies() -> None:
    port = free_port(UDP)
    with running_vehicle("ardupilot", f"udpin:127.0.0.1:{port}", 1, "--home", "2,3") as vehicle:
        client = supervised_popen(
            [sys.executable, "-c", PYMAVLINK_CLIENT, f"udpout:127.0.0.1:{port}"],
            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
        )  # fmt: skip
        try:
            async with MavlinkAutopilot(f"udpout:127.0.0.1:{port}") as observer:
                await observer.wait_ready(20.0)
                garbage = socket.socket(socket.AF_INET, UDP)
                garbage.sendto(b"\xfd\x09\x00\x00\x00garbage-not-mavlink" * 4, ("127.0.0.1", port))
                garbage.close()

                def following() -> bool:
                    if client.poll() is not None:  # the client failed: show why
                        raise AssertionError("pymavlink client died:\n" + client.stdout.read())
                    return (s := observer.latest) is not None and s.vn_mps > 0.95

                await until(following, 40.0, "the vehicle to follow the client's 1 m/s north")
                s = observer.latest
                assert s.armed and s.mode == "GUIDED" and s.flavour == "ardupilot"
                assert s.ve_mps == pytest.approx(0.0, abs=0.05)
                assert s.own.height_m == pytest.approx(1.5, abs=0.15)
                assert s.own.yaw_rad == pytest.approx(0.0, abs=0.02)
                assert s.own.vx_body_mps == pytest.approx(s.vn_mps, abs=1e-6)  # facing north
                assert s.own.north_m > 2.0
                client.kill()
                client.wait(timeout=10)
                killed = time.monotonic()
                stopped = await until(
                    lambda: math.hypot(observer.latest.vn_mps, observer.latest.ve_mps) < 0.05,
                    20.0, "the vehicle to stop after its client died",
                )  # fmt: skip
                # ArduPilot GUIDED keeps the last velocity for 3 s, then stops (tau 0.35 s):
                assert stopped - killed > 1.5, f"stopped after only {stopped - killed:.2f} s"
                assert observer.latest.armed and observer.latest.mode == "GUIDED"
        finally:
            if client.poll() is None:
                client.kill()
            client.wait(timeout=10)
            client.stdout.close()
        assert vehicle.stop() == 0  # SIGINT: a clean exit
        line = vehicle.wait_for_line("stopped:")
    malformed = int(line.split(" malformed")[0].rsplit(" ", 1)[1])
    assert malformed >= 1, line


@pytest.mark.parametrize(("transport", "flavour"), [("udp", "ardupilot"), ("tcp", "px4")])
async def test_link_loss_is_seen_at_once_and_a_new_vehicle_on_the_endpoint_is_adopted(
    transport: str, flavour: str
) -> None:
    port = free_port(UDP if transport == "udp" else socket.SOCK_STREAM)
    vehicle_ep = f"{transport}in:127.0.0.1:{port}"
    client_ep = f"udpout:127.0.0.1:{port}" if transport == "udp" else f"tcp:127.0.0.1:{port}"
    # 1 s rather than the 0.5 s default: a starved test process must not see spurious losses
    async with MavlinkAutopilot(client_ep, link_timeout_s=1.0) as ap:
        samples = []

        async def collect() -> None:
            async for s in ap.states():
                samples.append(s)

        collector = asyncio.create_task(collect())
        try:
            with running_vehicle(flavour, vehicle_ep, 4, "--home", "10,20") as first:
                state = await ap.wait_ready(20.0)
                assert (state.own.north_m, state.own.east_m) == pytest.approx((10, 20), abs=0.01)
                assert ap.target_system == 4 and not state.guided
                first.kill()
                killed = time.monotonic()
                await ap.wait_link(False, 10.0)
                noticed = time.monotonic() - killed
            assert not ap.link_ok and noticed < 10.0
            await until(lambda: samples and not samples[-1].link_ok, 5.0, "a link-down sample")
            with pytest.raises(LinkLostError):
                await ap.send_velocity_ne(0.5, 0.0, 0.0)
            with running_vehicle(flavour, vehicle_ep, 4, "--home", "30,40", "--distance-sensor"):
                await ap.wait_link(True, 20.0)
                # ArduPilot streams only on request: its new home proves we asked again
                await until(
                    lambda: ap.latest.link_ok and abs(ap.latest.own.north_m - 30) < 0.01,
                    20.0, "state from the new vehicle",
                )  # fmt: skip
                await ap.set_guided()
                await ap.arm()
                await ap.takeoff(1.0)
                for _ in range(300):
                    await ap.send_velocity_ne(0.0, 1.0, math.radians(30))
                    yaw_err = abs(ap.latest.own.yaw_rad - math.radians(30))
                    if ap.latest.ve_mps > 0.95 and yaw_err < 0.02:
                        break
                    await asyncio.sleep(0.05)
                assert ap.latest.ve_mps > 0.95 and ap.latest.guided
                assert ap.latest.own.yaw_rad == pytest.approx(math.radians(30), abs=0.05)
                assert ap.latest.height_source == "rangefinder"
                assert ap.latest.own.height_m == pytest.approx(1.0, abs=0.1)
                await ap.land()
                await until(lambda: not ap.latest.armed, 20.0, "landing and disarming")
                assert ap.malformed == 0 and ap.links_lost >= 1
        finally:
            collector.cancel()


async def test_truth_pose_is_published_on_zenoh() -> None:
    import zenoh

    from sitl_harness.truth import TruthPose, truth_key

    zport, mport = free_port(), free_port(UDP)
    config = zenoh.Config()
    config.insert_json5("mode", '"router"')
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("listen/endpoints", f'["tcp/127.0.0.1:{zport}"]')
    session = zenoh.open(config)
    poses: list[TruthPose] = []
    try:
        sub = session.declare_subscriber(
            truth_key("t1"),
            lambda sample: poses.append(TruthPose.decode(sample.payload.to_bytes())),
        )
        args = (
            "--home",
            "-5,7",
            "--yaw",
            "90",
            "--swarm",
            "t1",
            "--zenoh",
            f"tcp/127.0.0.1:{zport}",
        )
        with running_vehicle("px4", f"udpin:127.0.0.1:{mport}", 9, *args):
            await until(lambda: len(poses) >= 5, 30.0, "truth poses")
        sub.undeclare()
    finally:
        session.close()
    p = poses[-1]
    assert p.node == "9" and not p.armed
    assert (p.north_m, p.east_m, p.height_m) == pytest.approx((-5, 7, 0))
    assert p.yaw_rad == pytest.approx(math.pi / 2)
    assert all(b.t_s > a.t_s for a, b in zip(poses, poses[1:], strict=False))


@pytest.mark.parametrize(
    ("argv", "words"),
    [
        (["--mavlink", "udpin:127.0.0.1:9", "--id", "1", "--home", "x"], "--home"),
        (["--mavlink", "carrier-pigeon", "--id", "1"], "--mavlink"),
        (["--mavlink", "udpin:127.0.0.1:9", "--id", "300"], "1..250"),
        (["--mavlink", "udpin:127.0.0.1:9", "--id", "1", "--noise", "vel"], "--noise"),
    ],
)
def test_bad_options_exit_2_with_the_option_named(argv, words, capsys) -> None:
    assert swarmlink_main(["vehicle", "--flavour", "px4", *argv]) == 2
    assert words in capsys.readouterr().err
