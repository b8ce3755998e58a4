"""The daemon's answers to its ground station (`companion.ground_control`), without a network.

Real parts: the daemon's configuration schema, `DaemonParams` validation, `write_config`, and a
pymavlink backend that was never opened (its link is down, as a vehicle that went silent). The
daemon's side is what `Daemon` hands in: plain callables that record what they were given. The
same handlers over a real vehicle and a real GCS: tests/companion/test_gcs.py.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from companion.autopilot import open_autopilot
from companion.autopilot.codec import mavlink2
from companion.config import CompanionConfig, drone_config, load_config
from companion.ground_control import GroundControl
from companion.operator import MAV_CMD_HANDBACK, MAV_CMD_LAND, MAV_CMD_PAUSE, MAV_CMD_RESUME


class DaemonSide:
    """What a daemon hands a GroundControl, recording what comes back."""

    def __init__(self, cfg: CompanionConfig) -> None:
        self.cfg = cfg
        self.reconfigured: list[str] = []
        self.events: list[tuple[str, str]] = []
        self.healthy = True
        self.commanding = False

    def reconfigure(self, new_cfg: CompanionConfig, field: str) -> None:
        self.cfg = new_cfg
        self.reconfigured.append(field)

    def event(self, kind: str, message: str = "", **detail: Any) -> None:
        self.events.append((kind, message))

    def ground(self, **options: Any) -> GroundControl:
        return GroundControl(
            get_cfg=lambda: self.cfg, reconfigure=self.reconfigure,
            healthy=lambda: self.healthy, commanding=lambda: self.commanding,
            rejected=lambda: 0, event=self.event, clock=lambda: 0.0, **options,
        )  # fmt: skip


def test_a_parameter_set_reconfigures_the_daemon_and_is_saved(tmp_path: Path) -> None:
    side = DaemonSide(drone_config(1))
    path = tmp_path / "drone.toml"
    params = side.ground(config_path=path, save_params=True).params()
    assert params.set("SWL_SPEED", 0.8, "255/190") == pytest.approx(0.8)
    assert side.reconfigured == ["nominal_speed_mps"]
    assert side.cfg.task.nominal_speed_mps == pytest.approx(0.8)
    assert side.events[-1] == ("param_set", "SWL_SPEED 0.5 -> 0.8")
    assert load_config(path).task.nominal_speed_mps == pytest.approx(0.8)
    # refused: the daemon keeps its configuration, the event says why
    with pytest.raises(ValueError, match="nominal_speed_mps"):
        params.set("SWL_MAX_SPEED", 0.5, "255/190")  # below the nominal speed
    assert side.reconfigured == ["nominal_speed_mps"] and side.cfg.safety.max_speed_mps == 2.0
    assert side.events[-1][0] == "param_refused"


def test_pause_and_resume_are_acknowledged_and_said_once() -> None:
    side = DaemonSide(drone_config(1))
    ground = side.ground()
    commands = ground.commands()
    assert commands[MAV_CMD_PAUSE]([0.0] * 7) == mavlink2.MAV_RESULT_ACCEPTED
    assert commands[MAV_CMD_PAUSE]([0.0] * 7) == mavlink2.MAV_RESULT_ACCEPTED
    assert ground.paused
    assert commands[MAV_CMD_RESUME]([0.0] * 7) == mavlink2.MAV_RESULT_ACCEPTED
    assert not ground.paused
    assert [k for k, _ in side.events] == ["paused", "unpaused"]  # a repeated pause says nothing


async def test_handback_and_land_need_a_vehicle_and_pause_whatever_happens() -> None:
    side = DaemonSide(drone_config(1))
    ground = side.ground()
    commands = ground.commands()
    # before the autopilot is there: try again later
    result = await commands[MAV_CMD_HANDBACK]([0.0] * 7)
    assert result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED and ground.paused
    # a backend whose link is down: the command fails, the event says so, commanding stays off
    ground.autopilot = open_autopilot("udpout:127.0.0.1:9", "pymavlink")
    assert await commands[MAV_CMD_LAND]([0.0] * 7) == mavlink2.MAV_RESULT_FAILED
    assert side.events[-1][0] == "ground_command_failed" and "land" in side.events[-1][1]
    assert ground.paused


def test_the_heartbeat_status_says_critical_active_or_standby() -> None:
    side = DaemonSide(drone_config(1))
    ground = side.ground()
    assert ground.status() == mavlink2.MAV_STATE_STANDBY
    side.commanding = True
    assert ground.status() == mavlink2.MAV_STATE_ACTIVE
    side.healthy = False  # blind or deaf wins over commanding
    assert ground.status() == mavlink2.MAV_STATE_CRITICAL


async def test_without_a_gcs_side_events_and_estimates_go_nowhere() -> None:
    side = DaemonSide(drone_config(1))
    ground = side.ground()
    ground.start(open_autopilot("udpout:127.0.0.1:9", "mavsdk"))  # MAVSDK: no GCS side
    assert ground.operator is None
    ground.on_event("commanding_started", "")
    ground.set_neighbours([])
    await ground.close()
