"""Autopilot launchers for full-stack runs: the built-in vehicle, ArduPilot SITL, PX4 SITL.

A launcher turns "drone i at home (north, east) in the shared arena frame" into the child
processes that simulate its autopilot (and, for real SITLs, a truth bridge publishing its pose
on zenoh for the air node), plus the MAVLink connection string its daemon uses:

- `builtin`: `swarmlink vehicle` (sitl_harness/vehicle.py), one process per drone, MAVLink on a
  free loopback port, a second (GCS) port for the run's ground station (`gcs_ports`; it routes
  between the two as ArduPilot does), truth published by the vehicle itself.
- `ardupilot`: stock ArduPilot Copter SITL (`arducopter`), instance `-I i`, MAVLink on TCP
  5760 + 10 i (SERIAL0, the daemon's; `--serial0 tcp:0` so it boots without waiting for that
  client), truth read by a bridge from its spare port 5762 + 10 i (SERIAL1: SIMSTATE, the
  simulator's own state, else LOCAL_POSITION_NED, the EKF's; `TruthAssembler`), the ground
  station on 5763 + 10 i (SERIAL2), each instance in its own working directory (eeprom.bin),
  `--sysid` = swarm id, homes at the arena corners converted to lat/lon around one shared
  origin. Its EKF needs about 42 s of simulated time before GUIDED arming: the bridge boots it
  at `boot_speedup` (SIM_SPEEDUP, a position after about 5 s of wall time at 10x), sets it back
  to real time once the EKF's position flows, and only then publishes truth, so the daemons
  start on a booted vehicle flying in real time (`boot_ardupilot`).
- `px4`: PX4 SITL with its SIH model (`px4 -i i`), MAVLink onboard link UDP 14540 + i for the
  daemon; truth through a bridge on its GCS link (the bridge sends to UDP 18570 + i first), so
  no ground link. Untested here: no PX4 build was available.

Start positions: `start_positions` spreads the drones over the corners (then evenly around the
perimeter) of the square arena whose south-west corner is the origin (like
`companion.core.task.Arena.square`, which `ground.metrics.square_arena` builds), inset from the
walls.
"""

from __future__ import annotations

import math
import os
import signal
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ground.geo import M_PER_DEG as M_PER_DEG_LAT  # noqa: F401 - the earth model, re-exported
from ground.geo import SIM_ORIGIN_LAT_LON, lat_lon_to_ne, ne_to_lat_lon
from sitl_harness.errors import ParameterError
from sitl_harness.fullstack.ardupilot_boot import MAV_PARAM_TYPE_REAL32, SPEEDUP_PARAM, SpeedupBoot
from sitl_harness.fullstack.processes import ChildSpec
from sitl_harness.truth import TruthPose

#: the shared origin (south-west arena corner) ArduPilot/PX4 homes are placed around
DEFAULT_ORIGIN_LAT_LON_ALT = (*SIM_ORIGIN_LAT_LON, 0.0)


@dataclass(frozen=True)
class DroneSlot:
    """One drone of the run: index (0-based), swarm id (1-based), home and heading."""

    index: int
    node_id: int
    home_ne_m: tuple[float, float]
    yaw_rad: float = 0.0

    @property
    def name(self) -> str:
        return str(self.node_id)


@dataclass(frozen=True)
class LaunchContext:
    """What every launcher needs to know about the run."""

    swarm: str
    zenoh_endpoint: str  #: the router's endpoint, e.g. tcp/127.0.0.1:7447
    run_dir: Path
    python: str = sys.executable


def start_positions(
    n: int, arena_side_m: float, inset_m: float, min_spacing_m: float
) -> list[tuple[float, float]]:
    """Homes (north, east) for `n` drones: the four inset corners first, then evenly around the
    perimeter of the inset square. Raises ParameterError if they would stand closer than
    `min_spacing_m` (centre to centre)."""
    if n < 1:
        raise ParameterError(f"drones must be at least 1, got {n}")
    lo, hi = inset_m, arena_side_m - inset_m
    if hi - lo <= 0:
        raise ParameterError(
            f"start_inset_m={inset_m} leaves no room in a {arena_side_m} m arena: use less than "
            f"half the side"
        )
    corners = [(lo, lo), (hi, hi), (lo, hi), (hi, lo)]  # opposite corners first: they meet
    if n <= 4:
        homes = corners[:n]
    else:
        side = hi - lo
        homes = []
        for k in range(n):  # walk the perimeter counter-clockwise from the south-west corner
            s = 4 * side * k / n
            edge, d = divmod(s, side)
            edge = int(edge)
            homes.append([(lo, lo + d), (lo + d, hi), (hi, hi - d), (hi - d, lo)][edge])
    for a in range(n):
        for b in range(a + 1, n):
            gap = math.dist(homes[a], homes[b])
            if gap < min_spacing_m:
                raise ParameterError(
                    f"{n} drones do not fit a {arena_side_m} m arena: drones {a + 1} and {b + 1} "
                    f"would start {gap:.2f} m apart (< {min_spacing_m:.2f} m); enlarge the arena "
                    f"or fly fewer drones"
                )
    return [(float(nn), float(ee)) for nn, ee in homes]


class Launcher:
    """Base: the child processes of one drone's autopilot and the daemon's connection string."""

    name = "base"
    #: extra seconds the daemon may need before it can arm (real SITLs boot slowly)
    takeoff_timeout_s = 30.0
    backend = "pymavlink"
    #: wait for every vehicle's truth before starting the daemons (False: a SITL that only
    #: boots once its daemon connects, like ArduPilot on its first port)
    truth_before_daemons = True

    def __init__(self, ctx: LaunchContext):
        self.ctx = ctx

    def autopilot_children(self, slot: DroneSlot) -> list[ChildSpec]:
        raise NotImplementedError

    def daemon_connection(self, slot: DroneSlot) -> str:
        raise NotImplementedError

    def ground_connection(self, slot: DroneSlot) -> str | None:
        """The autopilot's spare MAVLink port the run's ground station connects to (None: none).

        The vehicle routes between that port and its daemon's, so the companion's heartbeat,
        texts and estimates reach the ground as they would through a real autopilot.
        """
        return None

    def arena_origin(self, slot: DroneSlot) -> dict[str, float]:
        """Where the autopilot's local-frame origin lies in the arena frame (daemon `arena`).

        Real SITLs put their local origin at their own home; the built-in vehicle reports the
        shared arena frame directly (origin 0, 0).
        """
        return {"origin_north_m": slot.home_ne_m[0], "origin_east_m": slot.home_ne_m[1]}

    def _swarmlink(self, *args: str) -> list[str]:
        return [self.ctx.python, "-m", "swarmlink", *args]


class BuiltinLauncher(Launcher):
    """One `swarmlink vehicle` process per drone; it publishes its own truth on zenoh."""

    name = "builtin"

    def __init__(
        self,
        ctx: LaunchContext,
        mavlink_ports: Sequence[int],
        flavour: str = "ardupilot",
        vehicle_seeds: Sequence[int] = (),
        extra_args: Sequence[str] = (),
        signing_key: Callable[[DroneSlot], Path | None] | None = None,
        gcs_ports: Sequence[int] = (),
    ):
        super().__init__(ctx)
        self.ports = list(mavlink_ports)
        self.gcs_ports = list(gcs_ports)  #: each vehicle's second (GCS) port; () for none
        self.flavour = flavour
        self.seeds = list(vehicle_seeds)
        self.extra_args = list(extra_args)
        self.signing_key = signing_key  #: a slot's MAVLink signing key file (None: unsigned)

    def vehicle_endpoint(self, slot: DroneSlot) -> str:
        """The vehicle listens (like SITL's TCP 5760); the daemon connects to it."""
        return f"tcpin:127.0.0.1:{self.ports[slot.index]}"

    def daemon_connection(self, slot: DroneSlot) -> str:
        return f"tcp:127.0.0.1:{self.ports[slot.index]}"

    def ground_connection(self, slot: DroneSlot) -> str | None:
        return f"tcp:127.0.0.1:{self.gcs_ports[slot.index]}" if self.gcs_ports else None

    def arena_origin(self, slot: DroneSlot) -> dict[str, float]:
        return {"origin_north_m": 0.0, "origin_east_m": 0.0}

    def autopilot_children(self, slot: DroneSlot) -> list[ChildSpec]:
        args = [
            "vehicle",
            "--flavour", self.flavour,
            "--mavlink", self.vehicle_endpoint(slot),
            *(["--gcs", f"tcpin:127.0.0.1:{self.gcs_ports[slot.index]}"] if self.gcs_ports else []),
            "--id", str(slot.node_id),
            "--home", f"{slot.home_ne_m[0]:.3f},{slot.home_ne_m[1]:.3f}",
            "--yaw", f"{math.degrees(slot.yaw_rad):.1f}",
            "--swarm", self.ctx.swarm,
            "--zenoh", self.ctx.zenoh_endpoint,
        ]  # fmt: skip
        if self.seeds:
            args += ["--seed", str(self.seeds[slot.index])]
        key = self.signing_key(slot) if self.signing_key is not None else None
        if key is not None:  # signs what it sends, refuses what is not signed with this key
            args += ["--signing-key", str(key.absolute()), "--require-signing"]
        argv = self._swarmlink(*args, *self.extra_args)
        return [
            ChildSpec(
                f"vehicle{slot.node_id}",
                argv,
                stage=1,
                stop_signal=signal.SIGINT,
                dump_stacks_on_hang=True,
            )
        ]


class ArduPilotLauncher(Launcher):
    """Stock ArduPilot Copter SITL instances plus one truth bridge each (see module docstring)."""

    name = "ardupilot"
    takeoff_timeout_s = 60.0  # booted before the daemons start: arming checks, then the climb

    def __init__(
        self,
        ctx: LaunchContext,
        binary: Path,
        defaults: Path | None = None,
        model: str = "+",
        speedup: float = 1.0,
        origin: Sequence[float] = DEFAULT_ORIGIN_LAT_LON_ALT,
        boot_speedup: float = 10.0,
    ):
        super().__init__(ctx)
        binary = Path(binary).absolute()  # each instance runs in its own directory
        if not (binary.is_file() and os.access(binary, os.X_OK)):
            raise ParameterError(
                f"ArduPilot SITL binary {binary} is not an executable file: build `arducopter` "
                "(waf configure --board sitl && waf copter) and pass --sitl-binary PATH"
            )
        self.binary, self.defaults, self.model = binary, defaults, model
        self.speedup, self.origin = speedup, tuple(origin)
        self.boot_speedup = boot_speedup

    @staticmethod
    def mavlink_port(slot: DroneSlot) -> int:
        return 5760 + 10 * slot.index

    def daemon_connection(self, slot: DroneSlot) -> str:
        return f"tcp:127.0.0.1:{self.mavlink_port(slot)}"

    def ground_connection(self, slot: DroneSlot) -> str | None:
        """SERIAL2 (5763 + 10 i, MAVLink 2 by default): SERIAL1 (5762 + 10 i) feeds the truth
        bridge; ArduPilot routes the companion's messages from SERIAL0 to both."""
        return f"tcp:127.0.0.1:{self.mavlink_port(slot) + 3}"

    def autopilot_children(self, slot: DroneSlot) -> list[ChildSpec]:
        lat, lon = ne_to_lat_lon(*slot.home_ne_m, origin=self.origin)
        workdir = self.ctx.run_dir / "ardupilot" / f"instance{slot.index}"
        workdir.mkdir(parents=True, exist_ok=True)
        heading_deg = math.degrees(slot.yaw_rad) % 360
        argv = [
            str(self.binary),
            "--model", self.model,
            "--speedup", f"{self.speedup:g}",
            f"-I{slot.index}",
            "--home", f"{lat:.8f},{lon:.8f},{self.origin[2]:.2f},{heading_deg:.1f}",
            "--sysid", str(slot.node_id),
            "--serial0", "tcp:0",  # boot now, not when the daemon connects
            "-w",
        ]  # fmt: skip
        if self.defaults is not None:
            argv += ["--defaults", str(Path(self.defaults).resolve())]
        sitl = ChildSpec(f"arducopter{slot.node_id}", argv, cwd=workdir, stage=1, stop_signal=15)
        bridge = ChildSpec(
            f"truthbridge{slot.node_id}",
            [
                self.ctx.python, "-m", "sitl_harness.fullstack.launchers", "truth-bridge",
                "--mavlink", f"tcp:127.0.0.1:{self.mavlink_port(slot) + 2}",
                "--origin", f"{self.origin[0]!r},{self.origin[1]!r}",
                "--node", slot.name,
                "--home", f"{slot.home_ne_m[0]},{slot.home_ne_m[1]}",
                "--swarm", self.ctx.swarm,
                "--zenoh", self.ctx.zenoh_endpoint,
                "--boot-speedup", f"{self.boot_speedup:g}",
                "--run-speedup", f"{self.speedup:g}",
            ],
            stage=1,
            dump_stacks_on_hang=True,
        )  # fmt: skip
        return [sitl, bridge]


class Px4Launcher(Launcher):
    """PX4 SITL (SIH quadrotor) instances; the daemon uses MAVSDK on the onboard link."""

    name = "px4"
    takeoff_timeout_s = 90.0
    truth_before_daemons = False
    backend = "mavsdk"

    def __init__(self, ctx: LaunchContext, binary: Path, origin=DEFAULT_ORIGIN_LAT_LON_ALT):
        super().__init__(ctx)
        binary = Path(binary)
        if not (binary.is_file() and os.access(binary, os.X_OK)):
            raise ParameterError(
                f"PX4 SITL binary {binary} is not an executable file: build PX4 "
                "(make px4_sitl_default) and pass --px4-binary PATH/build/px4_sitl_default/bin/px4"
            )
        self.binary, self.origin = binary, tuple(origin)

    def daemon_connection(self, slot: DroneSlot) -> str:
        return f"udpin://0.0.0.0:{14540 + slot.index}"

    def autopilot_children(self, slot: DroneSlot) -> list[ChildSpec]:
        lat, lon = ne_to_lat_lon(*slot.home_ne_m, origin=self.origin)
        workdir = self.ctx.run_dir / "px4" / f"instance{slot.index}"
        workdir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ)
        env.update(
            PX4_SIM_MODEL="sihsim_quadx",
            PX4_HOME_LAT=f"{lat:.8f}",
            PX4_HOME_LON=f"{lon:.8f}",
            PX4_HOME_ALT=f"{self.origin[2]:.2f}",
            PX4_SYS_AUTOSTART="10040",
        )
        # as PX4's Tools/simulation/sitl_multiple_run.sh: px4 -i N -d BUILD/etc, in its own dir
        argv = [
            str(self.binary),
            "-i",
            str(slot.index),
            "-d",
            str(self.binary.parent.parent / "etc"),
        ]
        sitl = ChildSpec(f"px4_{slot.node_id}", argv, env=env, cwd=workdir, stage=1)
        bridge = ChildSpec(
            f"truthbridge{slot.node_id}",
            [
                self.ctx.python, "-m", "sitl_harness.fullstack.launchers", "truth-bridge",
                "--mavlink", f"udpout:127.0.0.1:{18570 + slot.index}",
                "--sysid", str(slot.index + 1),
                "--node", slot.name,
                "--home", f"{slot.home_ne_m[0]},{slot.home_ne_m[1]}",
                "--swarm", self.ctx.swarm,
                "--zenoh", self.ctx.zenoh_endpoint,
            ],
            stage=1,
            dump_stacks_on_hang=True,
        )  # fmt: skip
        return [sitl, bridge]


#: SIMSTATE silent this long: its last sample is no longer the truth (LOCAL_POSITION_NED is)
SIMSTATE_STALE_S = 1.0
#: positions flowing this long without any SIMSTATE: say once that truth is the EKF's
SIMSTATE_WAIT_S = 3.0


class TruthAssembler:
    """Turns a SITL's MAVLink stream into `TruthPose`s, preferring the simulator's own state.

    ArduPilot SITL streams SIMSTATE, the simulator's true attitude and lat/lng (degE7): its
    (north, east) around the shared `origin` and its yaw are the truth whenever it arrived
    within `SIMSTATE_STALE_S`. SIMSTATE carries neither height nor velocity: those come from
    LOCAL_POSITION_NED (the autopilot's EKF, 2-4 cm from truth in FACTS.md), zero before it
    flows (the vehicle cannot arm before then). Without SIMSTATE (PX4, or a SITL that never
    sends it) LOCAL_POSITION_NED + `home_ne_m` and ATTITUDE's yaw are the truth, and `note`
    says so once after `SIMSTATE_WAIT_S` of positions.
    """

    def __init__(
        self, node: str, home_ne_m: tuple[float, float],
        origin: Sequence[float] = DEFAULT_ORIGIN_LAT_LON_ALT, sysid: int | None = None,
    ) -> None:  # fmt: skip
        self.node, self.home_ne_m, self.origin, self.sysid = node, home_ne_m, tuple(origin), sysid
        self.armed = False
        self.attitude_yaw_rad = 0.0
        self.ekf: tuple[float, float, float, float, float] | None = None  #: n, e, h, vn, ve
        self.simstate_t_s = -math.inf  #: when SIMSTATE last arrived
        self.first_position_t_s: float | None = None
        self.last_position_t_s = -math.inf  #: when either source last gave a position
        self.source = ""  #: "SIMSTATE" or "LOCAL_POSITION_NED": what the last pose came from
        self.note = ""  #: a line for the log when the choice changes (read and clear it)
        self._warned = False

    def feed(self, msg: Any, now_s: float) -> TruthPose | None:
        """One MAVLink message in (any type); the pose it completes out, or None."""
        if self.sysid is None:
            self.sysid = msg.get_srcSystem()
        if msg.get_srcSystem() != self.sysid:
            return None
        kind = msg.get_type()
        if kind == "HEARTBEAT" and msg.get_srcComponent() == 1:
            self.armed = bool(msg.base_mode & 128)
        elif kind == "ATTITUDE":
            self.attitude_yaw_rad = float(msg.yaw)
        elif kind == "LOCAL_POSITION_NED":
            home_n, home_e = self.home_ne_m
            self.ekf = (home_n + msg.x, home_e + msg.y, -msg.z, msg.vx, msg.vy)
            if self.first_position_t_s is None:
                self.first_position_t_s = now_s
            if now_s - self.simstate_t_s > SIMSTATE_STALE_S:
                return self._pose(now_s, "LOCAL_POSITION_NED", *self.ekf[:2],
                                  self.attitude_yaw_rad)  # fmt: skip
        elif kind == "SIMSTATE":
            self.simstate_t_s = now_s
            north_m, east_m = lat_lon_to_ne(msg.lat * 1e-7, msg.lng * 1e-7, self.origin)
            return self._pose(now_s, "SIMSTATE", north_m, east_m, float(msg.yaw))
        return None

    def _pose(
        self, now_s: float, source: str, north_m: float, east_m: float, yaw_rad: float
    ) -> TruthPose:
        if source != self.source:
            self.note = f"truth from {source}" + (
                " (the simulator's own state)" if source == "SIMSTATE" else ""
            )
        if (
            source == "LOCAL_POSITION_NED" and not self._warned
            and self.first_position_t_s is not None
            and now_s - self.first_position_t_s >= SIMSTATE_WAIT_S
        ):  # fmt: skip
            self._warned = True
            self.note = (
                f"no SIMSTATE in {SIMSTATE_WAIT_S:g} s of positions: truth falls back to "
                "LOCAL_POSITION_NED, the autopilot's EKF estimate, not the simulator's state"
            )
        self.source, self.last_position_t_s = source, now_s
        _, _, height_m, vn_mps, ve_mps = self.ekf or (0.0, 0.0, 0.0, 0.0, 0.0)
        return TruthPose(self.node, now_s, north_m, east_m, height_m, yaw_rad, vn_mps, ve_mps,
                         self.armed)  # fmt: skip


def truth_bridge(
    mavlink: str, node: str, home_ne_m: tuple[float, float], swarm: str, zenoh_endpoint: str,
    sysid: int | None = None, rate_hz: float = 25.0,
    origin: Sequence[float] = DEFAULT_ORIGIN_LAT_LON_ALT,
    boot: SpeedupBoot | None = None,
) -> None:  # fmt: skip
    """Read a real SITL's pose over MAVLink and publish it as `TruthPose` (until killed).

    `TruthAssembler` picks the source: SIMSTATE (converted around `origin`, the point the
    SITL's home was placed around) when the SITL sends it, else LOCAL_POSITION_NED, whose
    origin is the SITL's own home: adding `home_ne_m` puts it in the shared arena frame.
    With `boot` (ArduPilot), the SITL is booted fast first (`SpeedupBoot`) and nothing is
    published before it is done: the run starts its daemons once every truth flows.
    """
    import time

    os.environ.setdefault("MAVLINK20", "1")
    session, pub = _truth_publisher(swarm, node, zenoh_endpoint)  # the session lives as long
    link = _connect_sitl(mavlink, node)
    print(f"truth bridge {node}: waiting for a heartbeat on {mavlink}", flush=True)
    _helper_heartbeat(link)
    while (first := link.wait_heartbeat(timeout=1.0)) is None:
        _helper_heartbeat(link)
    target = sysid if sysid is not None else link.target_system
    truth = TruthAssembler(node, home_ne_m, origin, target)
    truth.feed(first, time.monotonic())  # its armed flag, before the next one a second later
    try:
        _bridge(link, target, truth, pub, boot, rate_hz)
    finally:
        session.close()


def _truth_publisher(swarm: str, node: str, zenoh_endpoint: str) -> tuple[Any, Any]:
    """A zenoh client session and its publisher on `node`'s truth key."""
    import zenoh

    from sitl_harness.truth import truth_key

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", f'["{zenoh_endpoint}"]')
    session = zenoh.open(conf)
    return session, session.declare_publisher(truth_key(swarm, node))


def _connect_sitl(mavlink: str, node: str) -> Any:
    """The bridge's pymavlink link, retried while the SITL's port is not up yet."""
    import time

    from pymavlink import mavutil

    while True:
        try:
            # a harness helper, not a companion: the ground must not take it for one
            return mavutil.mavlink_connection(mavlink, source_system=250, source_component=25)
        except ConnectionRefusedError:
            print(f"truth bridge {node}: {mavlink} refused the connection, retrying", flush=True)
            time.sleep(1.0)


def _helper_heartbeat(link: Any) -> None:
    """A udpout link must speak first; harmless on TCP."""
    link.mav.heartbeat_send(18, 8, 0, 0, 0)  # MAV_TYPE_ONBOARD_CONTROLLER, AUTOPILOT_INVALID


def _bridge(
    link: Any, target: int, truth: TruthAssembler, pub: Any, boot: SpeedupBoot | None,
    rate_hz: float,
) -> None:  # fmt: skip
    """Boot (with `boot`), then publish every pose the SITL's messages complete, for ever."""
    import time

    node = truth.node
    booting = boot is not None
    print(f"truth bridge {node}: " + ("booting fast" if booting else "publishing"), flush=True)
    t_start = time.monotonic()
    last_hb = last_request = -math.inf
    while True:
        now = time.monotonic()
        if now - last_hb >= 1.0:
            _helper_heartbeat(link)
            last_hb = now
        if now - truth.last_position_t_s > 2.0 and now - last_request >= 2.0:
            # SITL drops requests made before it is ready: repeat them until positions flow,
            # and again whenever they stop
            for msg_id in (32, 30, 164):  # LOCAL_POSITION_NED, ATTITUDE, SIMSTATE
                link.mav.command_long_send(target, 1, 511, 0, msg_id, 1e6 / rate_hz,
                                           0, 0, 0, 0, 0)  # fmt: skip  # SET_MESSAGE_INTERVAL
            last_request = now
        if booting and boot is not None and (value := boot.param_set_due(now)) is not None:
            link.mav.param_set_send(target, 1, SPEEDUP_PARAM.encode(), value,
                                    MAV_PARAM_TYPE_REAL32)  # fmt: skip
        msg = link.recv_match(  # blocking: without it pymavlink returns at once (a busy loop)
            type=["LOCAL_POSITION_NED", "ATTITUDE", "HEARTBEAT", "SIMSTATE", "PARAM_VALUE"],
            blocking=True, timeout=0.2 if booting else 1.0,
        )  # fmt: skip
        if msg is None:
            continue
        if booting and boot is not None:
            boot.feed(msg)
            if boot.done:
                booting = False
                print(f"truth bridge {node}: booted in {time.monotonic() - t_start:.1f} s "
                      f"(SIM_SPEEDUP {boot.boot_speedup:g} -> {boot.run_speedup:g}); "
                      "publishing", flush=True)  # fmt: skip
        pose = truth.feed(msg, time.monotonic())
        if truth.note:
            print(f"truth bridge {node}: {truth.note}", flush=True)
            truth.note = ""
        if pose is not None and not booting:
            pub.put(pose.encode())


def _main(argv: Sequence[str] | None = None) -> int:
    import argparse

    parser = argparse.ArgumentParser(prog="python -m sitl_harness.fullstack.launchers")
    sub = parser.add_subparsers(dest="command", required=True)
    tb = sub.add_parser("truth-bridge", help="publish a real SITL's pose as truth on zenoh")
    tb.add_argument("--mavlink", required=True)
    tb.add_argument("--node", required=True)
    tb.add_argument("--home", required=True, help="NORTH,EAST of the SITL's home in metres")
    tb.add_argument("--swarm", required=True)
    tb.add_argument("--zenoh", required=True)
    tb.add_argument("--sysid", type=int, default=None)
    tb.add_argument(
        "--boot-speedup",
        type=float,
        default=None,
        help="boot an ArduPilot SITL at this SIM_SPEEDUP, then --run-speedup",
    )
    tb.add_argument("--run-speedup", type=float, default=1.0)
    tb.add_argument(
        "--origin", default=",".join(f"{v:g}" for v in DEFAULT_ORIGIN_LAT_LON_ALT[:2]),
        help="LAT,LON the SITL homes were placed around (SIMSTATE is converted around it)",
    )  # fmt: skip
    args = parser.parse_args(argv)
    north, east = (float(v) for v in args.home.split(","))
    origin = tuple(float(v) for v in args.origin.split(","))
    try:
        truth_bridge(
            args.mavlink, args.node, (north, east), args.swarm, args.zenoh, args.sysid,
            origin=origin,
            boot=None if args.boot_speedup is None
            else SpeedupBoot(args.boot_speedup, args.run_speedup),
        )  # fmt: skip
    except KeyboardInterrupt:
        return 0
    return 0


if __name__ == "__main__":
    raise SystemExit(_main())
