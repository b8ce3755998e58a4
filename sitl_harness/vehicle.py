"""The built-in autopilot: one simulated multicopter speaking MAVLink 2 like ArduPilot or PX4.

`swarmlink vehicle --flavour ardupilot|px4 --mavlink ENDPOINT --id N --home NORTH,EAST` runs one
vehicle as its own process. It steps `sitl_harness.dynamics.step` (the batch simulator's model)
and answers what pymavlink clients, ground stations and MAVSDK ask of a real autopilot:
HEARTBEAT (type, autopilot, base/custom mode, armed), SYS_STATUS (a geofence present and healthy,
as ArduPilot reports it), ATTITUDE, LOCAL_POSITION_NED,
GLOBAL_POSITION_INT, EXTENDED_SYS_STATE, optional DISTANCE_SENSOR; COMMAND_LONG/INT arm/disarm,
take-off, land, set mode, REQUEST_MESSAGE (AUTOPILOT_VERSION, HOME_POSITION), SET_MESSAGE_INTERVAL,
each with a COMMAND_ACK; SET_POSITION_TARGET_LOCAL_NED in LOCAL_NED, BODY_NED, BODY_OFFSET_NED
(on ArduPilot a setpoint in GUIDED overrides a take-off under way, as ArduPilot does); MAVLink
FTP requests get a NAK. With `--gcs ENDPOINT` it has a second MAVLink port and routes between
its ports as ArduPilot does (routes learned by system/component id), so a ground station on one
and the companion on the other hear each other.
ArduPilot GUIDED stops 3 s after the last setpoint; PX4 leaves OFFBOARD (to AUTO.LOITER) 1 s
after it. Malformed MAVLink is ignored and counted. With `--signing-key FILE` it signs what it
sends and checks what it receives (MAVLink 2 signing; `--require-signing` refuses unsigned
packets, as an autopilot with signing enforced does); refusals are counted per reason and printed
when it stops. This module is the wire and the process; the autopilot's decisions are in
`sitl_harness.vehicle_model` (pure, on any clock).

Transport: the vehicle is the side that listens, like ArduPilot SITL's TCP 5760: give it
`tcpin:127.0.0.1:PORT` or `udpin:127.0.0.1:PORT` and point the companion at `tcp:`/`udpout:` the
same port (over UDP it answers whoever was heard in the last 5 s). `udpout:HOST:PORT` also works,
for a companion that listens on `udpin:` (as PX4 SITL sends to 14540).

LOCAL_POSITION_NED is reported in the shared arena frame (north/east metres from the arena
origin, `--home` is where the vehicle starts), so several vehicles share one frame; GLOBAL_POSITION
_INT places that origin at 52.0 N 4.37 E, 45 m above sea level. With `--zenoh` it publishes its
true pose (`TruthPose`) on `truth_key(swarm, str(id))`; without it, zenoh is never touched.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import math
import re
import signal
import sys
import time
from collections.abc import Hashable
from typing import Any

import numpy as np

from companion.autopilot import modes
from companion.autopilot.codec import MavlinkCodec, mavlink2
from companion.autopilot.connection import parse_endpoint
from companion.autopilot.errors import EndpointError, SigningKeyError
from companion.autopilot.signing import MavlinkSigning
from companion.autopilot.transport import MavlinkTransport
from companion.core.frames import body_to_ne, wrap_angle
from ground.geo import ne_to_lat_lon
from sitl_harness.errors import ParameterError
from sitl_harness.truth import TruthPose, truth_key
from sitl_harness.vehicle_model import (
    ACCEPTED,
    DENIED,
    FAILED,
    ORIGIN_ALT_AMSL_M,
    ORIGIN_LAT_DEG,
    ORIGIN_LON_DEG,
    UNSUPPORTED,
    Noise,
    SimVehicle,
    VehicleConfig,
)

__all__ = ["Noise", "SimVehicle", "VehicleConfig", "VehicleServer", "configure", "run"]

log = logging.getLogger(__name__)

_SENSORS = 0b1111 | (1 << 5) | (1 << 10) | (1 << 11) | (1 << 12) | (1 << 15) | (1 << 21)
#: like ArduPilot: a geofence is present and healthy (not enabled); a GCS reads a missing health
#: bit as a fence breach
_SENSORS_PRESENT = _SENSORS | mavlink2.MAV_SYS_STATUS_GEOFENCE
_FTP_NAK, _FTP_OPEN_RO, _FTP_LIST_DIR = 129, 4, 3
_FTP_ERR_UNKNOWN_COMMAND, _FTP_ERR_FILE_NOT_FOUND = 7, 10

#: message id -> default rate (Hz) per flavour; ArduPilot streams only what it is asked for
_DEFAULT_RATES = {
    "ardupilot": {mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 1.0},
    "px4": {
        mavlink2.MAVLINK_MSG_ID_SYS_STATUS: 1.0,
        mavlink2.MAVLINK_MSG_ID_ATTITUDE: 20.0,
        mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED: 20.0,
        mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: 5.0,
        mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: 2.0,
        mavlink2.MAVLINK_MSG_ID_HOME_POSITION: 0.5,
    },
}
_STREAMABLE = {
    mavlink2.MAVLINK_MSG_ID_SYS_STATUS,
    mavlink2.MAVLINK_MSG_ID_ATTITUDE,
    mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED,
    mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
    mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE,
    mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
    mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR,
}
_ONCE_ONLY = {mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION}


class VehicleServer:
    """Runs a SimVehicle on a MAVLink endpoint: physics, streams, commands, truth on zenoh."""

    def __init__(self, cfg: VehicleConfig, clock: Any = time.monotonic):
        self.cfg = cfg
        self.clock = clock
        self.vehicle = SimVehicle(cfg, clock())
        self.codec = MavlinkCodec(cfg.system_id, mavlink2.MAV_COMP_ID_AUTOPILOT1, cfg.signing)
        endpoints = [cfg.endpoint] + ([cfg.gcs_endpoint] if cfg.gcs_endpoint is not None else [])
        #: one transport per MAVLink port (0: the companion's, 1: the ground station's)
        self.links = [self._link(i, ep) for i, ep in enumerate(endpoints)]
        self.transport = self.links[0]
        self.routes: dict[tuple[int, int], set[int]] = {}  #: (system, component) -> links
        self.forwarded = 0
        self.rng = np.random.default_rng([cfg.seed, cfg.system_id])
        defaults = dict(_DEFAULT_RATES[cfg.flavour])
        if cfg.distance_sensor:
            defaults[mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR] = 10.0
        #: per port, message id -> rate (Hz): like ArduPilot, a port gets the streams asked for
        #: on that port (SET_MESSAGE_INTERVAL / REQUEST_DATA_STREAM received there)
        self.port_rates_hz: list[dict[int, float]] = [dict(defaults) for _ in self.links]
        self._next_due: list[dict[int, float]] = [{} for _ in self.links]
        self._rx_link = 0  #: the port the message being handled arrived on
        self.ignored = 0  # valid MAVLink that this vehicle does not act on

    def _link(self, index: int, endpoint: Any) -> MavlinkTransport:
        return MavlinkTransport(
            endpoint,
            lambda peer, data: self._on_bytes(index, (index, peer), data),
            lambda peer: self.codec.drop_peer((index, peer)),
            udp_peer_timeout_s=5.0,
        )

    @property
    def malformed(self) -> int:
        return self.codec.malformed

    @property
    def stray(self) -> int:
        return self.codec.stray

    @property
    def rates_hz(self) -> dict[int, float]:
        """The streams of the companion's port (port 0)."""
        return self.port_rates_hz[0]

    # -- receiving --------------------------------------------------------------------------

    def _on_bytes(self, link: int, peer: Hashable, data: bytes) -> None:
        for msg in self.codec.feed(peer, data):
            try:
                if self._route(link, msg):
                    self._rx_link = link
                    self._handle(msg)
            except Exception:  # a bad message must never stop the vehicle
                log.exception("vehicle %d: error handling %s", self.cfg.system_id, msg.get_type())

    def _route(self, link: int, msg: Any) -> bool:
        """Forward between ports as ArduPilot does; True if the vehicle itself should act.

        Routes are learned from each message's source (system, component). A message with no
        target, or a broadcast one, goes to every other port; a targeted one to the ports where
        its target was heard (component 0: any component of that system). Messages for this
        vehicle (its system, component 0 or 1) are handled here.
        """
        src = (msg.get_srcSystem(), msg.get_srcComponent())
        self.routes.setdefault(src, set()).add(link)
        system = getattr(msg, "target_system", None)
        component = getattr(msg, "target_component", 0) or 0
        if len(self.links) > 1:
            if system is None or system == 0:
                out = set(range(len(self.links)))
            else:
                out = {
                    i
                    for (s, c), links in self.routes.items()
                    if s == system and (component == 0 or c == component)
                    for i in links
                }
            out.discard(link)
            if out:
                data = bytes(msg.get_msgbuf())
                for i in out:
                    self.links[i].send(data)
                    self.forwarded += 1
        return system is None or self._for_me(system, component)

    def _for_me(self, system: int, component: int | None = None) -> bool:
        return system in (0, self.cfg.system_id) and component in (None, 0, 1)

    def _handle(self, msg: Any) -> None:
        kind, now = msg.get_type(), self.clock()
        v = self.vehicle
        if kind in ("COMMAND_LONG", "COMMAND_INT"):
            if self._for_me(msg.target_system, msg.target_component):
                self._command(msg, now)
        elif kind == "SET_POSITION_TARGET_LOCAL_NED":
            if self._for_me(msg.target_system, msg.target_component):
                v.setpoint_local_ned(msg, now)
        elif kind == "SET_MODE":
            if self._for_me(msg.target_system):
                name = modes.mode_name(self.cfg.flavour, msg.custom_mode)
                if not name.startswith("MODE("):
                    v.set_mode(name, now)
        elif kind == "REQUEST_DATA_STREAM":
            if self._for_me(msg.target_system, msg.target_component):
                rate = float(msg.req_message_rate) if msg.start_stop else 0.0
                for mid in (30, 32, 33, 1):
                    self.port_rates_hz[self._rx_link][mid] = rate
        elif kind in ("PARAM_REQUEST_READ", "PARAM_REQUEST_LIST", "PARAM_SET"):
            if self._for_me(msg.target_system, msg.target_component):
                self._param(msg)
        elif kind == "FILE_TRANSFER_PROTOCOL":
            if self._for_me(msg.target_system, msg.target_component):
                self._ftp_nak(msg)
        elif kind == "TIMESYNC":
            if msg.tc1 == 0:
                self._send(self.codec.mav.timesync_encode(time.monotonic_ns(), msg.ts1))
        elif kind == "PING":
            if msg.target_system == 0:
                self._send(
                    self.codec.mav.ping_encode(
                        msg.time_usec, msg.seq, msg.get_srcSystem(), msg.get_srcComponent()
                    )
                )
        else:
            self.ignored += 1

    def _ftp_nak(self, msg: Any) -> None:
        """MAVLink FTP is not served: NAK every request (a GCS then falls back, e.g. to
        PARAM_REQUEST_LIST); a file open or listing says "file not found"."""
        req = bytes(msg.payload)
        seq = int.from_bytes(req[0:2], "little") if len(req) >= 2 else 0
        session = req[2] if len(req) > 2 else 0
        opcode = req[3] if len(req) > 3 else 0
        error = (
            _FTP_ERR_FILE_NOT_FOUND
            if opcode in (_FTP_OPEN_RO, _FTP_LIST_DIR)
            else _FTP_ERR_UNKNOWN_COMMAND
        )
        header = ((seq + 1) & 0xFFFF).to_bytes(2, "little") + bytes(
            [session, _FTP_NAK, 1, opcode, 0, 0]
        )
        payload = header + bytes(4) + bytes([error])
        self._send(
            self.codec.mav.file_transfer_protocol_encode(
                0, msg.get_srcSystem(), msg.get_srcComponent(), list(payload.ljust(251, b"\0"))
            )
        )

    def _param(self, msg: Any) -> None:
        """The parameter protocol over the small table in DEFAULT_PARAMS (REAL32 values)."""
        table = self.vehicle.params
        names = list(table)
        kind = msg.get_type()
        if kind == "PARAM_REQUEST_LIST":
            wanted = names
        else:
            name = msg.param_id.rstrip("\x00") if isinstance(msg.param_id, str) else ""
            if kind == "PARAM_REQUEST_READ" and msg.param_index >= 0:
                name = names[msg.param_index] if msg.param_index < len(names) else ""
            if name not in table:
                return  # real autopilots stay silent about unknown parameters
            if kind == "PARAM_SET":
                if not math.isfinite(msg.param_value):
                    return
                table[name] = float(msg.param_value)
            wanted = [name]
        for name in wanted:
            self._send(
                self.codec.mav.param_value_encode(
                    name.encode(), table[name], mavlink2.MAV_PARAM_TYPE_REAL32,
                    len(names), names.index(name),
                )
            )  # fmt: skip

    def _command(self, msg: Any, now: float) -> None:
        """COMMAND_LONG / COMMAND_INT: act, then always answer with a COMMAND_ACK."""
        names = ("param1", "param2", "param3", "param4")
        tail = (
            ("x", "y", "z") if msg.get_type() == "COMMAND_INT" else ("param5", "param6", "param7")
        )
        p = [float(getattr(msg, n)) for n in names + tail]
        try:
            result = self._execute(msg.command, p, now)
        except Exception:
            log.exception("vehicle %d: command %d failed", self.cfg.system_id, msg.command)
            result = FAILED
        self._send(
            self.codec.mav.command_ack_encode(
                msg.command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()
            )
        )

    def _execute(self, cmd: int, p: list[float], now: float) -> int:
        v = self.vehicle
        if cmd == mavlink2.MAV_CMD_COMPONENT_ARM_DISARM:
            return v.arm(p[0] > 0.5, _int(p[1]) == 21196, now)
        if cmd == mavlink2.MAV_CMD_NAV_TAKEOFF:
            return v.takeoff(p[6])
        if cmd == mavlink2.MAV_CMD_NAV_LAND:
            return v.set_mode(modes.LAND_MODE[self.cfg.flavour], now) if v.armed else DENIED
        if cmd == mavlink2.MAV_CMD_DO_SET_MODE:
            return self._do_set_mode(p, now)
        if cmd == mavlink2.MAV_CMD_SET_MESSAGE_INTERVAL:
            return self._set_interval(_int(p[0]), p[1])
        if cmd == mavlink2.MAV_CMD_REQUEST_MESSAGE:
            return self._request_message(_int(p[0]))
        if cmd == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return self._request_message(mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
        if cmd == mavlink2.MAV_CMD_GET_HOME_POSITION:
            return self._request_message(mavlink2.MAVLINK_MSG_ID_HOME_POSITION)
        return UNSUPPORTED

    def _do_set_mode(self, p: list[float], now: float) -> int:
        if not _int(p[0]) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
            return UNSUPPORTED
        if self.cfg.flavour == "px4":
            name = modes.px4_mode_from_command(_int(p[1]), _int(p[2]))
        else:
            name = modes.mode_name("ardupilot", _int(p[1]))
            name = None if name.startswith("MODE(") else name
        if name is None:
            return DENIED
        return self.vehicle.set_mode(name, now)

    def _set_interval(self, msg_id: int, interval_us: float) -> int:
        if msg_id not in _STREAMABLE:
            return UNSUPPORTED
        if msg_id == mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR and not self.cfg.distance_sensor:
            return UNSUPPORTED
        if math.isnan(interval_us):
            return DENIED
        rates = self.port_rates_hz[self._rx_link]  # the asking port's streams only
        if interval_us < 0:
            rates[msg_id] = 0.0
        elif interval_us == 0:
            rates[msg_id] = _DEFAULT_RATES[self.cfg.flavour].get(msg_id, 0.0)
        else:
            rates[msg_id] = min(1e6 / interval_us, self.cfg.rate_hz)
        self._next_due[self._rx_link].pop(msg_id, None)
        return ACCEPTED

    def _request_message(self, msg_id: int) -> int:
        if msg_id not in _STREAMABLE | _ONCE_ONLY:
            return UNSUPPORTED
        msg = self._message(msg_id, self.clock())
        if msg is None:
            return UNSUPPORTED
        self._send(msg)
        return ACCEPTED

    # -- sending ----------------------------------------------------------------------------

    def _send(self, msg: Any) -> None:
        data = self.codec.pack(msg)
        for link in self.links:  # the vehicle's own messages go out on every port
            link.send(data)

    def _n(self, sigma: float) -> float:
        return float(self.rng.normal(0.0, sigma)) if sigma > 0 else 0.0

    def _message(self, msg_id: int, now: float) -> Any:
        """Build one telemetry message from the current state (with the configured noise)."""
        v, mav, noise = self.vehicle, self.codec.mav, self.cfg.noise
        ms = int((now - v.boot_s) * 1000) & 0xFFFFFFFF
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            state = mavlink2.MAV_STATE_ACTIVE if v.armed else mavlink2.MAV_STATE_STANDBY
            autopilot = (
                mavlink2.MAV_AUTOPILOT_ARDUPILOTMEGA
                if self.cfg.flavour == "ardupilot"
                else mavlink2.MAV_AUTOPILOT_PX4
            )
            return mav.heartbeat_encode(
                mavlink2.MAV_TYPE_QUADROTOR, autopilot, v.base_mode(), v.custom_mode(), state
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_SYS_STATUS:
            return mav.sys_status_encode(
                _SENSORS_PRESENT, _SENSORS, _SENSORS_PRESENT, 150, 12600, 500, 100,
                0, 0, 0, 0, 0, 0,
            )  # fmt: skip
        if msg_id == mavlink2.MAVLINK_MSG_ID_ATTITUDE:
            a_body = body_to_ne(v.accel_ne, -v.yaw_rad)  # (forward, right) acceleration
            pitch = -math.atan2(float(a_body[0]), 9.81)
            roll = math.atan2(float(a_body[1]), 9.81)
            yaw = float(wrap_angle(v.yaw_rad + self._n(noise.yaw_rad)))
            return mav.attitude_encode(ms, roll, pitch, yaw, 0.0, 0.0, v.yaw_rate)
        if msg_id == mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED:
            return mav.local_position_ned_encode(
                ms,
                v.pos_ne[0] + self._n(noise.pos_m),
                v.pos_ne[1] + self._n(noise.pos_m),
                -(v.height_m + self._n(noise.height_m)),
                v.vel_ne[0] + self._n(noise.vel_mps),
                v.vel_ne[1] + self._n(noise.vel_mps),
                -v.vz_up,
            )
        if msg_id == mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT:
            n = v.pos_ne[0] + self._n(noise.pos_m)
            e = v.pos_ne[1] + self._n(noise.pos_m)
            lat, lon = _geodetic(n, e)
            h = v.height_m + self._n(noise.height_m)
            hdg = int(round(math.degrees(v.yaw_rad) % 360 * 100)) % 36000
            return mav.global_position_int_encode(
                ms, lat, lon, int((ORIGIN_ALT_AMSL_M + h) * 1000), int(h * 1000),
                int(v.vel_ne[0] * 100), int(v.vel_ne[1] * 100), int(-v.vz_up * 100), hdg,
            )  # fmt: skip
        if msg_id == mavlink2.MAVLINK_MSG_ID_EXTENDED_SYS_STATE:
            return mav.extended_sys_state_encode(0, v.landed_state())
        if msg_id == mavlink2.MAVLINK_MSG_ID_HOME_POSITION:
            hn, he = self.cfg.home_ne_m
            lat, lon = _geodetic(hn, he)
            return mav.home_position_encode(
                lat, lon, int(ORIGIN_ALT_AMSL_M * 1000), hn, he, 0.0, [1, 0, 0, 0], 0, 0, 0,
            )  # fmt: skip
        if msg_id == mavlink2.MAVLINK_MSG_ID_DISTANCE_SENSOR:
            cm = int(round(max(0.0, v.height_m + self._n(noise.height_m)) * 100))
            return mav.distance_sensor_encode(
                ms, 1, 4000, min(max(cm, 1), 4000), mavlink2.MAV_DISTANCE_SENSOR_LASER, 0,
                mavlink2.MAV_SENSOR_ROTATION_PITCH_270, 0,
            )  # fmt: skip
        if msg_id == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            caps = (
                mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
                | mavlink2.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
                | mavlink2.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
                | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            )
            version = (
                (4 << 24 | 6 << 16) if self.cfg.flavour == "ardupilot" else (1 << 24 | 15 << 16)
            )
            return mav.autopilot_version_encode(
                caps, version, 0, 0, 0, [0] * 8, [0] * 8, [0] * 8, 0, 0, self.cfg.system_id
            )
        return None

    def _stream(self, now: float) -> None:
        built: dict[int, bytes | None] = {}  # one message per id and tick, whatever the ports
        ports = zip(self.links, self.port_rates_hz, self._next_due, strict=True)
        for link, rates, next_due in ports:
            for msg_id, rate in list(rates.items()):
                if rate <= 0:
                    continue
                due = next_due.get(msg_id, now)
                if now >= due:
                    if msg_id not in built:
                        msg = self._message(msg_id, now)
                        built[msg_id] = None if msg is None else self.codec.pack(msg)
                    data = built[msg_id]
                    if data is not None:
                        link.send(data)
                    next_due[msg_id] = max(due + 1.0 / rate, now)

    def _flush_texts(self) -> None:
        for severity, text in self.vehicle.texts:
            self._send(self.codec.mav.statustext_encode(severity, text.encode()[:50], 0, 0))
        self.vehicle.texts.clear()

    # -- running ----------------------------------------------------------------------------

    def truth(self, now: float) -> TruthPose:
        v = self.vehicle
        return TruthPose(
            node=str(self.cfg.system_id),
            t_s=now,
            north_m=float(v.pos_ne[0]),
            east_m=float(v.pos_ne[1]),
            height_m=float(v.height_m),
            yaw_rad=float(v.yaw_rad),
            vn_mps=float(v.vel_ne[0]),
            ve_mps=float(v.vel_ne[1]),
            armed=v.armed,
        )

    async def run(self, stop: asyncio.Event, ready: asyncio.Event | None = None) -> None:
        """Serve until `stop` is set."""
        for link in self.links:
            await link.start()
        publisher = None
        session = None
        try:
            if self.cfg.zenoh is not None:
                session, publisher = await asyncio.to_thread(_open_zenoh, self.cfg)
            if ready is not None:
                ready.set()
            period = 1.0 / self.cfg.rate_hz
            last = self.clock()
            next_hb = last
            next_truth = last
            last_status = (self.vehicle.armed, self.vehicle.mode)
            while not stop.is_set():
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), period)
                now = self.clock()
                self.vehicle.step(now, min(max(now - last, 1e-4), 0.2))
                last = now
                status = (self.vehicle.armed, self.vehicle.mode)
                if now >= next_hb or status != last_status:  # at once on a change, as PX4 does
                    last_status = status
                    self._send(self._message(mavlink2.MAVLINK_MSG_ID_HEARTBEAT, now))
                    next_hb += 1.0 if now - next_hb < 1.0 else now - next_hb + 1.0
                self._stream(now)
                self._flush_texts()
                if publisher is not None and now >= next_truth:
                    publisher.put(self.truth(now).encode())
                    next_truth = max(next_truth + 1.0 / self.cfg.truth_rate_hz, now)
        finally:
            if session is not None:
                with contextlib.suppress(Exception):
                    publisher.undeclare()
                session.close()
            for link in self.links:
                await link.close()


def _counts(counter: dict[str, int]) -> str:
    """`reason=n,...` for a stop line (`-` when empty)."""
    return ",".join(f"{k}={v}" for k, v in sorted(counter.items())) or "-"


def _int(value: float) -> int:
    """A command parameter as an integer (NaN, "unused" in MAVLink, and infinities are 0)."""
    return int(value) if math.isfinite(value) else 0


def _geodetic(north_m: float, east_m: float) -> tuple[int, int]:
    """Arena metres to GLOBAL_POSITION_INT lat/lon (degE7), flat earth around the origin."""
    lat, lon = ne_to_lat_lon(north_m, east_m, (ORIGIN_LAT_DEG, ORIGIN_LON_DEG))
    return int(round(lat * 1e7)), int(round(lon * 1e7))


def _open_zenoh(cfg: VehicleConfig) -> tuple[Any, Any]:
    import json

    import zenoh

    deadline = time.monotonic() + 20.0
    while True:  # the air node may still be starting: retry for a while, then say so
        zc = zenoh.Config()
        zc.insert_json5("mode", '"peer"')
        zc.insert_json5("scouting/multicast/enabled", "false")
        zc.insert_json5("connect/endpoints", json.dumps([cfg.zenoh]))
        try:
            session = zenoh.open(zc)
            break
        except zenoh.ZError as exc:
            if time.monotonic() > deadline:
                raise EndpointError(
                    f"cannot reach zenoh at {cfg.zenoh} ({exc}): is the air node running?"
                ) from exc
            time.sleep(0.2)
    assert cfg.swarm is not None
    publisher = session.declare_publisher(truth_key(cfg.swarm, str(cfg.system_id)))
    return session, publisher


# -- the `swarmlink vehicle` command -----------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of `swarmlink vehicle`."""
    parser.description = (
        "Run one simulated multicopter that speaks MAVLink 2 like ArduPilot or PX4. The vehicle "
        "listens: give it tcpin:127.0.0.1:PORT or udpin:127.0.0.1:PORT and connect the companion "
        "to tcp:/udpout: the same port."
    )
    # let `--home -5,7` through: argparse otherwise takes "-5,7" for an option
    parser._negative_number_matcher = re.compile(r"^-\d*\.?\d+(,-?\d*\.?\d+)?$")
    parser.add_argument("--flavour", required=True, choices=["ardupilot", "px4"])
    parser.add_argument(
        "--mavlink", required=True, metavar="ENDPOINT", help="e.g. udpin:127.0.0.1:14550"
    )
    parser.add_argument(
        "--gcs",
        metavar="ENDPOINT",
        help="a second MAVLink port for a ground station, e.g. udpin:127.0.0.1:14551; the "
        "vehicle routes between its ports as ArduPilot does",
    )
    parser.add_argument("--id", type=int, required=True, help="MAVLink system id = swarm node id")
    parser.add_argument("--home", default="0,0", metavar="NORTH,EAST", help="start, arena metres")
    parser.add_argument("--yaw", type=float, default=0.0, metavar="DEG", help="initial heading")
    parser.add_argument("--swarm", help="swarm name for the truth pose key")
    parser.add_argument("--zenoh", metavar="ENDPOINT", help="publish truth poses via tcp/HOST:PORT")
    parser.add_argument("--noise", default="", help="report noise, e.g. vel=0.05,pos=0.1,yaw=0.01")
    parser.add_argument("--seed", type=int, default=0, help="noise seed (mixed with --id)")
    parser.add_argument("--rate-hz", type=float, default=50.0, help="physics rate")
    parser.add_argument("--truth-rate-hz", type=float, default=20.0)
    parser.add_argument("--distance-sensor", action="store_true", help="report DISTANCE_SENSOR")
    parser.add_argument(
        "--signing-key", metavar="FILE", help="MAVLink 2 signing key (64 hex digits, chmod 600)"
    )
    parser.add_argument(
        "--require-signing", action="store_true", help="refuse unsigned packets (needs the key)"
    )
    parser.add_argument("-v", "--verbose", action="store_true")


def config_from_args(args: argparse.Namespace) -> VehicleConfig:
    """Validate the command-line options into a VehicleConfig (ParameterError names the option)."""
    try:
        north, east = (float(x) for x in args.home.split(","))
    except ValueError:
        raise ParameterError(f"--home {args.home!r}: expected NORTH,EAST in metres") from None
    try:
        endpoint = parse_endpoint(args.mavlink)
    except EndpointError as exc:
        raise ParameterError(f"--mavlink: {exc}") from None
    gcs_endpoint = None
    if getattr(args, "gcs", None):
        try:
            gcs_endpoint = parse_endpoint(args.gcs)
        except EndpointError as exc:
            raise ParameterError(f"--gcs: {exc}") from None
    signing = None
    if args.signing_key is not None:
        try:
            signing = MavlinkSigning.from_file(args.signing_key, require=args.require_signing)
        except SigningKeyError as exc:
            raise ParameterError(f"--signing-key: {exc}") from None
    elif args.require_signing:
        raise ParameterError("--require-signing needs --signing-key FILE")
    return VehicleConfig(
        flavour=args.flavour,
        endpoint=endpoint,
        system_id=args.id,
        home_ne_m=(north, east),
        yaw_rad=math.radians(args.yaw),
        rate_hz=args.rate_hz,
        noise=Noise.parse(args.noise),
        seed=args.seed,
        distance_sensor=args.distance_sensor,
        swarm=args.swarm,
        zenoh=args.zenoh,
        truth_rate_hz=args.truth_rate_hz,
        signing=signing,
        gcs_endpoint=gcs_endpoint,
    )


def run(args: argparse.Namespace) -> int:
    """`swarmlink vehicle`: serve until SIGINT/SIGTERM; exit 2 on bad options."""
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s %(name)s %(levelname)s %(message)s",
    )
    try:
        cfg = config_from_args(args)
    except ParameterError as exc:
        print(f"swarmlink vehicle: {exc}", file=sys.stderr)
        return 2
    return asyncio.run(_serve(cfg))


async def _serve(cfg: VehicleConfig) -> int:
    server = VehicleServer(cfg)
    stop, ready = asyncio.Event(), asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, stop.set)
    task = asyncio.create_task(server.run(stop, ready))
    waiter = asyncio.create_task(ready.wait())
    await asyncio.wait({task, waiter}, return_when=asyncio.FIRST_COMPLETED)
    if task.done():
        waiter.cancel()
        try:
            task.result()
        except EndpointError as exc:
            print(f"swarmlink vehicle: {exc}", file=sys.stderr)
            return 1
    signing = "off" if cfg.signing is None else "required" if cfg.signing.require else "on"
    print(
        f"vehicle {cfg.system_id} ({cfg.flavour}) listening on {cfg.endpoint} "
        + (f"and {cfg.gcs_endpoint} (GCS) " if cfg.gcs_endpoint is not None else "")
        + f"home {cfg.home_ne_m[0]:g},{cfg.home_ne_m[1]:g} signing {signing}",
        flush=True,
    )
    await task
    print(
        f"vehicle {cfg.system_id} stopped: {server.codec.received} messages received, "
        f"{server.malformed} malformed, {server.vehicle.setpoints_received} setpoints, "
        f"{server.vehicle.setpoints_refused} setpoints refused, {server.codec.refused} refused by "
        f"signing {_counts(server.codec.signing_stats)}",
        flush=True,
    )
    return 0
