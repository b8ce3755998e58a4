"""The ground's picture of the swarm, built from the MAVLink messages it hears (no I/O here).

`SwarmView.handle(msg, endpoint, now_s)` updates one `Vehicle` per MAVLink system: its
autopilot (component 1: mode, armed, battery, position, yaw) and its companion (component 191:
state, status texts, per-neighbour estimates, parameters; the schema is ground.companion_link).
Positions are in one shared north-east frame: GLOBAL_POSITION_INT projected about a common
origin (the one given, else the first fix heard) whenever a vehicle has a fix, since each
autopilot's LOCAL_POSITION_NED has its own origin (its EKF origin, usually where it armed);
LOCAL_POSITION_NED as is for a vehicle without a fix (mocap-fed vehicles sharing one frame).
`true_relative` then gives the true range and
bearing of a neighbour beside the companion's estimate, with the simulator's own function
(`ground.metrics.true_rel_body_m`).

Times are the ground's monotonic clock, passed in; `events()` returns what an operator should
read (a vehicle or companion found, lost, back; a companion's status text).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ground import companion_link as cl
from ground.geo import lat_lon_to_ne
from ground.metrics import true_rel_body_m

LOST_AFTER_S = 5.0  #: a system silent this long is shown as lost (and said once)


@dataclass
class Estimate:
    """A companion's newest estimate of one neighbour (bearing in its own body frame)."""

    neighbour_id: int
    range_m: float = math.nan
    bearing_rad: float = math.nan
    range_sd_m: float = math.nan
    bearing_sd_rad: float = math.nan
    t_s: float = math.nan  #: when the ground received its newest value
    time_boot_ms: int = 0

    @property
    def complete(self) -> bool:
        return math.isfinite(self.range_m) and math.isfinite(self.bearing_rad)


@dataclass
class Companion:
    """Component 191 of a system."""

    state: str = "unknown"
    last_heard_s: float = math.nan
    lost: bool = False
    texts: deque[tuple[float, int, str]] = field(default_factory=lambda: deque(maxlen=20))
    estimates: dict[int, Estimate] = field(default_factory=dict)
    params: dict[str, float] = field(default_factory=dict)


@dataclass
class Vehicle:
    """One MAVLink system: its autopilot's state and, if it has one, its companion."""

    system_id: int
    endpoint: str = ""  #: where it was heard last (commands go back that way)
    autopilot: str = ""
    mode: str = "-"
    armed: bool = False
    battery_pct: float | None = None
    battery_v: float | None = None
    last_heard_s: float = math.nan
    lost: bool = False
    north_m: float = math.nan
    east_m: float = math.nan
    down_m: float = math.nan
    vn_mps: float = math.nan
    ve_mps: float = math.nan
    yaw_rad: float = math.nan
    position_source: str = ""  #: "local" or "global"
    position_t_s: float = math.nan
    attitude_t_s: float = math.nan
    companion: Companion | None = None

    @property
    def has_position(self) -> bool:
        return math.isfinite(self.north_m) and math.isfinite(self.east_m)


@dataclass(frozen=True, slots=True)
class Event:
    """Something the operator should read."""

    t_s: float
    system_id: int
    kind: str  #: vehicle_found, vehicle_lost, vehicle_back, companion_found, ..., text
    text: str
    severity: int = 6  #: MAV_SEVERITY (6 info)


class SwarmView:
    """Vehicles and companions by system id, updated message by message."""

    def __init__(
        self, origin_lat_lon: tuple[float, float] | None = None, lost_after_s: float = LOST_AFTER_S
    ) -> None:
        self.vehicles: dict[int, Vehicle] = {}
        self.origin = origin_lat_lon
        self.lost_after_s = lost_after_s
        self.messages = 0
        self._events: list[Event] = []

    # -- input --------------------------------------------------------------------------------

    def handle(self, msg: Any, endpoint: str, now_s: float) -> None:
        """Take one message heard on `endpoint` at `now_s`."""
        sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.type == cl.MAV_TYPE_GCS:
            return  # another ground station, not a vehicle
        if sysid in (0, 255) or kind == "BAD_DATA":
            return
        self.messages += 1
        v = self.vehicles.get(sysid)
        if v is None:
            if kind != "HEARTBEAT" or not is_autopilot_heartbeat(msg):
                return  # a vehicle is found by its autopilot's heartbeat, not a helper's
            v = self.vehicles[sysid] = Vehicle(sysid)
            self._event(now_s, sysid, "vehicle_found", f"system {sysid} heard on {endpoint}")
        v.endpoint = endpoint
        if compid == cl.COMPANION_COMPONENT:
            self._companion_message(v, msg, kind, now_s)
        else:
            self._autopilot_message(v, msg, kind, now_s)

    def _autopilot_message(self, v: Vehicle, msg: Any, kind: str, now_s: float) -> None:
        if kind == "HEARTBEAT":
            if msg.autopilot == 8:  # MAV_AUTOPILOT_INVALID: not an autopilot
                return
            from pymavlink import mavutil

            v.last_heard_s = now_s
            if v.lost:
                v.lost = False
                self._event(now_s, v.system_id, "vehicle_back", f"system {v.system_id} back")
            v.autopilot = {3: "ardupilot", 12: "px4"}.get(msg.autopilot, str(msg.autopilot))
            v.armed = bool(msg.base_mode & 128)  # MAV_MODE_FLAG_SAFETY_ARMED
            v.mode = mavutil.mode_string_v10(msg)
        elif kind == "SYS_STATUS":
            if msg.battery_remaining >= 0:
                v.battery_pct = float(msg.battery_remaining)
            if msg.voltage_battery not in (0, 65535):
                v.battery_v = msg.voltage_battery / 1000.0
        elif kind == "LOCAL_POSITION_NED" and v.position_source != "global":
            v.north_m, v.east_m, v.down_m = float(msg.x), float(msg.y), float(msg.z)
            v.vn_mps, v.ve_mps = float(msg.vx), float(msg.vy)
            v.position_source, v.position_t_s = "local", now_s
        elif kind == "GLOBAL_POSITION_INT":
            lat, lon = msg.lat / 1e7, msg.lon / 1e7
            if lat == 0.0 and lon == 0.0:
                return  # no fix
            if self.origin is None:
                self.origin = (lat, lon)
            v.north_m, v.east_m = lat_lon_to_ne(lat, lon, self.origin)
            v.down_m = -msg.relative_alt / 1000.0
            v.vn_mps, v.ve_mps = msg.vx / 100.0, msg.vy / 100.0
            if msg.hdg != 65535 and not math.isfinite(v.yaw_rad):
                v.yaw_rad = math.radians(msg.hdg / 100.0)
            v.position_source, v.position_t_s = "global", now_s
        elif kind == "ATTITUDE":
            v.yaw_rad = float(msg.yaw)
            v.attitude_t_s = now_s

    def _companion_message(self, v: Vehicle, msg: Any, kind: str, now_s: float) -> None:
        c = v.companion
        if c is None:
            if kind != "HEARTBEAT":
                return
            c = v.companion = Companion()
            self._event(now_s, v.system_id, "companion_found", f"companion of {v.system_id} heard")
        c.last_heard_s = now_s
        if c.lost:
            c.lost = False
            self._event(now_s, v.system_id, "companion_back", f"companion of {v.system_id} back")
        if kind == "HEARTBEAT":
            c.state = cl.COMPANION_STATES.get(msg.system_status, str(msg.system_status))
        elif kind == "STATUSTEXT":
            text = cl.companion_text(msg.text)
            c.texts.append((now_s, int(msg.severity), text))
            self._event(now_s, v.system_id, "text", text, int(msg.severity))
        elif kind == "NAMED_VALUE_FLOAT":
            value = cl.decode_estimate_value(msg)
            if value is None:
                return
            e = c.estimates.get(value.neighbour_id)
            if e is None:
                e = c.estimates[value.neighbour_id] = Estimate(value.neighbour_id)
            setattr(e, value.field, value.value)
            e.t_s, e.time_boot_ms = now_s, value.time_boot_ms
        elif kind == "PARAM_VALUE":
            c.params[cl.param_name(msg.param_id)] = float(msg.param_value)

    def tick(self, now_s: float) -> None:
        """Mark systems and companions silent for `lost_after_s` as lost (said once)."""
        for v in self.vehicles.values():
            if not v.lost and now_s - v.last_heard_s > self.lost_after_s:
                v.lost = True
                self._event(
                    now_s, v.system_id, "vehicle_lost", f"system {v.system_id} silent: lost", 4
                )
            c = v.companion
            if c is not None and not c.lost and now_s - c.last_heard_s > self.lost_after_s:
                c.lost = True
                self._event(
                    now_s, v.system_id, "companion_lost", f"companion of {v.system_id} silent", 4
                )

    # -- output -------------------------------------------------------------------------------

    def events(self) -> list[Event]:
        """Events since the last call."""
        out, self._events = self._events, []
        return out

    def companions(self) -> list[int]:
        """System ids whose companion was heard (and is not lost)."""
        return sorted(
            s for s, v in self.vehicles.items() if v.companion is not None and not v.companion.lost
        )

    def true_relative(self, rx_id: int, tx_id: int) -> tuple[float, float] | None:
        """True horizontal range (m) and bearing (rad, in rx's body frame) of tx seen from rx,
        when both report positions in the same frame and rx its yaw; None otherwise."""
        rx, tx = self.vehicles.get(rx_id), self.vehicles.get(tx_id)
        if rx is None or tx is None or not (rx.has_position and tx.has_position):
            return None
        if rx.position_source != tx.position_source or not math.isfinite(rx.yaw_rad):
            return None
        pos = np.array([[rx.north_m, rx.east_m], [tx.north_m, tx.east_m]])
        rel = true_rel_body_m(pos, np.array([rx.yaw_rad, 0.0]))[0, 1]
        return float(np.hypot(rel[0], rel[1])), float(np.arctan2(rel[1], rel[0]))

    def true_relatives(self) -> dict[tuple[int, int], tuple[float, float]]:
        """`true_relative` of every (rx, tx) pair it is defined for, in one array operation
        per position frame (what a redraw needs: 380 pairs of 20 drones one by one cost the
        table 0.1 s and the Foxglove view five times that per second)."""
        out: dict[tuple[int, int], tuple[float, float]] = {}
        for source in ("local", "global"):
            vs = [v for v in self.vehicles.values()
                  if v.position_source == source and v.has_position]  # fmt: skip
            if len(vs) < 2:
                continue
            pos = np.array([[v.north_m, v.east_m] for v in vs])
            yaw = np.array([v.yaw_rad if math.isfinite(v.yaw_rad) else 0.0 for v in vs])
            rel = true_rel_body_m(pos, yaw)
            rng, brg = (
                np.hypot(rel[..., 0], rel[..., 1]).tolist(),
                np.arctan2(rel[..., 1], rel[..., 0]).tolist(),
            )
            ids = [v.system_id for v in vs]
            for i, rx in enumerate(vs):
                if not math.isfinite(rx.yaw_rad):
                    continue
                for j, tx_id in enumerate(ids):
                    if j != i:
                        out[rx.system_id, tx_id] = (rng[i][j], brg[i][j])
        return out

    def _event(self, t_s: float, sysid: int, kind: str, text: str, severity: int = 6) -> None:
        self._events.append(Event(t_s, sysid, kind, text, severity))


#: HEARTBEAT types that are never a vehicle: a GCS, an onboard computer (companion, helper)
_NOT_VEHICLE_TYPES = frozenset({6, 18})  # MAV_TYPE_GCS, MAV_TYPE_ONBOARD_CONTROLLER


def is_autopilot_heartbeat(msg: Any) -> bool:
    """True for an autopilot's HEARTBEAT: not a companion's (component 191), not one of a
    component that says it is no autopilot (MAV_AUTOPILOT_INVALID), a GCS or an onboard
    computer (a harness helper, a router)."""
    return (
        msg.get_srcComponent() != cl.COMPANION_COMPONENT
        and msg.autopilot != 8  # MAV_AUTOPILOT_INVALID
        and msg.type not in _NOT_VEHICLE_TYPES
    )
