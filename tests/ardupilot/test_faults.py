"""Faults on real ArduPilot: the daemon killed in flight (ArduPilot's own GUIDED timeout stops
the vehicle), and the autopilot killed and restarted mid-flight (the daemon sees the link go
and sends nothing to the rebooted vehicle until a pilot has it guided, armed and airborne)."""

from __future__ import annotations

import json
import math
import signal
import time
from pathlib import Path

from tests.ardupilot.daemon_proc import Fly, fly_config, records
from tests.ardupilot.sitl import GUIDED, Sitl
from tests.ardupilot.test_pilot import _arm_in_guided
from tests.ardupilot.watch import Watch


def _speed_after(watch: Watch, t_s: float) -> list[tuple[float, float]]:
    return [(t - t_s, v) for t, _, _, v in watch.positions if t >= t_s]


def test_a_killed_daemon_leaves_the_vehicle_to_its_guided_timeout(tmp_path: Path) -> None:
    sitl = Sitl(tmp_path / "sitl", instance=5).start()
    watch = Watch(sitl.gcs)
    fly = Fly(fly_config(tmp_path, sitl, "kill", flight={"arm_and_takeoff": True}),
              tmp_path / "fly.log")  # fmt: skip
    try:
        watch.wait(lambda: watch.saw_text("SWL: commanding"), 60, "the daemon's take-off",
                   fly.check)  # fmt: skip
        watch.wait(lambda: watch.positions[-1][3] > 0.4, 15, "the vehicle to fly")
        killed = time.monotonic()
        fly.stop(signal.SIGKILL)
        stopped = watch.wait(lambda: watch.positions[-1][3] < 0.05, 20, "ArduPilot to stop it")
        trace = _speed_after(watch, killed)
        flying_on_s = max(t for t, v in trace if v > 0.3)  # it kept the last velocity so long
        (tmp_path / "timing.json").write_text(
            json.dumps(
                {"killed_to_braking_s": flying_on_s, "killed_to_stopped_s": stopped - killed}
            )
        )
        # ArduPilot's GUID_TIMEOUT (3 s): the last setpoint is flown until it expires, then the
        # vehicle brakes to a hover on its own, still GUIDED and armed
        assert 2.0 < flying_on_s < 4.5, trace[:: max(1, len(trace) // 20)]
        assert watch.mode == GUIDED and watch.armed and watch.height_m > 1.0
    finally:
        fly.stop()
        watch.close()
        sitl.stop()


def test_an_autopilot_reboot_is_seen_and_the_rebooted_vehicle_is_left_alone(tmp_path: Path) -> None:
    sitl = Sitl(tmp_path / "sitl", instance=6).start()
    watch = Watch(sitl.gcs)
    cfg = fly_config(tmp_path, sitl, "reboot", flight={"arm_and_takeoff": True},
                     autopilot={"link_timeout_s": 0.5})  # fmt: skip
    fly = Fly(cfg, tmp_path / "fly.log")
    try:
        watch.wait(lambda: watch.saw_text("SWL: commanding"), 60, "the daemon's take-off",
                   fly.check)  # fmt: skip
        watch.close()
        killed = time.monotonic()
        sitl.kill()  # the autopilot dies in flight
        time.sleep(2.0)
        rebooted = time.monotonic()
        sitl.start(wipe=False)  # and comes back: disarmed, on the ground, STABILIZE
        watch = Watch(sitl.gcs)
        time.sleep(4.0)  # the daemon hears it again; the vehicle is not its to command
        assert not watch.armed and watch.mode != GUIDED
        assert not watch.saw_text("commanding again")
        _arm_in_guided(sitl, watch)  # a pilot takes off again ...
        sitl.takeoff(1.5)
        watch.wait(lambda: watch.height_m > 1.3, 30, "the pilot's take-off", fly.check)
        watch.wait(lambda: watch.saw_text("commanding again"), 20, "commanding again",
                   fly.check)  # fmt: skip  # ... and the daemon resumes by itself only now
        assert fly.stop() == 0
    finally:
        fly.stop()
        watch.close()
        sitl.stop()
    log = tmp_path / "reboot.mcap"
    events = records(log, "/event")
    lost = next(e for e in events if e["kind"] == "link_lost")
    back = next(e for e in events if e["kind"] == "link_restored")
    resumed = next(e for e in events if e["kind"] == "commanding_resumed")
    timing = {
        "killed_to_link_lost_s": lost["t_s"] - killed,
        "restart_to_link_restored_s": back["t_s"] - rebooted,
        "detection_delay_s": lost["detail"]["detection_delay_s"],
    }
    (tmp_path / "timing.json").write_text(json.dumps(timing))
    # the daemon's clock is this machine's monotonic clock, as the test's
    assert 0 < lost["t_s"] - killed <= 0.5 + 0.3  # link_timeout_s, and a watchdog tick
    commands = records(log, "/command")
    silent = [c for c in commands if lost["t_s"] <= c["t_s"] < resumed["t_s"]]
    assert not silent, silent[:3]  # nothing to the rebooted vehicle until guided, armed, airborne
    states = [s for s in records(log, "/own_state") if s["t_s"] > back["t_s"]]
    first = next(s for s in states if s["armed"] and s["mode"] == "GUIDED")
    assert first["t_s"] < resumed["t_s"] and not math.isnan(first["height_m"])
