"""The companion as a MAVLink component of its vehicle, seen by a ground station on another port.

Real processes: `swarmlink vehicle` with a companion port and a GCS port (routing between them
as ArduPilot does), the daemon in this process on the companion port, and a pymavlink GCS
(source system 255) on the GCS port using pymavlink's own parameter client (`param_fetch_all`,
`param_fetch_one`, `param_set_send`, PARAM_VALUE into `param_state`). Nothing is mocked.
"""

from __future__ import annotations

import asyncio
import math
import os
import socket
import threading
import time
from pathlib import Path

import pytest

from companion import protocol
from companion.config import write_config
from companion.core.types import NeighbourMessage
from companion.daemon import Daemon
from companion.operator import (
    MAV_CMD_HANDBACK,
    MAV_CMD_PAUSE,
    MAV_CMD_RESUME,
    PARAMS,
)
from radio_drivers.memory import MemoryMedium
from tests.companion.test_daemon import Procs, _config, _topics, procs  # noqa: F401 - the fixture
from tests.conftest import free_port

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402

M = mavutil.mavlink
COMPANION = (1, 191)


class Gcs:
    """A pymavlink ground station: a pump thread records what it hears, heartbeats at 2 Hz."""

    def __init__(self, port: int) -> None:
        self.conn = mavutil.mavlink_connection(
            f"udpout:127.0.0.1:{port}", source_system=255, source_component=190
        )
        self.conn.target_system, self.conn.target_component = COMPANION  # the param client's
        self.heartbeats: list[tuple[float, int, int, int]] = []  # (t, comp, type, status)
        self.texts: list[tuple[int, str]] = []
        self.acks: list[tuple[int, int]] = []
        self.named: dict[str, float] = {}
        self.param_values: list[tuple[str, float]] = []
        self.param_indexes: list[tuple[str, int, int]] = []  # (name, index, count)
        self.vehicle_mode = ""
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._pump, daemon=True)
        self._thread.start()

    def _pump(self) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            if time.monotonic() > next_hb:
                self.conn.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
                next_hb = time.monotonic() + 0.5
            msg = self.conn.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            kind, src = msg.get_type(), (msg.get_srcSystem(), msg.get_srcComponent())
            with self._lock:
                if kind == "HEARTBEAT":
                    self.heartbeats.append((time.monotonic(), src[1], msg.type, msg.system_status))
                    if src == (1, 1):
                        self.vehicle_mode = mavutil.mode_string_v10(msg)
                elif src != COMPANION:
                    continue
                elif kind == "STATUSTEXT":
                    self.texts.append((msg.severity, msg.text))
                elif kind == "COMMAND_ACK":
                    self.acks.append((msg.command, msg.result))
                elif kind == "NAMED_VALUE_FLOAT":
                    self.named[msg.name] = msg.value
                elif kind == "PARAM_VALUE":
                    self.param_values.append((msg.param_id, msg.param_value))
                    self.param_indexes.append((msg.param_id, msg.param_index, msg.param_count))

    @property
    def params(self) -> dict[str, float]:
        state = self.conn.param_state.get(COMPANION)
        return dict(state.params) if state is not None else {}

    def command(self, command: int, *params: float, target: tuple[int, int] = COMPANION) -> None:
        p = list(params) + [0.0] * (7 - len(params))
        self.conn.mav.command_long_send(target[0], target[1], command, 0, *p)

    def set_mode(self, name: str) -> None:
        mode = self.conn.mode_mapping()[name] if self.conn.mode_mapping() else None
        mode = {"GUIDED": 4, "LOITER": 5}[name] if mode is None else mode
        self.command(
            M.MAV_CMD_DO_SET_MODE, M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, mode, target=(1, 1)
        )

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self.conn.close()


async def _until(cond, what: str, run: asyncio.Task, timeout_s: float = 30.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        if run.done():
            run.result()
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        await asyncio.sleep(0.05)


def _speeds(cmds: list[dict], t0: float, t1: float = math.inf) -> list[float]:
    return [math.hypot(c["vn_mps"], c["ve_mps"]) for c in cmds if t0 < c["t_s"] < t1]


async def test_a_ground_station_sees_sets_and_commands_the_companion(
    tmp_path: Path,
    procs: Procs,  # noqa: F811
) -> None:
    port, gcs_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    procs.vehicle(port, 1, "2,2", "--gcs", f"udpin:127.0.0.1:{gcs_port}")
    cfg = _config(tmp_path, port)
    cfg_path = write_config(cfg, tmp_path / "drone.toml")
    daemon = Daemon(cfg, config_path=cfg_path, save_params=True)
    medium = MemoryMedium.named(f"solo{port}")
    medium.set_link("9", "1", range_m=3.0)  # a neighbour 3 m away (UWB-like range)
    neighbour = medium.radio("9")
    run = asyncio.create_task(daemon.run())
    gcs = Gcs(gcs_port)

    async def neighbour_9() -> None:
        await neighbour.open()
        seq = protocol.sequence_start(time.time())
        while True:
            await neighbour.send(daemon.codec.encode(NeighbourMessage(9, seq, 0.1, 0, 0, 1.0)))
            seq += 1
            await asyncio.sleep(0.2)

    talker = None
    try:
        await asyncio.wait_for(daemon.ready.wait(), 30.0)
        talker = asyncio.create_task(neighbour_9())
        await _until(lambda: daemon.stats.setpoints > 10, "commanding", run)
        # the companion's heartbeat, routed by the vehicle: an onboard controller, ACTIVE
        await _until(
            lambda: any(
                c == 191 and t == M.MAV_TYPE_ONBOARD_CONTROLLER and s == M.MAV_STATE_ACTIVE
                for _, c, t, s in gcs.heartbeats
            ),
            "an ACTIVE companion heartbeat",
            run,
        )
        await _until(lambda: any("SWL: commanding" in t for _, t in gcs.texts), "a text", run)
        # the neighbour's estimate, in plain NAMED_VALUE_FLOATs a GCS lists and graphs
        await _until(lambda: {"R9", "B9", "RSD9", "BSD9"} <= set(gcs.named), "estimates", run)
        assert 0.0 < gcs.named["R9"] < 20.0 and gcs.named["RSD9"] > 0.0
        assert -180.0 <= gcs.named["B9"] <= 180.0 and gcs.named["BSD9"] >= 0.0
        assert any("neighbour 9 heard" in t for _, t in gcs.texts)

        # the parameter protocol, through pymavlink's own client
        gcs.conn.param_fetch_all()
        names = {"SWL_AVOID", "SWL_SPEED", "SWL_D_SAFE", "SWL_MAX_SPEED", "SWL_SHUTDOWN",
                 "SWL_HYPOTHESES"}  # fmt: skip
        await _until(lambda: names <= set(gcs.params), "the parameter list", run)
        assert gcs.params["SWL_SPEED"] == pytest.approx(0.5)
        assert gcs.params["SWL_AVOID"] == 1.0
        # what is in force: the default method's hypotheses (the config leaves them unset)
        assert gcs.params["SWL_HYPOTHESES"] == daemon.brain.params.hypotheses
        gcs.conn.param_fetch_one("SWL_D_SAFE")  # by name: pymavlink sends index -1
        await _until(lambda: ("SWL_D_SAFE", pytest.approx(0.25)) in gcs.param_values, "read", run)
        # by index: the second parameter, with its index; one that is not there is named
        gcs.conn.mav.param_request_read_send(*COMPANION, b"", 1)
        second = (PARAMS[1].name, 1, len(PARAMS))
        await _until(lambda: second in gcs.param_indexes, "the parameter at index 1", run)
        gcs.conn.mav.param_request_read_send(*COMPANION, b"", 7)
        await _until(lambda: any("SWL: no parameter #7" in t for _, t in gcs.texts), "#7", run)
        # to every component (0): a list is answered in full, a set is not the companion's
        gcs.conn.mav.param_set_send(1, 0, b"SWL_SPEED", 0.3, M.MAV_PARAM_TYPE_REAL32)
        n_values = len(gcs.param_values)
        gcs.conn.mav.param_request_list_send(1, 0)
        listed = lambda: {n for n, _ in gcs.param_values[n_values:]}  # noqa: E731
        await _until(lambda: listed() == {p.name for p in PARAMS}, "the list to component 0", run)
        assert ("SWL_SPEED", pytest.approx(0.5)) in gcs.param_values[n_values:]
        assert daemon.cfg.task.nominal_speed_mps == pytest.approx(0.5)

        gcs.conn.param_set_send("SWL_SPEED", 0.8)
        await _until(lambda: gcs.params["SWL_SPEED"] == pytest.approx(0.8), "the new value", run)
        assert daemon.cfg.task.nominal_speed_mps == pytest.approx(0.8)
        flown = daemon.stats.setpoints
        await _until(lambda: daemon.stats.setpoints > flown + 10, "commands at 0.8 m/s", run)

        n_values = len(gcs.param_values)
        gcs.conn.param_set_send("SWL_SPEED", 50.0)  # out of range: refused, current echoed
        await _until(lambda: len(gcs.param_values) > n_values, "the echo", run)
        assert gcs.param_values[-1] == ("SWL_SPEED", pytest.approx(0.8))
        assert daemon.cfg.task.nominal_speed_mps == pytest.approx(0.8)
        gcs.conn.param_set_send("SWL_MAX_SPEED", 0.5)  # below the nominal speed: refused too
        gcs.conn.param_set_send("SWL_NOPE", 1.0)  # unknown: no PARAM_VALUE, a text
        await _until(lambda: any("no parameter SWL_NOPE" in t for _, t in gcs.texts), "", run)
        assert not [n for n, _ in gcs.param_values if n == "SWL_NOPE"]
        assert daemon.cfg.safety.max_speed_mps == 2.0
        assert any("SWL_SPEED refused" in t for _, t in gcs.texts)

        # pause and resume: acknowledged, commanding stops and comes back
        gcs.command(MAV_CMD_PAUSE)
        await _until(lambda: (MAV_CMD_PAUSE, M.MAV_RESULT_ACCEPTED) in gcs.acks, "pause ack", run)
        paused_at = daemon.stats.setpoints
        await asyncio.sleep(1.0)
        assert daemon.stats.setpoints == paused_at and daemon.paused
        gcs.command(31015)  # a command the companion does not know: still answered
        await _until(lambda: (31015, M.MAV_RESULT_UNSUPPORTED) in gcs.acks, "unsupported", run)
        gcs.command(MAV_CMD_RESUME)
        await _until(lambda: daemon.stats.setpoints > paused_at + 5, "resumed", run)

        # the pilot always wins: a mode change from the GCS stops commanding at once
        gcs.set_mode("LOITER")
        await _until(lambda: daemon.autopilot.mode == "LOITER", "LOITER", run)
        stopped_at = daemon.stats.setpoints
        t_loiter = daemon.clock()
        await asyncio.sleep(2.0)
        assert daemon.stats.setpoints <= stopped_at + 1  # at most one already under way
        assert gcs.vehicle_mode == "LOITER" and daemon.autopilot.mode == "LOITER"  # not taken back
        await _until(lambda: _last_companion_status(gcs) == M.MAV_STATE_STANDBY, "STANDBY", run)
        gcs.set_mode("GUIDED")  # the pilot gives it back: the daemon resumes
        await _until(lambda: daemon.stats.setpoints > stopped_at + 5, "resumed in GUIDED", run)

        # hand back from the GCS: IN_PROGRESS, then ACCEPTED once the vehicle is in LOITER
        gcs.command(MAV_CMD_HANDBACK)
        await _until(
            lambda: (MAV_CMD_HANDBACK, M.MAV_RESULT_ACCEPTED) in gcs.acks, "handback ack", run
        )
        assert (MAV_CMD_HANDBACK, M.MAV_RESULT_IN_PROGRESS) in gcs.acks
        assert daemon.autopilot.mode == "LOITER" and daemon.paused
    finally:
        if talker is not None:
            talker.cancel()
        gcs.close()
        daemon.stop("test done")
        await asyncio.wait_for(run, 30.0)
        await neighbour.close()

    events = _topics(tmp_path / "flight-1.mcap", "/event")
    kinds = [e["kind"] for e in events]
    assert "commanding_started" in kinds and kinds.index("commanding_started") < kinds.index(
        "param_set"
    )
    set_events = [e for e in events if e["kind"] == "param_set"]
    # the nominal speed in force from the set on: every command the task rule kept flies it
    t_set = set_events[0]["t_s"]
    t_paused = next(
        e["t_s"] for e in events if e["kind"] == "commanding_stopped" and e["t_s"] > t_set
    )
    kept = [c for c in _topics(tmp_path / "flight-1.mcap", "/command")
            if c["rule"] == "NONE" and t_set < c["t_s"] < t_paused]  # fmt: skip
    assert len(kept) >= 5 and all(abs(v - 0.8) < 0.02 for v in _speeds(kept, t_set)), kept
    assert set_events[0]["detail"]["name"] == "SWL_SPEED" and set_events[0]["detail"]["new"] == 0.8
    assert set_events[0]["detail"]["source"] == "255/190"
    refused = [e["detail"]["name"] for e in events if e["kind"] == "param_refused"]
    assert refused == ["SWL_SPEED", "SWL_MAX_SPEED"]
    stopped = [e for e in events if e["kind"] == "commanding_stopped"]
    assert [e["message"] for e in stopped][:2] == ["paused", "not_guided"]
    loiter_cmds = [c for c in _topics(tmp_path / "flight-1.mcap", "/command")
                   if t_loiter + 0.3 < c["t_s"] < t_loiter + 2.0]  # fmt: skip
    assert not loiter_cmds
    # written back to the config file (the --save-params option)
    assert "nominal_speed_mps = 0.8" in cfg_path.read_text()


def _last_companion_status(gcs: Gcs) -> int | None:
    hbs = [h for h in gcs.heartbeats if h[1] == 191]
    return hbs[-1][3] if hbs else None


async def test_a_pilots_takeoff_is_never_overridden(
    tmp_path: Path,
    procs: Procs,  # noqa: F811
) -> None:
    # flight.arm_and_takeoff = false: the pilot (here a GCS) sets GUIDED, arms and sends
    # NAV_TAKEOFF; the built-in vehicle lets a setpoint override a take-off, as ArduPilot does,
    # so the daemon must wait until the take-off is finished before it commands
    port, gcs_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    procs.vehicle(port, 1, "2,2", "--gcs", f"udpin:127.0.0.1:{gcs_port}")
    cfg = _config(tmp_path, port, flight={"arm_and_takeoff": False})
    daemon = Daemon(cfg)
    run = asyncio.create_task(daemon.run())
    gcs = Gcs(gcs_port)
    try:
        await asyncio.wait_for(daemon.ready.wait(), 30.0)
        gcs.set_mode("GUIDED")
        await _until(lambda: daemon.autopilot.mode == "GUIDED", "GUIDED", run)
        gcs.command(M.MAV_CMD_COMPONENT_ARM_DISARM, 1, target=(1, 1))
        await _until(lambda: daemon.autopilot.armed, "armed", run)
        t_armed = daemon.clock()
        await asyncio.sleep(1.0)  # armed on the ground in GUIDED: the daemon must not command
        assert daemon.stats.setpoints == 0
        gcs.command(M.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, math.nan, 0, 0, 2.0, target=(1, 1))
        await _until(lambda: daemon.stats.setpoints > 20, "commanding after the take-off", run)
    finally:
        gcs.close()
        daemon.stop("test done")
        await asyncio.wait_for(run, 30.0)
    log_path = tmp_path / "flight-1.mcap"
    cmds, states = _topics(log_path, "/command"), _topics(log_path, "/own_state")
    first = cmds[0]["t_s"]
    before = [s for s in states if t_armed < s["t_s"] <= first]
    # the take-off ran to its end (2 m) before the first setpoint
    assert before and max(s["height_m"] for s in before) > 1.9, before[-3:]
    kinds = [e["kind"] for e in _topics(log_path, "/event")]
    assert "commanding_stopped" not in kinds[: kinds.index("commanding_started")]
    waits = [e["message"] for e in _topics(log_path, "/event") if e["kind"] == "waiting"]
    assert "not_airborne" in waits, waits


def test_the_vehicles_gcs_port_reports_a_fence_naks_ftp_and_routes(procs: Procs) -> None:  # noqa: F811
    # what MAVProxy met on connecting: a geofence present and healthy (no "fence breach"), an
    # answer to its file-transfer request (a NAK, so it falls back to PARAM_REQUEST_LIST)
    port, gcs_port = free_port(socket.SOCK_DGRAM), free_port(socket.SOCK_DGRAM)
    procs.vehicle(port, 1, "2,2", "--gcs", f"udpin:127.0.0.1:{gcs_port}")
    gcs = mavutil.mavlink_connection(f"udpout:127.0.0.1:{gcs_port}", source_system=255)
    companion = mavutil.mavlink_connection(
        f"udpout:127.0.0.1:{port}", source_system=1, source_component=191
    )
    try:
        gcs.mav.heartbeat_send(M.MAV_TYPE_GCS, M.MAV_AUTOPILOT_INVALID, 0, 0, 0)
        status = gcs.recv_match(type="SYS_STATUS", blocking=True, timeout=10)
        fence = M.MAV_SYS_STATUS_GEOFENCE
        assert status.onboard_control_sensors_present & fence
        assert status.onboard_control_sensors_health & fence
        open_ro = bytes([7, 0, 0, 4, 12, 0, 0, 0]) + bytes(4) + b"@PARAM/param.pck"
        gcs.mav.file_transfer_protocol_send(0, 1, 1, list(open_ro.ljust(251, b"\0")))
        nak = gcs.recv_match(type="FILE_TRANSFER_PROTOCOL", blocking=True, timeout=10)
        payload = bytes(nak.payload)
        assert payload[3] == 129 and payload[5] == 4 and payload[12] == 10  # NAK: not found
        assert int.from_bytes(payload[0:2], "little") == 8  # answers sequence 7
        # routing: the companion's heartbeat reaches the GCS port; a GCS command to (1, 191)
        # reaches the companion's port and not the vehicle (it would ACK it)
        deadline = time.monotonic() + 10
        seen = None
        while seen is None and time.monotonic() < deadline:
            companion.mav.heartbeat_send(M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID,
                                         0, 0, M.MAV_STATE_STANDBY)  # fmt: skip
            hb = gcs.recv_match(type="HEARTBEAT", blocking=True, timeout=0.5)
            if hb is not None and hb.get_srcComponent() == 191:
                seen = hb
        assert seen is not None and seen.type == M.MAV_TYPE_ONBOARD_CONTROLLER
        gcs.mav.command_long_send(1, 191, MAV_CMD_PAUSE, 0, 0, 0, 0, 0, 0, 0, 0)
        cmd = companion.recv_match(type="COMMAND_LONG", blocking=True, timeout=10)
        assert cmd is not None and (cmd.command, cmd.target_component) == (MAV_CMD_PAUSE, 191)
        assert cmd.get_srcSystem() == 255
        ack = gcs.recv_match(type="COMMAND_ACK", blocking=True, timeout=1.0)
        assert ack is None  # the vehicle did not take it for itself
    finally:
        gcs.close()
        companion.close()
