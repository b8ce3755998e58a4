"""Full-stack swarm runs: the scenario, the processes it starts, and what it writes.

One run (`run_sim`): a zenoh router in this process (which also records ground truth), the air
node, one autopilot per drone (see `sitl_harness.fullstack.launchers`) and one companion daemon
per drone (`swarmlink fly` with a generated config), each in its own supervised process. Every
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
    metrics.json      `ground.metrics.run_metrics` of the run (+ run facts)
    report.png        trajectories, range/bearing error per pair, rule timeline
    logs/NAME.log     every child's output

Times in metrics.json are seconds since the last drone reached its take-off height (`t0`).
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
import tomllib
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TextIO

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from sitl_harness.errors import HarnessError

SCENARIO_KEYS_DOC = "configs/scenarios/default.toml"
log = logging.getLogger(__name__)


class ScenarioError(HarnessError, ValueError):
    """A scenario file or option cannot be used; the message names the key and the problem."""


class SimError(HarnessError):
    """A run could not start or finish (a child crashed, a drone never took off...)."""


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, validate_default=True)


class ChannelSection(_Section):
    """The emulated radio channel (sitl_harness.channel.ChannelParams; paper sec. 6.1)."""

    pn_dbm: float = -63.0
    gamma: float = Field(2.0, gt=0)
    rssi_noise_db: float = Field(5.0, ge=0)
    lobes: bool = True
    lobe_weights: tuple[float, float, float, float, float, float] = (1.0,) * 6
    loss_prob: float = Field(0.0, ge=0, lt=1)
    delay_s: float = Field(0.0, ge=0, le=5)
    delay_jitter_s: float = Field(0.0, ge=0, le=5)
    max_range_m: float = Field(math.inf, gt=0)
    uwb_noise_m: float = Field(0.1, ge=0)


class VehicleSection(_Section):
    """The built-in vehicle (`swarmlink vehicle`)."""

    flavour: Literal["ardupilot", "px4"] = "ardupilot"
    rate_hz: float = Field(50.0, ge=10, le=1000, description="physics rate")
    truth_rate_hz: float = Field(20.0, ge=1, le=200)
    noise: str = Field("", description="report noise, e.g. vel=0.05,pos=0.1,yaw=0.01")


class ArduPilotSection(_Section):
    """Stock ArduPilot Copter SITL (`--autopilot ardupilot`)."""

    binary: Path | None = Field(None, description="path of the arducopter SITL binary")
    defaults: Path | None = Field(None, description="parameter file (e.g. copter.parm)")
    model: str = "+"
    speedup: float = Field(1.0, gt=0, le=1, description="only real time is supported here")


class Px4Section(_Section):
    """PX4 SITL with its SIH model (`--autopilot px4`)."""

    binary: Path | None = Field(None, description="path of the px4 SITL binary")


class Scenario(_Section):
    """Everything one `swarmlink sim` run needs; every key is settable from a scenario TOML."""

    swarm: str = Field("sim", pattern=r"^[A-Za-z0-9_-]{1,32}$")
    drones: int = Field(3, ge=1, le=64)
    arena_m: float = Field(4.0, gt=0.5, le=1000, description="side of the square arena")
    diameter_m: float = Field(0.5, gt=0, le=5, description="MAV diameter: closer is a collision")
    duration_s: float = Field(60.0, gt=0, le=86400, description="flight after all took off")
    autopilot: Literal["builtin", "ardupilot", "px4"] = "builtin"
    radio: Literal["rssi", "uwb"] = "rssi"
    seed: int = Field(0, ge=0, lt=2**32)
    avoidance: bool = Field(
        True, description="False: neighbours are estimated but never avoided: wall rule only"
    )
    stop_on_collision: bool = False
    mavlink_signing: bool | None = Field(
        None,
        description="MAVLink 2 signing, required at both ends, between each daemon and its "
        "autopilot; None: on with the built-in vehicle, off with ArduPilot/PX4 SITL (their keys "
        "would have to be set up in the autopilot first)",
    )
    takeoff_height_m: float = Field(1.5, gt=0.2, le=50)
    start_inset_m: float = Field(0.4, ge=0, description="homes this far in from the corners")
    yaw_deg: float = Field(0.0, ge=-360, le=360, description="every drone's heading (paper: 0)")
    nominal_speed_mps: float = Field(0.5, gt=0, le=5)
    safe_distance_m: float = Field(0.25, ge=0, description="d_safe of the wall rule M1")
    control_hz: float = Field(10.0, ge=5, le=50)
    radio_hz: float = Field(5.0, ge=0.5, le=50)
    live: Literal["auto", "tty", "plain", "off"] = "auto"
    boot_timeout_s: float = Field(60.0, gt=0, description="wait this long for processes")
    channel: ChannelSection = ChannelSection()
    vehicle: VehicleSection = VehicleSection()
    ardupilot: ArduPilotSection = ArduPilotSection()
    px4: Px4Section = Px4Section()
    daemon: dict[str, Any] = Field(
        default_factory=dict,
        description="extra keys merged into every daemon config (companion.config sections)",
    )

    @model_validator(mode="after")
    def _consistent(self) -> Scenario:
        if self.autopilot == "ardupilot" and self.ardupilot.binary is None:
            raise ValueError("autopilot 'ardupilot' needs ardupilot.binary (--sitl-binary PATH)")
        if self.autopilot == "px4" and self.px4.binary is None:
            raise ValueError("autopilot 'px4' needs px4.binary (--px4-binary PATH)")
        binary = {"ardupilot": self.ardupilot.binary, "px4": self.px4.binary}.get(self.autopilot)
        if binary is not None and not (binary.is_file() and os.access(binary, os.X_OK)):
            raise ValueError(f"{self.autopilot}.binary {binary} is not an executable file")
        defaults = self.ardupilot.defaults
        if self.autopilot == "ardupilot" and defaults is not None and not defaults.is_file():
            raise ValueError(f"ardupilot.defaults {defaults} is not a file")
        if self.start_inset_m * 2 >= self.arena_m:
            raise ValueError(f"start_inset_m must be less than half of arena_m ({self.arena_m})")
        if self.mavlink_signing and self.autopilot != "builtin":
            raise ValueError(
                f"mavlink_signing is wired for the built-in vehicle only; set up signing in "
                f"{self.autopilot} yourself and leave mavlink_signing unset"
            )
        return self

    @property
    def signs_mavlink(self) -> bool:
        """Whether the daemon-autopilot links are signed (`mavlink_signing` resolved)."""
        if self.mavlink_signing is None:
            return self.autopilot == "builtin"
        return self.mavlink_signing


def _format_errors(exc: ValidationError, source: str) -> str:
    lines = [f"{source}: {exc.error_count()} problem(s) in the scenario:"]
    for err in exc.errors():
        loc = ".".join(str(p) for p in err["loc"]) or "(top level)"
        msg = err["msg"].removeprefix("Value error, ")
        if err["type"] == "extra_forbidden":
            msg = f"unknown key (typo? every key is listed in {SCENARIO_KEYS_DOC})"
        got = err.get("input")
        shown = (
            "" if err["type"] == "extra_forbidden" or isinstance(got, dict) else f" (got {got!r})"
        )
        lines.append(f"  {loc}: {msg}{shown}")
    return "\n".join(lines)


def parse_scenario(data: Mapping[str, Any], source: str = "<scenario>") -> Scenario:
    """Validate a mapping into a Scenario; ScenarioError names each bad key."""
    try:
        return Scenario.model_validate(dict(data))
    except ValidationError as exc:
        raise ScenarioError(_format_errors(exc, source)) from None


def load_scenario(path: Path, overrides: Mapping[str, Any] | None = None) -> Scenario:
    """Read a scenario TOML, apply `overrides` (dotted keys allowed: "channel.loss_prob")."""
    path = Path(path)
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise ScenarioError(f"{path}: cannot read the scenario: {exc.strerror}") from None
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{path}: not valid TOML: {exc}") from None
    return parse_scenario(merge_overrides(data, overrides or {}), source=str(path))


def merge_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any]) -> dict[str, Any]:
    """`data` with `overrides` applied; dotted keys and nested dicts merge into sections."""
    out: dict[str, Any] = {k: (dict(v) if isinstance(v, Mapping) else v) for k, v in data.items()}
    for key, value in overrides.items():
        head, _, rest = key.partition(".")
        if rest:
            out[head] = merge_overrides(out.get(head, {}), {rest: value})
        elif isinstance(value, Mapping) and isinstance(out.get(key), Mapping):
            out[key] = merge_overrides(out[key], value)
        else:
            out[key] = value
    return out


def scenario_to_toml(scenario: Scenario) -> str:
    """The resolved scenario as TOML (loads back to the same Scenario)."""
    dumped = scenario.model_dump(mode="json", exclude_none=True)
    top = {k: v for k, v in dumped.items() if not isinstance(v, dict)}
    lines = ["# resolved scenario of this run (swarmlink sim --scenario THIS_FILE repeats it)"]
    lines += [f"{k} = {_toml_value(v)}" for k, v in top.items()]
    for key, value in dumped.items():
        if isinstance(value, dict):
            lines.extend(_toml_table(key, value))
    return "\n".join(lines) + "\n"


def _toml_table(name: str, table: Mapping[str, Any]) -> list[str]:
    lines = ["", f"[{name}]"]
    subs = []
    for k, v in table.items():
        if isinstance(v, dict):
            subs.append((k, v))
        else:
            lines.append(f"{k} = {_toml_value(v)}")
    for k, v in subs:
        lines.extend(_toml_table(f"{name}.{k}", v))
    return lines


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        if math.isnan(value):
            return "nan"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if value is None:
        raise ValueError("TOML has no null")
    raise TypeError(f"no TOML form for {type(value).__name__}")


def derive_seeds(seed: int, n_drones: int) -> dict[str, Any]:
    """Independent seeds for every stochastic part, all derived from the scenario's one seed."""
    ss = np.random.SeedSequence(seed)
    air, *vehicles = ss.spawn(1 + n_drones)
    return {
        "scenario": seed,
        "air": int(air.generate_state(1)[0]),
        "vehicles": [int(v.generate_state(1)[0]) for v in vehicles],
    }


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
#: estimates and commands older than this on the metrics grid count as missing
MAX_SAMPLE_AGE_S = 1.0
#: metrics grid step
GRID_DT_S = 0.05
#: what a run writes into DIR (removed when a new run reuses the directory)
PREVIOUS_OUTPUTS = (
    "scenario.toml", "seeds.json", "metrics.json", "report.png", "truth.mcap", "drone*.mcap",
    "configs", "logs", "keys", "ardupilot", "px4",
)  # fmt: skip
#: with stop_on_collision, truth is still recorded this long after the contact was seen
COLLISION_TAIL_S = 0.5
#: how often the live view reads the daemons' growing flight logs
STATUS_POLL_S = 0.5


def run_sim(scenario: Scenario, out_dir: Path, stream: TextIO | None = None) -> SimResult:
    """Run one full-stack simulation; always stops every child and writes what was recorded."""
    return SwarmRun(scenario, Path(out_dir), stream if stream is not None else sys.stdout).run()


class SwarmRun:
    """One run: start in order, watch, stop in reverse order, write the outputs."""

    def __init__(self, scenario: Scenario, out_dir: Path, stream: TextIO):
        from sitl_harness.fullstack.launchers import DroneSlot, start_positions
        from sitl_harness.fullstack.live import LiveView

        self.sc = scenario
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
        self.supervisor: Any = None  #: the Supervisor while the run is on (tests peek at PIDs)
        self.status: Any = None  #: live.DaemonStatus once the daemons run
        self._status_polled_s = -math.inf
        # a bad [daemon] table must fail here, before any process starts
        self.daemon_config(self.slots[0], _PlaceholderLauncher(), "tcp/127.0.0.1:7447", False)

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
        from sitl_harness.fullstack.processes import (
            ChildCrashed,
            ChildNotReady,
            Supervisor,
            sigterm_as_interrupt,
        )
        from sitl_harness.fullstack.truthlog import TruthRecorder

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
        router = recorder = None
        t0: float | None = None
        t_start = time.monotonic()
        cpu_start = time.process_time()
        exits = []
        with sigterm_as_interrupt():
            try:
                router, endpoint = self._open_router()
                recorder = TruthRecorder(self.out_dir / "truth.mcap")
                recorder.attach(router, self.sc.swarm)
                self.files["truth"] = recorder.path
                launcher = self._launcher(endpoint)
                self._start_air(sup, endpoint)
                self._start_autopilots(sup, launcher, recorder)
                self._start_daemons(sup, launcher, endpoint)
                t0 = self._wait_airborne(sup, recorder, launcher.takeoff_timeout_s, t_start)
                result.ended_by = self._fly(sup, recorder, t0)
            except KeyboardInterrupt:
                result.ended_by, result.exit_code = "interrupted", 130
                self.live.message("interrupted: stopping every process, keeping what was recorded")
            except ChildCrashed as exc:
                result.ended_by, result.exit_code, result.error = "crash", 1, str(exc)
                self.live.message(f"a process crashed: {exc}")
            except (ChildNotReady, HarnessError) as exc:
                result.ended_by, result.exit_code, result.error = "error", 1, str(exc)
                self.live.message(f"the run could not go on: {exc}")
            except Exception as exc:  # a bug: still stop everything and keep what was recorded
                log.exception("swarmlink sim failed")
                result.ended_by, result.exit_code, result.error = "error", 1, repr(exc)
                self.live.message(f"the run failed unexpectedly: {exc!r}")
            finally:
                t_end = time.monotonic()
                try:
                    exits = sup.stop()
                except KeyboardInterrupt:
                    exits = sup.exits  # a second Ctrl-C: the children were killed
                    result.ended_by, result.exit_code = "interrupted", 130
                if recorder is not None:
                    recorder.close()
                if router is not None:
                    router.close()
        t_stopped = time.monotonic()
        self.timing_s = {
            "start_to_airborne": None if t0 is None else t0 - t_start,
            "flight": t_end - (t0 if t0 is not None else t_end),
            "shutdown": t_stopped - t_end,
            "harness_cpu_s": time.process_time() - cpu_start,  # this process: router, recorder
        }
        self.live.message(f"stopped every process in {t_stopped - t_end:.1f} s; writing outputs")
        try:
            result.metrics = self._write_outputs(result, t0, t_end, exits)
        except Exception as exc:  # never lose the run's files to a bug in the summary
            log.exception("writing the run's outputs failed")
            result.exit_code = result.exit_code or 1
            result.error = result.error or f"writing the outputs failed: {exc!r}"
            self.live.message(f"writing the outputs failed: {exc!r} (the logs and MCAPs stay)")
        result.files = dict(self.files)
        return result

    def _write_inputs(self) -> None:
        path = self.out_dir / "scenario.toml"
        path.write_text(scenario_to_toml(self.sc), encoding="utf-8")
        seeds = self.out_dir / "seeds.json"
        seeds.write_text(json.dumps(self.seeds, indent=2) + "\n", encoding="utf-8")
        self.files.update(scenario=path, seeds=seeds)
        self._write_keys()

    def _open_router(self) -> tuple[Any, str]:
        """A zenoh router in this process on a free loopback port (no zenohd needed)."""
        import zenoh

        last: Exception | None = None
        for _ in range(5):  # a free port can be taken by someone else before we bind it
            endpoint = f"tcp/127.0.0.1:{free_ports(1)[0]}"
            conf = zenoh.Config()
            conf.insert_json5("mode", '"router"')
            conf.insert_json5("scouting/multicast/enabled", "false")
            conf.insert_json5("listen/endpoints", json.dumps([endpoint]))
            try:
                return zenoh.open(conf), endpoint
            except zenoh.ZError as exc:
                last = exc
        raise SimError(f"cannot open the zenoh router on a loopback port: {last}")

    def _launcher(self, endpoint: str):
        from sitl_harness.fullstack import launchers

        ctx = launchers.LaunchContext(self.sc.swarm, endpoint, self.out_dir)
        if self.sc.autopilot == "ardupilot":
            ap = self.sc.ardupilot
            if ap.defaults is None:
                self.live.message(
                    "warning: no --defaults parameter file for ArduPilot SITL; stock SITL is "
                    "normally started with Tools/autotest/default_params/copter.parm"
                )
            return launchers.ArduPilotLauncher(ctx, ap.binary, ap.defaults, ap.model, ap.speedup)
        if self.sc.autopilot == "px4":
            return launchers.Px4Launcher(ctx, self.sc.px4.binary)
        v = self.sc.vehicle
        extra = ["--rate-hz", f"{v.rate_hz:g}", "--truth-rate-hz", f"{v.truth_rate_hz:g}"]
        if v.noise:
            extra += ["--noise", v.noise]
        return launchers.BuiltinLauncher(
            ctx, free_ports(self.sc.drones), v.flavour, self.seeds["vehicles"], extra,
            signing_key=self.signing_key_path,
        )  # fmt: skip

    def _start_air(self, sup: Any, endpoint: str) -> None:
        from sitl_harness.air import READY_LINE, AirConfig, air_argv
        from sitl_harness.channel import ChannelParams
        from sitl_harness.fullstack.processes import ChildSpec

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

    def _start_autopilots(self, sup: Any, launcher: Any, recorder: Any) -> None:
        for slot in self.slots:
            for spec in launcher.autopilot_children(slot):
                sup.start(spec)
        if not launcher.truth_before_daemons:
            self.live.message(f"started {self.sc.drones} {launcher.name} autopilot(s)")
            return
        self.live.message(
            f"started {self.sc.drones} {launcher.name} autopilot(s); waiting for their truth poses"
        )
        from sitl_harness.fullstack.processes import ChildNotReady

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

    def key_path(self, slot: Any) -> Path:
        """The swarm key file drone `slot` uses (one file shared by the swarm)."""
        return self.out_dir / "keys" / "swarm.key"

    def signing_key_path(self, slot: Any) -> Path | None:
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

    def daemon_config(self, slot: Any, launcher: Any, endpoint: str, with_key: bool = True) -> Any:
        """Drone `slot`'s daemon configuration: exactly what `swarmlink fly` would load.

        Messages are authenticated with a swarm key (as a deployment would) and, with the
        built-in vehicle, the MAVLink link is signed (`with_key=False`: neither); with avoidance
        off, `task.avoidance = false`: each drone still hears and estimates the others, but
        their cones never steer it, so only the wall rule acts.
        """
        from companion.config import drone_config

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
        from companion.errors import ConfigError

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

    def _start_daemons(self, sup: Any, launcher: Any, endpoint: str) -> None:
        from companion.config import write_config
        from sitl_harness.fullstack.processes import ChildSpec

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
                    stage=2,
                    stop_timeout_s=15.0,
                    dump_stacks_on_hang=True,
                )
            )
        from sitl_harness.fullstack.live import DaemonStatus

        self.status = DaemonStatus(
            {s.name: self.out_dir / f"drone{s.node_id}.mcap" for s in self.slots}
        )
        self.live.message(f"started {self.sc.drones} companion daemon(s); taking off")

    def _wait_airborne(self, sup: Any, recorder: Any, timeout_s: float, t_start: float) -> float:
        height = AIRBORNE_SHARE * self.sc.takeoff_height_m

        def airborne() -> bool:
            latest = recorder.latest()
            self._show(latest, time.monotonic() - t_start, "taking off")
            return all(
                n in latest and latest[n].armed and latest[n].height_m >= height for n in self.nodes
            )

        from sitl_harness.fullstack.processes import ChildNotReady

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
        self.live.message(
            f"all {self.sc.drones} drones airborne; flying the room task for "
            f"{self.sc.duration_s:g} s"
        )
        return time.monotonic()

    def _fly(self, sup: Any, recorder: Any, t0: float) -> str:
        from ground.metrics import SquareArena

        arena = SquareArena(self.sc.arena_m)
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

    def _show(self, latest: Mapping[str, Any], t_s: float, phase: str = "flying") -> None:
        from sitl_harness.fullstack.live import drone_views

        status = None
        if self.status is not None:
            now = time.monotonic()
            if now - self._status_polled_s >= STATUS_POLL_S:
                self._status_polled_s = now
                self.status.poll()
            status = self.status.status
        views = drone_views(self.nodes, latest, status)
        self.live.update(t_s, self.sc.duration_s, views, self.collisions_seen, phase)

    # -- outputs ---------------------------------------------------------------------------

    def _write_outputs(
        self, result: SimResult, t0: float | None, t_end: float, exits: list[Any]
    ) -> dict[str, Any]:
        t_out = time.monotonic()
        from ground.metrics import SquareArena, rule_counts, run_metrics
        from sitl_harness.fullstack.report import plot_report  # matplotlib only inside

        facts: dict[str, Any] = {
            "ended_by": result.ended_by,
            "error": result.error,
            "drones": self.sc.drones,
            "nodes": self.nodes,
            "autopilot": self.sc.autopilot,
            "radio": self.sc.radio,
            "avoidance": self.sc.avoidance,
            "mavlink_signing": self.sc.signs_mavlink,
            "arena_m": self.sc.arena_m,
            "diameter_m": self.sc.diameter_m,
            "seed": self.sc.seed,
            "homes_ne_m": [list(s.home_ne_m) for s in self.slots],
            "processes": [
                {
                    "name": e.name,
                    "pid": e.pid,
                    "returncode": e.returncode,
                    "forced": e.forced,
                    "cpu_s": e.cpu_s,
                    "run_s": e.run_s,
                }
                for e in exits
            ],
        }
        metrics: dict[str, Any] = {}
        try:
            data = load_run_arrays(self.out_dir, self.nodes, t0, t_end)
        except SimError as exc:
            data = None
            facts["error"] = facts["error"] or str(exc)
        if data is not None:
            arena = SquareArena(self.sc.arena_m)
            metrics = run_metrics(
                data.t_s, data.pos_ne_m, data.yaw_rad, self.sc.diameter_m, arena,
                data.est_rel_body_m, data.est_valid, data.rules, with_series=True,
            )  # fmt: skip
            # count commands actually sent (the grid resamples them), with the shared function
            metrics["rule_counts"] = rule_counts(data.command_rules)
            for ev in metrics["collisions"]:
                ev["nodes"] = [self.nodes[k] for k in ev["pair"]]
            steps = np.linalg.norm(np.diff(data.pos_ne_m, axis=0), axis=-1)
            flown = steps.sum(axis=0).tolist()
            facts["distance_flown_m"] = dict(zip(self.nodes, flown, strict=True))
            facts["t0_monotonic_s"] = data.t0_monotonic_s
            facts["recorded_s"] = float(data.t_s[-1])
            pairs = metrics["pairs"]
            try:  # the numbers are written even when the picture cannot be drawn
                report = plot_report(
                    self.out_dir / "report.png", data.t_s, data.pos_ne_m, self.nodes, arena,
                    self.sc.diameter_m, pairs, data.rules, metrics["collisions"],
                    title=f"swarmlink sim: {self.sc.drones} {self.sc.autopilot} drones, "
                    f"{self.sc.arena_m:g} m arena, {self.sc.radio}, seed {self.sc.seed}"
                    f"{'' if self.sc.avoidance else ', NO avoidance'} ({result.ended_by})",
                )  # fmt: skip
                self.files["report"] = report
            except ImportError as exc:
                facts["report_error"] = (
                    f"{exc}: install the plots with pip install 'swarmlink[sim]'"
                )
            except Exception as exc:
                log.exception("drawing report.png failed")
                facts["report_error"] = repr(exc)
            for q in pairs:  # the series are in the picture, not in the JSON
                q.pop("range_err_m", None)
                q.pop("bearing_err_rad", None)
                q["rx_node"], q["tx_node"] = self.nodes[q["rx"]], self.nodes[q["tx"]]
        out = {**metrics, **facts}
        out["timing_s"] = {**self.timing_s, "outputs": time.monotonic() - t_out}
        path = self.out_dir / "metrics.json"
        path.write_text(json.dumps(_json_safe(out), indent=2) + "\n", encoding="utf-8")
        self.files["metrics"] = path
        return out


class _PlaceholderLauncher:
    """Stands in for a launcher to validate the daemon configs before anything starts."""

    name, backend, takeoff_timeout_s = "check", "pymavlink", 30.0

    def daemon_connection(self, slot: Any) -> str:
        return "tcp:127.0.0.1:5760"

    def arena_origin(self, slot: Any) -> dict[str, float]:
        return {}


def _json_safe(value: Any) -> Any:
    """NaN/inf to null, numpy to Python, paths to strings: strict JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, Mapping):
        return {str(k): _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, np.generic):
        return _json_safe(value.item())
    if isinstance(value, np.ndarray):
        return _json_safe(value.tolist())
    if isinstance(value, Path):
        return str(value)
    return value


@dataclass(frozen=True)
class RunArrays:
    """A finished run's data on one time grid (t = 0 at `t0_monotonic_s`), for the metrics."""

    t0_monotonic_s: float
    t_s: np.ndarray  #: (T,)
    pos_ne_m: np.ndarray  #: (T, N, 2) truth
    yaw_rad: np.ndarray  #: (T, N) truth
    est_rel_body_m: np.ndarray  #: (T, N, N, 2) what drone i estimated of drone j
    est_valid: np.ndarray  #: (T, N, N)
    rules: np.ndarray  #: (T, N) Rule codes, NO_COMMAND before the first command
    command_rules: np.ndarray  #: (K,) rule code of every command sent inside the grid's window


def load_run_arrays(
    out_dir: Path,
    nodes: list[str],
    t_start_s: float | None = None,
    t_end_s: float | None = None,
    dt_s: float = GRID_DT_S,
) -> RunArrays:
    """Read a run's truth.mcap and droneN.mcap files back onto one grid (recorder clock).

    The grid spans [t_start_s, t_end_s] (default: wherever every node has truth). Raises
    SimError when there is not enough truth to build it.
    """
    from sitl_harness.fullstack.truthlog import read_truth, resample

    truth_path = Path(out_dir) / "truth.mcap"
    tracks = read_truth(truth_path) if truth_path.exists() else {}
    missing = [n for n in nodes if n not in tracks or len(tracks[n].rx_t_s) < 2]
    if missing:
        raise SimError(f"no truth recorded for drone(s) {', '.join(missing)}")
    try:
        grid = resample(tracks, dt_s, nodes, t_start_s, t_end_s)
    except ValueError as exc:
        raise SimError(f"the truth tracks cannot be put on one grid: {exc}") from None
    if grid.t_s.size < 2:
        raise SimError("the run recorded less than two truth samples in its time window")
    est, valid, rules, commands = daemon_arrays(Path(out_dir), nodes, grid.t_s)
    return RunArrays(
        float(grid.t_s[0]), grid.t_s - grid.t_s[0], grid.pos_ne_m, grid.yaw_rad, est, valid, rules,
        commands,
    )  # fmt: skip


def daemon_arrays(
    out_dir: Path, nodes: list[str], grid_t_s: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Each daemon's estimates and rules from its flight log `droneN.mcap`, held onto the grid.

    Returns est_rel_body_m (T, N, N, 2), est_valid (T, N, N) (an estimate counts for
    MAX_SAMPLE_AGE_S after it was logged), rules (T, N) (NO_COMMAND before a drone's first
    command) and the rule codes of every command sent within the grid's time span (K,).
    Flight-log times are the daemons' monotonic clocks, the recorder's clock too.
    """
    from companion.core.types import Rule
    from companion.flightlog import read_flightlog
    from sitl_harness.fullstack.report import NO_COMMAND

    n, t = len(nodes), np.asarray(grid_t_s, dtype=float)
    est = np.zeros((t.size, n, n, 2))
    valid = np.zeros((t.size, n, n), dtype=bool)
    rules = np.full((t.size, n), NO_COMMAND, dtype=int)
    index = {int(node): k for k, node in enumerate(nodes)}
    sent: list[int] = []
    for i, node in enumerate(nodes):
        path = out_dir / f"drone{node}.mcap"
        if not path.exists():
            continue
        per_j: dict[int, list[tuple[float, float, float]]] = {}
        commands: list[tuple[float, int]] = []
        for rec in read_flightlog(path, {"/estimate", "/command"}):
            d = rec.data
            if rec.topic == "/estimate":
                j = index.get(int(d.get("sender_id", -1)))
                x, y = d.get("x_m"), d.get("y_m")
                if j is not None and j != i and x is not None and y is not None:
                    per_j.setdefault(j, []).append((float(d["t_s"]), float(x), float(y)))
            elif rec.topic == "/command":
                name = str(d.get("rule", "NONE")).upper()
                code = Rule[name].value if name in Rule.__members__ else Rule.NONE.value
                commands.append((float(d["t_s"]), code))
        for j, rows in per_j.items():
            arr = np.array(sorted(rows))
            k = np.searchsorted(arr[:, 0], t, side="right") - 1
            ok = (k >= 0) & (t - arr[np.maximum(k, 0), 0] <= MAX_SAMPLE_AGE_S)
            est[:, i, j] = arr[np.maximum(k, 0), 1:3]
            valid[:, i, j] = ok
        if commands:
            arr = np.array(sorted(commands))
            k = np.searchsorted(arr[:, 0], t, side="right") - 1
            rules[:, i] = np.where(k >= 0, arr[np.maximum(k, 0), 1], NO_COMMAND).astype(int)
            inside = (arr[:, 0] >= t[0]) & (arr[:, 0] <= t[-1])
            sent.extend(arr[inside, 1].astype(int).tolist())
    return est, valid, rules, np.asarray(sent, dtype=int)
