"""MAVLink 2 signing with the real autopilot: the drone's key put into ArduPilot (SETUP_SIGNING,
stored with its parameters in eeprom.bin), the daemon flying with `require_signing`, and what an
unsigned sender on another port gets: nothing.

ArduPilot (libraries/GCS_MAVLink/GCS_Signing.cpp) enables one key on every port at once, signs
what it sends, and accepts unsigned packets only on its first port (SERIAL0, taken as the secure
USB link) and for RADIO_STATUS. So the signed daemon flies on SERIAL1, as a companion on a
TELEM port would; the unsigned sender is on SERIAL2.
"""

from __future__ import annotations

import os
import time
from pathlib import Path

from companion.autopilot.signing import signing_timestamp
from tests.ardupilot.daemon_proc import Fly, fly_config, records
from tests.ardupilot.sitl import BRAKE, GUIDED, Sitl
from tests.ardupilot.watch import Watch

MASK_VELOCITY = 3527


def test_signed_daemon_flies_and_unsigned_packets_on_another_port_are_refused(tmp_path: Path):
    key = os.urandom(32)
    key_file = tmp_path / "mavlink.key"
    fd = os.open(key_file, os.O_WRONLY | os.O_CREAT, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(key.hex() + "\n")
    sitl = Sitl(tmp_path / "sitl", instance=7).start()
    # ArduPilot starts a loaded key one minute past its stored timestamp: store one a minute
    # back, so its time is ours (a stream more than a minute behind it would be refused)
    stamp = signing_timestamp(time.time()) - 60 * 100_000
    sitl.gcs.mav.setup_signing_send(1, 1, key, stamp)
    watch = Watch(sitl.gcs)  # unsigned from here on: ArduPilot still talks, never listens
    cfg = fly_config(
        tmp_path, sitl, "signed", flight={"arm_and_takeoff": True},
        autopilot={"connection": f"tcp:127.0.0.1:{sitl.ports.serial1}",
                   "signing_key_file": str(key_file), "require_signing": True},
    )  # fmt: skip
    fly = Fly(cfg, tmp_path / "fly.log")
    try:
        watch.wait(lambda: watch.saw_text("SWL: commanding"), 60, "the signed daemon's take-off",
                   fly.check)  # fmt: skip
        h0 = watch.height_m
        for _ in range(100):  # an unsigned sender: climb at 2 m/s, and then BRAKE
            sitl.gcs.mav.set_position_target_local_ned_send(
                0, 1, 1, 1, MASK_VELOCITY, 0, 0, 0, 0, 0, -2.0, 0, 0, 0, 0, 0
            )
            time.sleep(0.02)
        for _ in range(3):
            sitl.set_mode(BRAKE)
            time.sleep(0.3)
        time.sleep(1.0)
        assert abs(watch.height_m - h0) < 0.15, (h0, watch.height_m)  # not one climb taken
        assert watch.mode == GUIDED and watch.saw_text("SWL: commanding")
        # the same BRAKE, signed with the drone's key, is taken: the port was listening
        sitl.gcs.setup_signing(key, sign_outgoing=True)
        sitl.set_mode(BRAKE)
        watch.wait(lambda: watch.mode == BRAKE, 5, "the signed BRAKE")
        watch.wait(lambda: watch.saw_text("stopped commanding"), 5, "the daemon to yield")
        stats = fly.stop()
        assert stats == 0
    finally:
        fly.stop()
        watch.close()
        sitl.stop()
    stopping = next(e for e in records(tmp_path / "signed.mcap", "/event")
                    if e["kind"] == "stopping")  # fmt: skip
    link = stopping["detail"]["stats"]["autopilot_link"]
    assert link["signing"] == "required", link
    # everything ArduPilot sent the daemon was signed with the key and accepted
    assert link["signature_checks"].get("signed", 0) > 500, link
    assert link["signature_checks"].get("bad_signature", 0) == 0, link
