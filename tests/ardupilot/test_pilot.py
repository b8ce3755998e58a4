"""The pilot path on real ArduPilot: a GCS on SERIAL2 takes off, the daemon (SERIAL0) waits, then
commands; the pilot's mode change stops it at once and for good; back in GUIDED it resumes.

Checked on the GCS's view (ArduPilot's own telemetry and routing: the companion's heartbeat,
texts and parameters reach the GCS through ArduPilot) and on the daemon's flight log.
"""

from __future__ import annotations

import math
import time
from pathlib import Path

from tests.ardupilot.daemon_proc import Fly, fly_config, records
from tests.ardupilot.sitl import BRAKE, GUIDED, Sitl
from tests.ardupilot.watch import Watch

STANDBY, ACTIVE = 3, 4  # MAV_STATE


def _arm_in_guided(sitl: Sitl, watch: Watch) -> None:
    """As a pilot would: GUIDED, arm (ArduPilot refuses while its pre-arm checks settle: retry)."""
    sitl.set_mode(GUIDED)
    watch.wait(lambda: watch.mode == GUIDED, 10, "GUIDED", sitl.check)
    for _ in range(30):  # one attempt a second
        if watch.armed:
            return
        sitl.arm()
        time.sleep(1.0)
    raise AssertionError("ArduPilot refused to arm for 30 s")


def test_the_pilot_takes_off_the_daemon_commands_and_yields_to_the_pilot(tmp_path: Path) -> None:
    sitl = Sitl(tmp_path / "sitl", instance=4).start()
    watch = Watch(sitl.gcs)
    fly = Fly(fly_config(tmp_path, sitl, "pilot"), tmp_path / "fly.log")
    try:
        watch.wait(lambda: (1, 191) in watch.components, 30, "the companion's heartbeat", fly.check)
        time.sleep(2.0)  # the daemon waits: disarmed, not guided
        assert not watch.saw_text("commanding")
        _arm_in_guided(sitl, watch)
        sitl.takeoff(1.5)
        watch.wait(lambda: watch.height_m > 1.3, 30, "the pilot's take-off", fly.check)
        t_cmd = watch.wait(lambda: watch.saw_text("SWL: commanding"), 20, "commanding",
                           fly.check)  # fmt: skip
        assert watch.height_m > 1.3  # the take-off was not cancelled by the setpoints
        sitl.gcs.mav.param_set_send(1, 191, b"SWL_SPEED", 0.8, 9)  # through ArduPilot's routing
        watch.wait(
            lambda: abs(watch.params.get("SWL_SPEED", 0) - 0.8) < 1e-6, 10, "SWL_SPEED echoed"
        )
        watch.wait(lambda: watch.positions[-1][3] > 0.5, 15, "the vehicle to fly the commands")
        time.sleep(2.5)  # a few companion heartbeats while it commands

        t_brake = time.monotonic()
        sitl.set_mode(BRAKE)  # the pilot takes over
        watch.wait(lambda: watch.mode == BRAKE, 5, "BRAKE")
        watch.wait(lambda: watch.saw_text("stopped commanding", t_brake), 5, "the daemon yields")
        time.sleep(3.0)  # ... and never takes the vehicle back by itself
        assert watch.mode == BRAKE and watch.positions[-1][3] < 0.1

        t_back = time.monotonic()
        sitl.set_mode(GUIDED)  # the pilot hands it back
        watch.wait(lambda: watch.saw_text("commanding again", t_back), 10, "commanding again")
        watch.wait(lambda: watch.positions[-1][3] > 0.5, 15, "the vehicle to fly again")
        assert fly.stop() == 0
    finally:
        fly.stop()
        watch.close()
        sitl.stop()

    # the companion's heartbeat: STANDBY while it waits, ACTIVE while commanding, STANDBY in BRAKE
    statuses = watch.companion_status
    assert {s for t, s in statuses if t < t_cmd - 1.5} == {STANDBY}, statuses[:10]
    assert ACTIVE in {s for t, s in statuses if t_cmd < t < t_brake}
    assert {s for t, s in statuses if t_brake + 1.5 < t < t_back} == {STANDBY}

    log = tmp_path / "pilot.mcap"
    events = records(log, "/event")
    stopped = next(e for e in events if e["kind"] == "commanding_stopped")
    resumed = next(e for e in events if e["kind"] == "commanding_resumed")
    states = records(log, "/own_state")
    t_heard = next(s["t_s"] for s in states if s["mode"] == "BRAKE")  # first heartbeat in BRAKE
    commands = records(log, "/command")
    before = [c["t_s"] for c in commands if c["t_s"] < stopped["t_s"]]
    between = [c for c in commands if stopped["t_s"] <= c["t_s"] < resumed["t_s"]]
    assert not between, between[:3]  # not one setpoint while the pilot had it
    # the stream stopped at the first own state that said BRAKE (within one control step)
    assert max(before) <= t_heard + 0.15 and stopped["t_s"] <= t_heard + 0.15
    after = [c for c in commands if c["t_s"] >= resumed["t_s"]]
    speeds = [math.hypot(c["vn_mps"], c["ve_mps"]) for c in after]
    assert speeds and max(speeds) <= 0.8 + 1e-6 and max(speeds) > 0.7  # SWL_SPEED in force
