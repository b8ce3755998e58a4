"""Full-stack swarm runs: the processes one run starts, in order, and how it ends.

One run (`run_sim`): a zenoh router in this process (which also records ground truth), the air
node, one autopilot per drone (see `sitl_harness.fullstack.launchers`) and one companion daemon
per drone (`swarmlink fly` with a generated config), each in its own supervised process, and a
ground station (`ground.app.Ground`, what `swarmlink ground` runs) in this process, connected to
every autopilot's spare (GCS) MAVLink port: the companions' heartbeats, status texts and
estimates reach it through the autopilots' routing, as on a field, and the live view shows what
it heard (optionally also served to Foxglove, `foxglove=HOST:PORT`). Every
drone takes off to `takeoff_height_m` in guided/offboard mode from a corner and flies the room
task of the paper's sec. 5.1; ground truth is watched for collisions and arena exits. At the
duration (or a collision with `stop_on_collision`, a child crash, or Ctrl-C/SIGTERM) everything
is stopped in order (daemons, then autopilots, then the air node) and DIR receives:

    scenario.toml     the resolved scenario (every option; it reruns the same run)
    seeds.json        the seed of every random part, derived from the scenario's one seed
    configs/droneN.toml   each daemon's generated configuration
    keys/             the swarm key the daemons authenticate with and, with the built-in
                      vehicle, each drone's MAVLink signing key mavlinkN.key (mode 0600)
    droneN.mcap       each daemon's flight log (estimates, commands, rules, events)
    truth.mcap        every truth pose the vehicles published
    ground.mcap       everything the ground station heard (`swarmlink ground report` reads it)
    metrics.json      `ground.metrics.run_metrics` of the run (+ run facts)
    report.png        trajectories, range/bearing error per pair, rule timeline
    logs/NAME.log     every child's output

Times in metrics.json are seconds since the last drone reached its take-off height (`t0`).
The scenario is `sitl_harness.fullstack.scenario`'s; metrics.json, report.png and the run's data
on one grid are `sitl_harness.fullstack.outputs`'s.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import shutil
import socket
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import zenoh

from companion.autopilot.signing import load_signing_key
from companion.config import CompanionConfig, drone_config, write_config
from companion.configfile import merge_overrides
from companion.errors import ConfigError
from ground.app import Ground
from ground.endpoints import parse_endpoint
from ground.errors import GroundError
from ground.metrics import square_arena
from ground.record import GroundRecorder
from sitl_harness.air import READY_LINE, AirConfig, air_argv
from sitl_harness.channel import ChannelParams
from sitl_harness.errors import HarnessError, ScenarioError, SimError
from sitl_harness.fullstack import launchers
from sitl_harness.fullstack.launchers import DroneSlot, Launcher, start_positions
from sitl_harness.fullstack.live import LiveView, drone_views, ground_status
from sitl_harness.fullstack.outputs import write_outputs
from sitl_harness.fullstack.processes import (
    ChildCrashed,
    ChildExit,
    ChildNotReady,
    ChildSpec,
    Supervisor,
    sigterm_as_interrupt,
)
from sitl_harness.fullstack.scenario import Scenario, derive_seeds, scenario_to_toml
from sitl_harness.fullstack.truthlog import TruthRecorder
from sitl_harness.truth import TruthPose

__all__ = ["PREVIOUS_OUTPUTS", "SimResult", "SwarmRun", "free_ports", "run_sim"]

log = logging.getLogger(__name__)


def free_ports(n: int) -> list[int]:
    """`n` distinct free TCP ports on 127.0.0.1 (all bound at once, then released)."""
    socks = []
    try:
        for _ in range(n):
            s = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            s.bind(("127.0.0.1", 0))
            socks.append(s)
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


@dataclass
class SimResult:
    """What a run produced and how it ended."""

    out_dir: Path
    exit_code: int
    metrics: dict[str, Any] = field(default_factory=dict)
    files: dict[str, Path] = field(default_factory=dict)
    ended_by: str = "duration"  #: duration | collision | interrupted | crash | error
    error: str | None = None


#: a drone counts as airborne at this share of the take-off height
AIRBORNE_SHARE = 0.8
#: what a run writes into DIR (removed when a new run reuses the directory)
PREVIOUS_OUTPUTS = (
    "scenario.toml", "seeds.json", "metrics.json", "report.png", "truth.mcap", "drone*.mcap",
    "ground.mcap", "configs", "logs", "keys", "ardupilot", "px4",
)  # fmt: skip
#: with stop_on_collision, truth is still recorded this long after the contact was seen
COLLISION_TAIL_S = 0.5
#: how often the ground view is published to Foxglove (as `swarmlink ground`'s default)
FOXGLOVE_PUBLISH_S = 0.2
#: supervisor stages: the air node, the autopilots, the daemons (stopped in reverse)
AIR_STAGE, AUTOPILOT_STAGE, DAEMON_STAGE = 0, 1, 2


def run_sim(
    scenario: Scenario, out_dir: Path, stream: TextIO | None = None, foxglove: str | None = None
) -> SimResult:
    """Run one full-stack simulation; always stops every child and writes what was recorded.

    `foxglove` ("HOST:PORT", "" for the default 127.0.0.1:8765) also serves the ground's live
    view to Foxglove while the run flies.
    """
    stream = stream if stream is not None else sys.stdout
    return SwarmRun(scenario, Path(out_dir), stream, foxglove=foxglove).run()


class _MessageLines:
    """A text stream whose lines go to `LiveView.message` (the ground's events, above the block)."""

    def __init__(self, live: LiveView) -> None:
        self.live = live
        self._partial = ""

    def write(self, text: str) -> int:
        *lines, self._partial = (self._partial + text).split("\n")
        for line in lines:
            self.live.message(line)
        return len(text)

    def flush(self) -> None:
        pass

    def isatty(self) -> bool:
        return False


@dataclass
class _Opened:
    """What the start-up steps opened so far (later steps use the earlier ones'), and the
    closers of what they opened, in the order it was opened."""

    router: Any = None
    endpoint: str = ""
    truth: TruthRecorder | None = None
    launcher: Launcher | None = None
    fox: Any = None
    closers: list[Callable[[], None]] = field(default_factory=list)


#: one start-up step of a run: it starts something and records it (and its closer) in `_Opened`
_StartStep = Callable[[Supervisor, _Opened], None]


class SwarmRun:
    """One run: start in order, watch, stop in reverse order, write the outputs."""

    def __init__(
        self, scenario: Scenario, out_dir: Path, stream: TextIO, foxglove: str | None = None
    ):
        self.sc = scenario
        self.foxglove = foxglove
        self.out_dir = out_dir
        self.stream = stream
        homes = start_positions(
            scenario.drones, scenario.arena_m, scenario.start_inset_m, scenario.diameter_m
        )
        yaw = math.radians(scenario.yaw_deg)
        self.slots = [DroneSlot(i, i + 1, home, yaw) for i, home in enumerate(homes)]
        self.nodes = [slot.name for slot in self.slots]
        self.seeds = derive_seeds(scenario.seed, scenario.drones)
        self.live = LiveView(stream, scenario.live)
        self.files: dict[str, Path] = {}
        self.collisions_seen = 0
        self.left_arena: set[str] = set()
        self.timing_s: dict[str, float | None] = {}
        self.supervisor: Supervisor | None = None  #: while the run is on (tests peek at PIDs)
        self.ground: Ground | None = None  #: the run's ground station, once the autopilots run
        self._next_publish_s = -math.inf
        # a bad [daemon] table must fail here, before any process starts
        check = _PlaceholderLauncher(launchers.LaunchContext(scenario.swarm, "", out_dir))
        self.daemon_config(self.slots[0], check, "tcp/127.0.0.1:7447", False)

    # -- the run ---------------------------------------------------------------------------

    def prepare_out_dir(self) -> None:
        """Create DIR; a previous run's outputs there are removed, anything else is refused."""
        out = self.out_dir
        if out.exists() and any(out.iterdir()):
            if not (out / "scenario.toml").exists():
                raise ScenarioError(
                    f"output directory {out} is not empty and holds no earlier `swarmlink sim` "
                    "run: choose another --out"
                )
            for pattern in PREVIOUS_OUTPUTS:
                for path in out.glob(pattern):
                    if path.is_dir():
                        shutil.rmtree(path)
                    else:
                        path.unlink()
            self.live.message(f"replacing the earlier run in {out}")
        out.mkdir(parents=True, exist_ok=True)

    def run(self) -> SimResult:
        """The whole run; the live view is closed whatever happens (its last table stays)."""
        try:
            return self._run()
        finally:
            self.live.close()

    def _run(self) -> SimResult:
        self.prepare_out_dir()
        self._write_inputs()
        sc = self.sc
        self.live.message(
            f"swarmlink sim: {sc.drones} {sc.autopilot} drone(s), {sc.arena_m:g} m arena, "
            f"{sc.duration_s:g} s of flight, {sc.radio} radio, seed {sc.seed}, "
            f"avoidance {'on' if sc.avoidance else 'OFF'} -> {self.out_dir}"
        )
        result = SimResult(self.out_dir, exit_code=0)
        sup = self.supervisor = Supervisor(self.out_dir / "logs")
        opened = _Opened()
        t0: float | None = None
        t_start = time.monotonic()
        cpu_start = time.process_time()
        with sigterm_as_interrupt():
            try:
                for step in self.start_up():
                    step(sup, opened)
                truth, launcher = opened.truth, opened.launcher
                assert truth is not None and launcher is not None  # the start-up made them
                t0 = self._wait_airborne(sup, truth, launcher.takeoff_timeout_s, t_start)
                result.ended_by = self._fly(sup, truth, t0)
            except (KeyboardInterrupt, Exception) as exc:
                self._record_failure(exc, result)
            finally:
                t_end = time.monotonic()
                exits = self._shut_down(sup, opened, result)
        t_stopped = time.monotonic()
        self.timing_s = {
            "start_to_airborne": None if t0 is None else t0 - t_start,
            "flight": t_end - (t0 if t0 is not None else t_end),
            "shutdown": t_stopped - t_end,
            "harness_cpu_s": time.process_time() - cpu_start,  # this process: router, recorder
        }
        self.live.message(f"stopped every process in {t_stopped - t_end:.1f} s; writing outputs")
        self._write_outputs(result, t0, t_end, exits)
        return result

    def start_up(self) -> tuple[_StartStep, ...]:
        """What a run starts, in order; each step's closer runs in reverse at the end.

        The supervised children (air node, autopilots, daemons) are stopped first, in reverse
        stage order, the ground station once the daemons are down; then the steps' closers.
        """
        return (
            self._open_router,
            self._open_truth,
            self._make_launcher,
            self._open_foxglove,  # a port in use fails the run before anything starts
            self._start_air,
            self._start_autopilots,
            self._start_ground,
            self._start_daemons,
        )

    def _record_failure(self, exc: BaseException, result: SimResult) -> None:
        """Record in `result` how the run ended on `exc` (an interrupt, a crash, an error)."""
        if isinstance(exc, KeyboardInterrupt):
            result.ended_by, result.exit_code = "interrupted", 130
            self.live.message("interrupted: stopping every process, keeping what was recorded")
        elif isinstance(exc, ChildCrashed):
            result.ended_by, result.exit_code, result.error = "crash", 1, str(exc)
            self.live.message(f"a process crashed: {exc}")
        elif isinstance(exc, (ChildNotReady, HarnessError)):
            result.ended_by, result.exit_code, result.error = "error", 1, str(exc)
            self.live.message(f"the run could not go on: {exc}")
        else:  # a bug: still stop everything and keep what was recorded
            log.exception("swarmlink sim failed")
            result.ended_by, result.exit_code, result.error = "error", 1, repr(exc)
            self.live.message(f"the run failed unexpectedly: {exc!r}")

    def _shut_down(self, sup: Supervisor, opened: _Opened, result: SimResult) -> list[ChildExit]:
        """Stop the children (the ground hangs up after the daemons), then close in reverse."""
        try:  # the ground hangs up once the daemons stopped (their last words recorded)
            exits = sup.stop(after_stage=self._close_ground_after)
        except KeyboardInterrupt:
            exits = sup.exits  # a second Ctrl-C: the children were killed
            result.ended_by, result.exit_code = "interrupted", 130
        self._close_ground_after(DAEMON_STAGE)
        for close in reversed(opened.closers):
            close()
        return exits

    def _write_outputs(
        self, result: SimResult, t0: float | None, t_end: float, exits: list[ChildExit]
    ) -> None:
        """metrics.json and report.png into `result`; a failure here keeps the logs and MCAPs."""
        try:
            result.metrics, files = write_outputs(
                self.sc, self.out_dir, self.slots, result.ended_by, result.error, t0, t_end,
                exits, self.timing_s,
            )  # fmt: skip
            self.files.update(files)
        except Exception as exc:  # never lose the run's files to a bug in the summary
            log.exception("writing the run's outputs failed")
            result.exit_code = result.exit_code or 1
            result.error = result.error or f"writing the outputs failed: {exc!r}"
            self.live.message(f"writing the outputs failed: {exc!r} (the logs and MCAPs stay)")
        result.files = dict(self.files)

    def _write_inputs(self) -> None:
        path = self.out_dir / "scenario.toml"
        path.write_text(scenario_to_toml(self.sc), encoding="utf-8")
        seeds = self.out_dir / "seeds.json"
        seeds.write_text(json.dumps(self.seeds, indent=2) + "\n", encoding="utf-8")
        self.files.update(scenario=path, seeds=seeds)
        self._write_keys()

    def _open_router(self, sup: Supervisor, opened: _Opened) -> None:
        """A zenoh router in this process on a free loopback port (no zenohd needed)."""
        last: Exception | None = None
        for _ in range(5):  # a free port can be taken by someone else before we bind it
            endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
            conf = zenoh.Config()
            conf.insert_json5("mode", '"router"')
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
            try:
                router = zenoh.open(conf)
            except zenoh.ZError as exc:
                last = exc
                continue
            opened.router, opened.endpoint = router, endpoint
            opened.closers.append(router.close)
            return
        raise SimError(f"cannot open the zenoh router on a loopback port: {last}")

    def _open_truth(self, sup: Supervisor, opened: _Opened) -> None:
        """truth.mcap: every truth pose published through the router."""
        recorder = opened.truth = TruthRecorder(self.out_dir / "truth.mcap")
        opened.closers.append(recorder.close)
        recorder.attach(opened.router, self.sc.swarm)
        self.files["truth"] = recorder.path

    def _make_launcher(self, sup: Supervisor, opened: _Opened) -> None:
        opened.launcher = self._launcher(opened.endpoint)

    def _launcher(self, endpoint: str) -> Launcher:
        ctx = launchers.LaunchContext(self.sc.swarm, endpoint, self.out_dir)
        if self.sc.autopilot == "ardupilot":
            ap = self.sc.ardupilot
            defaults = ap.defaults
            beside = ap.binary.parent / "copter.parm" if ap.binary is not None else None
            if defaults is None and beside is not None and beside.is_file():
                defaults = beside
                self.live.message(f"ArduPilot SITL defaults: {beside} (beside the binary)")
            elif defaults is None:
                self.live.message(
                    "warning: no --defaults parameter file for ArduPilot SITL; stock SITL is "
                    "normally started with Tools/autotest/default_params/copter.parm"
                )
            return launchers.ArduPilotLauncher(
                ctx, ap.binary, defaults, ap.model, ap.speedup, boot_speedup=ap.boot_speedup
            )
        if self.sc.autopilot == "px4":
            return launchers.Px4Launcher(ctx, self.sc.px4.binary)
        v = self.sc.vehicle
        extra = ["--rate-hz", f"{v.rate_hz:g}", "--truth-rate-hz", f"{v.truth_rate_hz:g}"]
        if v.noise:
            extra += ["--noise", v.noise]
        ports = free_ports(2 * self.sc.drones)  # each vehicle: the daemon's port and a GCS port
        return launchers.BuiltinLauncher(
            ctx, ports[: self.sc.drones], v.flavour, self.seeds["vehicles"], extra,
            gcs_ports=ports[self.sc.drones :], signing_key=self.signing_key_path,
        )  # fmt: skip

    def _close_ground_after(self, stage: int) -> None:
        """Close the ground's links once the daemons are down, before the autopilots stop."""
        if stage <= DAEMON_STAGE and self.ground is not None:
            self.ground.close()
            self.ground = None

    def _open_foxglove(self, sup: Supervisor, opened: _Opened) -> None:
        """The Foxglove live view, with `foxglove` set (a port in use fails the run here)."""
        if self.foxglove is None:
            return
        from ground.foxglove_view import FoxgloveView, parse_host_port

        try:
            host, port = parse_host_port(self.foxglove)
            fox = FoxgloveView(host, port, diameter_m=self.sc.diameter_m, arena_m=self.sc.arena_m)
        except (ValueError, GroundError, OSError, RuntimeError) as exc:
            msg = f"--foxglove {self.foxglove!r}: cannot serve the live view: {exc}"
            raise SimError(msg) from None
        self.live.message(f"Foxglove: {fox.url} (open it in Foxglove: {fox.app_url()})")
        self.live.banner = f"Foxglove: {fox.url}"  # short: a wrapped line would break the redraw
        opened.fox = fox
        opened.closers.append(fox.close)

    def _start_ground(self, sup: Supervisor, opened: _Opened) -> None:
        """The run's ground station on each autopilot's GCS port (signed like the daemon's link),
        recording to ground.mcap."""
        recorder = GroundRecorder(self.out_dir / "ground.mcap")
        opened.closers.append(recorder.close)
        self.files["ground"] = recorder.path
        launcher, fox = opened.launcher, opened.fox
        assert launcher is not None
        endpoints, keys = [], {}
        for slot in self.slots:
            spec = launcher.ground_connection(slot)
            if spec is None:
                continue
            ep = parse_endpoint(spec)
            endpoints.append(ep)
            key_file = self.signing_key_path(slot)
            if key_file is not None:
                keys[ep.spec] = load_signing_key(key_file)
        if not endpoints:
            self.live.message(f"no ground link: the {launcher.name} launcher has no spare port")
        self.ground = Ground(
            endpoints, recorder=recorder, foxglove=fox, out=_MessageLines(self.live),  # type: ignore[arg-type]
            signing_keys=keys, origin=launchers.DEFAULT_ORIGIN_LAT_LON_ALT[:2],
        ).start()  # fmt: skip
        self.live.message(
            "ground station on "
            + (", ".join(ep.spec for ep in endpoints) or "nothing")
            + f" -> {recorder.path.name}"
        )

    def _start_air(self, sup: Supervisor, opened: _Opened) -> None:
        """The air node: the radio channel between the daemons, through the router."""
        endpoint = opened.endpoint
        c = self.sc.channel
        channel = ChannelParams(
            pn_dbm=c.pn_dbm, gamma=c.gamma, rssi_noise_db=c.rssi_noise_db, lobes=c.lobes,
            lobe_weights=c.lobe_weights, loss_prob=c.loss_prob, delay_s=c.delay_s,
            delay_jitter_s=c.delay_jitter_s, max_range_m=c.max_range_m,
            uwb_noise_m=c.uwb_noise_m, measure=self.sc.radio,
        )  # fmt: skip
        config = AirConfig(
            self.sc.swarm, listen=(), connect=(endpoint,), seed=self.seeds["air"], channel=channel
        )
        air = sup.start(ChildSpec("air", air_argv(config), stage=0, dump_stacks_on_hang=True))
        self.live.message(f"started the air node (pid {air.pid}), router {endpoint}")
        sup.wait_for_log(air, READY_LINE, self.sc.boot_timeout_s)

    def _start_autopilots(self, sup: Supervisor, opened: _Opened) -> None:
        """Every drone's autopilot; with a launcher that needs it, wait for their truth poses."""
        launcher, recorder = opened.launcher, opened.truth
        assert launcher is not None and recorder is not None
        for slot in self.slots:
            for spec in launcher.autopilot_children(slot):
                sup.start(spec)
        if not launcher.truth_before_daemons:
            self.live.message(f"started {self.sc.drones} {launcher.name} autopilot(s)")
            return
        self.live.message(
            f"started {self.sc.drones} {launcher.name} autopilot(s); waiting for their truth poses"
        )
        try:
            sup.wait_until(
                lambda: set(self.nodes) <= set(recorder.latest()),
                self.sc.boot_timeout_s + launcher.takeoff_timeout_s,
                "every vehicle to publish its truth pose",
            )
        except ChildNotReady as exc:
            missing = [n for n in self.nodes if n not in recorder.latest()]
            raise ChildNotReady(
                f"{exc}: no truth from drone(s) {', '.join(missing)} (see logs/vehicleN.log)"
            ) from None

    def key_path(self, slot: DroneSlot) -> Path:
        """The swarm key file drone `slot` uses (one file shared by the swarm)."""
        return self.out_dir / "keys" / "swarm.key"

    def signing_key_path(self, slot: DroneSlot) -> Path | None:
        """Drone `slot`'s MAVLink signing key file (shared with its vehicle), None: unsigned."""
        if not self.sc.signs_mavlink:
            return None
        return self.out_dir / "keys" / f"mavlink{slot.node_id}.key"

    def _write_keys(self) -> None:
        """Swarm and signing keys derived from the seed, mode 0600 (looser ones are refused)."""
        for slot in self.slots:
            for path in (self.key_path(slot), self.signing_key_path(slot)):
                if path is None or path.exists():
                    continue
                path.parent.mkdir(mode=0o700, exist_ok=True)
                material = f"swarmlink-sim/{self.sc.seed}/{path.name}".encode()
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
                with os.fdopen(fd, "w") as fh:
                    fh.write(hashlib.sha256(material).hexdigest() + "\n")

    def daemon_config(
        self, slot: DroneSlot, launcher: Launcher, endpoint: str, with_key: bool = True
    ) -> CompanionConfig:
        """Drone `slot`'s daemon configuration: exactly what `swarmlink fly` would load.

        Messages are authenticated with a swarm key (as a deployment would) and, with the
        built-in vehicle, the MAVLink link is signed (`with_key=False`: neither); with avoidance
        off, `task.avoidance = false`: each drone still hears and estimates the others, but
        their cones never steer it, so only the wall rule acts.
        """
        sc = self.sc
        overrides: dict[str, Any] = {
            "swarm": sc.swarm,
            "autopilot": {
                "connection": launcher.daemon_connection(slot),
                "backend": launcher.backend,
                "connect_timeout_s": sc.boot_timeout_s,
            },
            "radio": {"spec": f"zenoh:{sc.swarm}/{slot.node_id}?connect={endpoint}"},
            "rates": {"radio_hz": sc.radio_hz, "control_hz": sc.control_hz},
            "flight": {
                "arm_and_takeoff": True,
                "takeoff_height_m": sc.takeoff_height_m,
                "takeoff_timeout_s": launcher.takeoff_timeout_s,
            },
            "cones": {"drone_radius_m": sc.diameter_m / 2},
            "task": {
                "method": sc.method,
                "nominal_speed_mps": sc.nominal_speed_mps,
                "safe_distance_m": sc.safe_distance_m,
                "avoidance": sc.avoidance,
            },
            "arena": {
                "north_min_m": 0.0,
                "north_max_m": sc.arena_m,
                "east_min_m": 0.0,
                "east_max_m": sc.arena_m,
                **launcher.arena_origin(slot),
            },
            "safety": {"shutdown_action": "land"},
            "log": {
                "path": str((self.out_dir / f"drone{slot.node_id}.mcap").absolute()),
                "flush_interval_s": 0.5,  # the live view reads the logs as they grow
            },
        }
        signing_key = self.signing_key_path(slot)
        if with_key:
            overrides["key_file"] = str(self.key_path(slot).absolute())
            if signing_key is not None:
                overrides["autopilot"]["signing_key_file"] = str(signing_key.absolute())
                overrides["autopilot"]["require_signing"] = True
        try:
            return drone_config(slot.node_id, **merge_overrides(overrides, sc.daemon))
        except ConfigError as exc:
            raise ScenarioError(
                f"the daemon configuration this scenario makes is invalid "
                f"(check the [daemon] table): {exc}"
            ) from None

    def _start_daemons(self, sup: Supervisor, opened: _Opened) -> None:
        """One companion daemon (`swarmlink fly`) per drone, each with its generated config."""
        launcher, endpoint = opened.launcher, opened.endpoint
        assert launcher is not None
        conf_dir = self.out_dir / "configs"
        conf_dir.mkdir(exist_ok=True)
        for slot in self.slots:
            cfg = self.daemon_config(slot, launcher, endpoint)
            path = write_config(cfg, conf_dir / f"drone{slot.node_id}.toml")
            self.files[f"config{slot.node_id}"] = path
            self.files[f"flightlog{slot.node_id}"] = self.out_dir / f"drone{slot.node_id}.mcap"
            argv = [sys.executable, "-m", "swarmlink", "fly", "--config", str(path)]
            sup.start(
                ChildSpec(
                    f"daemon{slot.node_id}",
                    argv,
                    stage=DAEMON_STAGE,
                    stop_timeout_s=15.0,
                    dump_stacks_on_hang=True,
                )
            )
        self.live.message(f"started {self.sc.drones} companion daemon(s); taking off")

    def _wait_airborne(
        self, sup: Supervisor, recorder: TruthRecorder, timeout_s: float, t_start: float
    ) -> float:
        height = AIRBORNE_SHARE * self.sc.takeoff_height_m
        seen: dict[str, TruthPose] = {}

        def airborne() -> bool:
            seen.clear()
            seen.update(recorder.latest())  # one snapshot: what is shown is what is judged
            self._show(seen, time.monotonic() - t_start, "taking off")
            return all(
                n in seen and seen[n].armed and seen[n].height_m >= height for n in self.nodes
            )

        try:
            sup.wait_until(
                airborne, timeout_s + self.sc.boot_timeout_s, "every drone to take off", poll_s=0.1
            )
        except ChildNotReady as exc:
            latest = recorder.latest()

            def describe(n: str) -> str:
                if n not in latest:
                    return f"{n}: no truth"
                armed = "armed" if latest[n].armed else "disarmed"
                return f"{n}: {armed} at {latest[n].height_m:.2f} m"

            state = ", ".join(describe(n) for n in self.nodes)
            raise ChildNotReady(f"{exc} ({state}; see logs/daemonN.log)") from None
        self._show(seen, time.monotonic() - t_start, "airborne")  # a fresh line, then the news
        heights = ", ".join(f"{seen[n].height_m:.2f}" for n in self.nodes)
        self.live.message(
            f"all {self.sc.drones} drones airborne ({heights} m); flying the room task for "
            f"{self.sc.duration_s:g} s"
        )
        return time.monotonic()

    def _fly(self, sup: Supervisor, recorder: TruthRecorder, t0: float) -> str:
        arena = square_arena(self.sc.arena_m)
        contacts: set[tuple[str, str]] = set()
        stop_at: float | None = None  # with stop_on_collision: a moment after the first contact
        while True:
            now = time.monotonic()
            if stop_at is not None and now >= stop_at:
                return "collision"
            if now - t0 >= self.sc.duration_s:
                return "duration"
            sup.check()
            latest = recorder.latest()
            for a_i, a in enumerate(self.nodes):
                if a not in latest:
                    continue
                pa = latest[a]
                if (
                    arena.border_distance_m((pa.north_m, pa.east_m)) < 0
                    and a not in self.left_arena
                ):
                    self.left_arena.add(a)
                    self.live.message(f"t={now - t0:6.1f} s: drone {a} left the arena")
                for b in self.nodes[a_i + 1 :]:
                    if b not in latest:
                        continue
                    pb = latest[b]
                    dist = math.hypot(pa.north_m - pb.north_m, pa.east_m - pb.east_m)
                    if dist < self.sc.diameter_m and (a, b) not in contacts:
                        contacts.add((a, b))
                        self.collisions_seen += 1
                        self.live.message(
                            f"t={now - t0:6.1f} s: COLLISION of drones {a} and {b} at "
                            f"north {0.5 * (pa.north_m + pb.north_m):.2f} m, "
                            f"east {0.5 * (pa.east_m + pb.east_m):.2f} m"
                        )
                        if self.sc.stop_on_collision and stop_at is None:
                            stop_at = now + COLLISION_TAIL_S  # record the contact itself
                    elif dist > 1.05 * self.sc.diameter_m:
                        contacts.discard((a, b))
            self._show(latest, now - t0)
            time.sleep(0.1)

    def _show(self, latest: Mapping[str, TruthPose], t_s: float, phase: str = "flying") -> None:
        status = None
        if self.ground is not None:
            self.ground.step()  # what the ground heard since the last look: record, view, events
            now = self.ground.clock()
            if self.ground.foxglove is not None and now >= self._next_publish_s:
                self.ground.foxglove.publish(self.ground.view, now)
                self._next_publish_s = now + FOXGLOVE_PUBLISH_S
            status = ground_status(self.ground.view, self.nodes)
        views = drone_views(self.nodes, latest, status)
        self.live.update(t_s, self.sc.duration_s, views, self.collisions_seen, phase)


class _PlaceholderLauncher(Launcher):
    """Stands in for a launcher to validate the daemon configs before anything starts."""

    name, backend, takeoff_timeout_s = "check", "pymavlink", 30.0

    def daemon_connection(self, slot: DroneSlot) -> str:
        return "tcp:127.0.0.1:5760"

    def arena_origin(self, slot: DroneSlot) -> dict[str, float]:
        return {}
