"""MAVLink 2 signing on the autopilot link, against the built-in vehicle, over real UDP sockets.

The vehicle runs in this test's event loop (so its counters can be read) or, once, as the real
`swarmlink vehicle` process talking to pymavlink's own signing implementation. Waits are polls
with generous limits; nothing is timed.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import secrets
import socket
import time
from pathlib import Path

import pytest

from companion.autopilot.codec import MavlinkCodec, mavlink2
from companion.autopilot.errors import AutopilotTimeout, SigningKeyError
from companion.autopilot.mavlink import MavlinkAutopilot
from companion.autopilot.signing import MavlinkSigning, load_signing_key, signing_timestamp
from companion.config import drone_config
from companion.daemon import Daemon
from companion.errors import ConfigError
from companion.flightlog import read_flightlog
from sitl_harness.vehicle import VehicleServer
from swarmlink.cli import main as swarmlink_main
from tests.conftest import free_port, until
from tests.faults.mavlink_faults import running_vehicle as vehicle_in_loop
from tests.support.vehicle_process import running_vehicle

KEY = bytes.fromhex("5f0c" * 16)
OTHER_KEY = bytes.fromhex("9a1b" * 16)
ARM = mavlink2.MAV_CMD_COMPONENT_ARM_DISARM


def key_file(tmp_path: Path, key: bytes = KEY, name: str = "mavlink.key", mode: int = 0o600):
    path = tmp_path / name
    path.write_text(f"# MAVLink signing key\n{key.hex()}\n")
    path.chmod(mode)
    return path


def vehicle(
    port: int, signing: MavlinkSigning | None, flavour: str = "px4"
) -> contextlib.AbstractAsyncContextManager[VehicleServer]:
    """A built-in vehicle in this event loop on udpin:127.0.0.1:port."""
    return vehicle_in_loop(port, flavour, cls=VehicleServer, signing=signing)


# -- a signed session flies --------------------------------------------------------------------


async def test_a_signed_daemon_flies_the_vehicle_that_requires_signing(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_DGRAM)
    cfg = drone_config(
        1,
        autopilot={
            "connection": f"udpout:127.0.0.1:{port}",
            "connect_timeout_s": 20.0,
            "signing_key_file": str(key_file(tmp_path)),
        },
        radio={"spec": f"mem:signed{port}/1"},
        flight={"arm_and_takeoff": True, "takeoff_height_m": 1.0},
        log={"path": str(tmp_path / "flight.mcap"), "flush_interval_s": 0.25},
    )
    assert cfg.autopilot.require_signing  # the default: a keyed link refuses unsigned packets
    async with vehicle(port, MavlinkSigning(KEY, require=True), "ardupilot") as server:
        daemon = Daemon(cfg)
        run = asyncio.create_task(daemon.run())
        try:
            await until(lambda: run.done() or daemon.stats.setpoints >= 10, what="setpoints")
            if run.done():
                run.result()
            await until(
                lambda: server.vehicle.setpoints_received >= 5, what="setpoints at the vehicle"
            )
            v = server.vehicle
            assert v.armed and v.mode == "GUIDED" and v.height_m > 0.9
            daemon.stop("test done")
            await asyncio.wait_for(run, 30.0)
        finally:
            if not run.done():
                daemon.stop("teardown")
                await asyncio.wait_for(run, 30.0)
        await until(lambda: server.vehicle.mode == "LAND", what="the shutdown action (land)")
        vehicle_checks = dict(server.codec.signing_stats)
    # every packet each way was signed with the key and accepted; nothing else was seen
    assert vehicle_checks.keys() == {"signed"} and vehicle_checks["signed"] > 20
    assert server.malformed == 0
    stopping = [
        e for e in (r.data for r in read_flightlog(tmp_path / "flight.mcap", {"/event"}))
        if e["kind"] == "stopping"
    ]  # fmt: skip
    link = stopping[-1]["detail"]["stats"]["autopilot_link"]
    assert link["signing"] == "required" and link["malformed"] == 0
    assert link["signature_checks"].keys() == {"signed"} and link["signature_checks"]["signed"] > 20


# -- refusals ----------------------------------------------------------------------------------


async def test_an_unsigned_client_is_refused_counted_and_has_no_effect() -> None:
    port = free_port(socket.SOCK_DGRAM)
    async with vehicle(port, MavlinkSigning(KEY, require=True)) as server:
        # the unsigned client hears the vehicle (it checks nothing) but is not heard
        async with MavlinkAutopilot(
            f"udpout:127.0.0.1:{port}", command_timeout_s=0.3, command_retries=2
        ) as ap:
            await ap.wait_ready(20.0)
            with pytest.raises(AutopilotTimeout, match="did not acknowledge ARM"):
                await ap.arm()
            for _ in range(5):
                await ap.send_velocity_ne(1.0, 0.0, 0.0)
                await asyncio.sleep(0.05)
            await until(
                lambda: server.codec.signing_stats["unsigned"] >= 8, what="refusals counted"
            )
        v = server.vehicle
        assert not v.armed and v.setpoints_received == 0 and v.mode == "AUTO.LOITER"
        assert server.codec.received == 0  # not one of its packets was handled
        assert server.malformed == 0  # refusals are not counted as malformed MAVLink
        # the refused traffic does not lock out the signed companion
        async with MavlinkAutopilot(
            f"udpout:127.0.0.1:{port}", signing=MavlinkSigning(KEY)
        ) as signed:
            await signed.wait_ready(20.0)
            await signed.arm()
            assert server.vehicle.armed


async def test_a_companion_requiring_signing_refuses_an_unsigned_vehicle() -> None:
    port = free_port(socket.SOCK_DGRAM)
    async with vehicle(port, None) as server:  # an autopilot without the key
        async with MavlinkAutopilot(
            f"udpout:127.0.0.1:{port}", signing=MavlinkSigning(KEY, require=True)
        ) as ap:
            with pytest.raises(AutopilotTimeout, match="refused by the MAVLink signature check"):
                await ap.wait_ready(1.5)
            checks = ap.link_stats()["signature_checks"]
            assert checks["unsigned"] > 5 and checks.keys() == {"unsigned"}
            assert ap.latest is None and not ap.link_ok
        assert server.codec.received > 0  # the vehicle heard it (it checks nothing)
        async with MavlinkAutopilot(
            f"udpout:127.0.0.1:{port}", signing=MavlinkSigning(KEY, require=False)
        ) as lenient:  # signing without requiring it: unsigned accepted, counted
            await lenient.wait_ready(20.0)
            assert lenient.link_stats()["signature_checks"]["unsigned_accepted"] > 0


@pytest.mark.parametrize("vehicle_requires", [True, False])
async def test_a_wrong_key_is_refused_both_ways(vehicle_requires: bool) -> None:
    port = free_port(socket.SOCK_DGRAM)
    async with vehicle(port, MavlinkSigning(KEY, require=vehicle_requires)) as server:
        async with MavlinkAutopilot(
            f"udpout:127.0.0.1:{port}", signing=MavlinkSigning(OTHER_KEY)
        ) as ap:
            with pytest.raises(AutopilotTimeout, match="refused by the MAVLink signature check"):
                await ap.wait_ready(1.5)
            assert not ap.link_ok and ap.link_stats()["signature_checks"]["bad_signature"] > 0
        checks = server.codec.signing_stats
        assert checks["bad_signature"] >= 1 and checks["signed"] == 0
        assert server.codec.received == 0 and not server.vehicle.armed


async def test_replays_and_stale_streams_are_refused_fresh_streams_accepted() -> None:
    port = free_port(socket.SOCK_DGRAM)
    addr = ("127.0.0.1", port)

    def command(codec: MavlinkCodec, arm: bool) -> bytes:
        return codec.pack(codec.mav.command_long_encode(1, 1, ARM, 0, float(arm), 0, 0, 0, 0, 0, 0))

    async with vehicle(port, MavlinkSigning(KEY, require=True)) as server:
        v, checks = server.vehicle, server.codec.signing_stats
        gcs = MavlinkCodec(255, 190, MavlinkSigning(KEY, link_id=1))
        recorded_arm = command(gcs, True)
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s1:
            s1.sendto(recorded_arm, addr)
            await until(lambda: v.armed, what="armed by a signed command")
            s1.sendto(command(gcs, False), addr)
            await until(lambda: not v.armed, what="disarmed by a signed command")
        # the recorded ARM, re-sent later from another address: same stream, old timestamp
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s2:
            s2.sendto(recorded_arm, addr)
            await until(lambda: checks["replayed"] == 1, what="the replay refused")
            # a new stream whose timestamps are two minutes old (a recording of another link)
            old = MavlinkCodec(255, 190, MavlinkSigning(KEY, link_id=2), lambda: time.time() - 120)
            s2.sendto(command(old, True), addr)
            await until(lambda: checks["stale_stream"] == 1, what="the stale stream refused")
            assert not v.armed
            # a new stream with current timestamps is a legitimate new link
            s2.sendto(command(MavlinkCodec(255, 190, MavlinkSigning(KEY, link_id=3)), True), addr)
            await until(lambda: v.armed, what="armed by a new, fresh stream")
        assert checks["signed"] == 3 and checks["replayed"] == 1 and checks["stale_stream"] == 1


def test_signed_timestamps_follow_the_clock_and_never_go_back() -> None:
    clock = [1.9e9]
    tx = MavlinkCodec(1, 1, MavlinkSigning(KEY), lambda: clock[0])
    rx = MavlinkCodec(2, 191, MavlinkSigning(KEY), lambda: clock[0])

    def stamp(frame: bytes) -> int:
        return int.from_bytes(frame[-12:-6], "little")

    hb = tx.mav.heartbeat_encode(2, 12, 1, 0, 4)
    a, b = tx.pack(hb), tx.pack(hb)
    assert stamp(a) == signing_timestamp(1.9e9) and stamp(b) == stamp(a) + 1  # one tick a packet
    clock[0] += 10.0
    c = tx.pack(hb)
    assert stamp(c) == signing_timestamp(1.9e9 + 10.0)  # follows the clock when it is ahead
    clock[0] -= 3600.0  # the wall clock steps back (NTP): the timestamp does not
    d = tx.pack(hb)
    assert stamp(d) == stamp(c) + 1
    assert len(rx.feed("p", a + b + c + d)) == 4 and rx.signing_stats["signed"] == 4


# -- keys and options ----------------------------------------------------------------------------


def test_key_files_hex_or_raw_and_private(tmp_path: Path) -> None:
    assert load_signing_key(key_file(tmp_path)) == KEY
    raw = tmp_path / "raw.key"
    raw.write_bytes(secret := secrets.token_bytes(32))
    raw.chmod(0o600)
    assert load_signing_key(raw) == secret
    with pytest.raises(SigningKeyError, match="chmod 600"):
        load_signing_key(key_file(tmp_path, name="open.key", mode=0o644))
    short = tmp_path / "short.key"
    short.write_text("ab" * 31)
    short.chmod(0o600)
    with pytest.raises(SigningKeyError, match="64 hex digits"):
        load_signing_key(short)
    with pytest.raises(SigningKeyError, match="cannot read"):
        load_signing_key(tmp_path / "missing.key")
    assert "5f0c" not in repr(MavlinkSigning(KEY))  # the key never shows in logs


def test_config_and_cli_refuse_unusable_signing_settings(tmp_path: Path, capsys) -> None:
    open_key = key_file(tmp_path, name="open.key", mode=0o640)
    with pytest.raises(ConfigError, match="autopilot.signing_key_file.*chmod 600"):
        drone_config(1, autopilot={"signing_key_file": str(open_key)})
    with pytest.raises(ConfigError, match="pymavlink"):
        drone_config(
            1, autopilot={"signing_key_file": str(key_file(tmp_path)), "backend": "mavsdk"}
        )
    ok = drone_config(1, autopilot={"signing_key_file": str(key_file(tmp_path))})
    assert ok.autopilot.signing() == MavlinkSigning(KEY, require=True)
    base = ["vehicle", "--flavour", "px4", "--mavlink", "udpin:127.0.0.1:9", "--id", "1"]
    assert swarmlink_main([*base, "--signing-key", str(open_key)]) == 2
    assert "--signing-key" in (err := capsys.readouterr().err) and "chmod 600" in err
    assert swarmlink_main([*base, "--require-signing"]) == 2
    assert "--require-signing needs --signing-key" in capsys.readouterr().err


# -- pymavlink's own signing against the `swarmlink vehicle` process -----------------------------


def test_pymavlink_signing_interoperates_with_the_vehicle_process(tmp_path: Path) -> None:
    os.environ.setdefault("MAVLINK20", "1")
    from pymavlink import mavutil

    port = free_port(socket.SOCK_DGRAM)
    path = key_file(tmp_path)
    args = ("--signing-key", str(path), "--require-signing")
    with running_vehicle("px4", f"udpin:127.0.0.1:{port}", 1, *args) as proc:
        assert "signing required" in proc.wait_for_line("listening on")

        def arm(conn, tries: int):
            for attempt in range(tries):
                conn.mav.command_long_send(1, 1, ARM, attempt, 1, 0, 0, 0, 0, 0, 0)
                ack = conn.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
                if ack is not None and ack.command == ARM:
                    return ack
            return None

        unsigned = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=254)
        signed = mavutil.mavlink_connection(f"udpout:127.0.0.1:{port}", source_system=253)
        try:
            assert arm(unsigned, 3) is None  # refused: no answer, no effect
            signed.setup_signing(KEY, sign_outgoing=True, link_id=4)
            ack = arm(signed, 20)
            assert ack is not None and ack.result == mavlink2.MAV_RESULT_ACCEPTED
            assert ack.get_signed()  # the vehicle's answer carries a signature pymavlink accepts
            hb = signed.recv_match(type="HEARTBEAT", blocking=True, timeout=5.0)
            assert hb is not None and hb.base_mode & mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        finally:
            unsigned.close()
            signed.close()
        assert proc.stop() == 0
        line = proc.wait_for_line("stopped:")
    assert "unsigned=3" in line and "bad_signature" not in line, line
