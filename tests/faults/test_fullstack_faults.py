"""Faults injected into one running full stack, one after the other, and what each one did.

Real processes: the air node (hosting the zenoh router), two built-in vehicles (ArduPilot
flavour, MAVLink over TCP like SITL) and two daemons running the `swarmlink fly` code path (drone
1's radio is the zenoh radio with injectable faults, tests/faults/faulty_radio.py). The module
fixture flies them and injects, in order:

1. drone 1's radio raises and stays unplugged for a while;   2. drone 1's radio hangs;
3. the air node (the zenoh router) is SIGKILLed and restarted on the same endpoint;
4. vehicle 1 is SIGKILLed and restarted on the same endpoint (a pilot takes off with it);
5. daemon 2 is SIGKILLed (drone 2 goes silent; its vehicle is left on its own timeout);
6. daemon 1 gets SIGTERM.

The tests then check each outcome in the daemons' flight logs (ordered events, the daemon's own
measurements against its configured limits) and in vehicle 2's truth poses. The fixture only
waits for conditions (log lines), with generous limits; nothing asserts on the test's clock. The
moments of injection are taken on CLOCK_MONOTONIC, the clock the daemons log with.
"""

from __future__ import annotations

import asyncio
import json
import math
import os
import signal
import socket
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest
import zenoh
from mcap.records import Metadata
from mcap.stream_reader import StreamReader

from companion.config import drone_config, write_config
from companion.flightlog import LogRecord, read_flightlog
from radio_drivers.zenoh import session_config
from sitl_harness.truth import TruthPose, truth_key
from tests.companion.test_daemon import Procs
from tests.conftest import free_port, wait_until
from tests.faults import faulty_radio

SWARM = "faults"
HOMES = {1: "1,1", 2: "3,3"}
NEIGHBOUR_TIMEOUT_S = 0.8
FLUSH_S = 0.5
WAIT_S = 40.0  #: generous limit for any one condition on a loaded machine
#: margin on the daemon's own measured delays vs its configured limits (a loaded machine)
MARGIN_S = 0.3


@dataclass
class Run:
    """What the fixture did and when (CLOCK_MONOTONIC), and where the logs are."""

    logs: dict[int, Path]
    marks: dict[str, float] = field(default_factory=dict)
    truth2: list[TruthPose] = field(default_factory=list)
    d1_exit: int | None = None
    d1_pid: int = 0

    def records(self, node: int, topics: set[str] | None = None) -> list[LogRecord]:
        return list(read_flightlog(self.logs[node], topics))

    def events(self, node: int, since: str = "", until: str = "") -> list[dict]:
        lo = self.marks[since] if since else -math.inf
        hi = self.marks[until] if until else math.inf
        return [r.data for r in self.records(node, {"/event"}) if lo <= r.data["t_s"] < hi]


class Lines:
    """Waits on a child's output lines (collected by tests.companion.test_daemon.Output)."""

    def __init__(self, procs: Procs, proc) -> None:
        self.procs, self.proc = procs, proc

    @property
    def lines(self) -> list[str]:
        return self.procs.output[self.proc.pid].lines

    def mark(self) -> int:
        return len(self.lines)

    def wait(self, text: str, since: int = 0, timeout_s: float = WAIT_S) -> int:
        """Index of the first line from `since` on containing `text`; fails with the output."""
        deadline = time.monotonic() + timeout_s
        while True:
            lines = self.lines
            for i in range(since, len(lines)):
                if text in lines[i]:
                    return i
            if time.monotonic() > deadline or (lines and lines[-1] == ""):
                tail = "".join(lines[-30:])
                raise AssertionError(
                    f"pid {self.proc.pid}: no {text!r} after line {since}:\n{tail}"
                )
            time.sleep(0.05)

    def tracking(self, other: int) -> bool:
        """True when this daemon's latest word on neighbour `other` is that it was heard."""
        for line in reversed(self.lines):
            if f"neighbour_new: neighbour {other} " in line:
                return True
            if f"neighbour_lost: neighbour {other} " in line:
                return False
        return False


def _daemon_config(tmp: Path, node: int, port: int, endpoint: str, radio: str) -> Path:
    cfg = drone_config(
        node,
        swarm=SWARM,
        autopilot={"connection": f"tcp:127.0.0.1:{port}", "connect_timeout_s": 30.0},
        radio={"spec": f"{radio}:{{swarm}}/{{node}}?connect={endpoint}"},
        flight={"arm_and_takeoff": True, "takeoff_height_m": 1.0},
        ekf={"neighbour_timeout_s": NEIGHBOUR_TIMEOUT_S},
        log={"path": str(tmp / "d{node}.mcap"), "flush_interval_s": FLUSH_S},
    )
    return write_config(cfg, tmp / f"d{node}.toml")


async def _pilot_takes_off(port: int) -> None:
    """A second MAVLink client on the restarted vehicle: GUIDED, arm, take off (as a pilot)."""
    from companion.autopilot import open_autopilot

    async with open_autopilot(f"tcp:127.0.0.1:{port}") as pilot:
        await pilot.wait_ready(WAIT_S)
        await pilot.set_guided()
        await pilot.arm()
        await pilot.takeoff(1.0, WAIT_S)


@pytest.fixture(scope="module")
def faulted(tmp_path_factory) -> Run:
    tmp = tmp_path_factory.mktemp("faults")
    procs = Procs()
    observer = None
    faulty_radio.register()  # so that drone 1's config validates here too
    try:
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        air_argv = ["-m", "swarmlink", "air", "--swarm", SWARM, "--listen", endpoint, "--seed", "9"]
        air = procs.start(air_argv, ready="air node listening")
        ports = {n: free_port(socket.SOCK_STREAM) for n in HOMES}
        vehicle_argv = {
            n: ["-m", "swarmlink", "vehicle", "--flavour", "ardupilot", "--mavlink",
                f"tcpin:127.0.0.1:{ports[n]}", "--id", str(n), "--home", home,
                "--swarm", SWARM, "--zenoh", endpoint]
            for n, home in HOMES.items()
        }  # fmt: skip
        vehicles = {n: procs.start(argv, ready=None) for n, argv in vehicle_argv.items()}
        for v in vehicles.values():
            procs.output[v.pid].wait_for("listening", WAIT_S)
        run = Run({n: tmp / f"d{n}.mcap" for n in HOMES})
        # vehicle 2's truth, as the air node hears it (the vehicle's own clock and velocity)
        observer = zenoh.open(session_config("client", connect=[endpoint]))
        observer.declare_subscriber(
            truth_key(SWARM, "2"),
            lambda s: run.truth2.append(TruthPose.decode(s.payload.to_bytes())),
        )
        cfg1 = _daemon_config(tmp, 1, ports[1], endpoint, "faulty-zenoh")
        cfg2 = _daemon_config(tmp, 2, ports[2], endpoint, "zenoh")
        d1 = procs.start(["-m", "tests.faults.faulty_radio", "--config", str(cfg1)], ready=None)
        d2 = procs.start(["-m", "swarmlink", "fly", "--config", str(cfg2)], ready=None)
        run.d1_pid = d1.pid
        out1, out2 = Lines(procs, d1), Lines(procs, d2)

        def both_tracking() -> None:  # before each fault: the two drones hear each other
            wait_until(
                lambda: out1.tracking(2) and out2.tracking(1),
                what="the drones to hear each other",
                timeout_s=WAIT_S,
            )

        both_tracking()

        # 1. the radio raises; reopening fails for a while (back-off), neighbour 2 ages out
        m = out1.mark()
        run.marks["raise"] = time.monotonic()
        os.kill(d1.pid, signal.SIGUSR1)
        lost = out1.wait("neighbour_lost: neighbour 2", m)
        up = out1.wait("radio_up:", m)
        out1.wait("neighbour_new: neighbour 2 heard", max(lost, up))

        both_tracking()
        # 2. the radio hangs: its send never returns, nothing is received
        m = out1.mark()
        run.marks["hang"] = time.monotonic()
        os.kill(d1.pid, signal.SIGUSR2)
        lost = out1.wait("neighbour_lost: neighbour 2", m)
        up = out1.wait("radio_up:", out1.wait("send hung", m))
        out1.wait("neighbour_new: neighbour 2 heard", max(lost, up))

        both_tracking()
        # 3. the air node (and the zenoh router in it) killed, then back on the same endpoint
        m1, m2 = out1.mark(), out2.mark()
        run.marks["air_kill"] = time.monotonic()
        procs.kill(air)
        m1 = out1.wait("neighbour_lost: neighbour 2", m1)
        m2 = out2.wait("neighbour_lost: neighbour 1", m2)
        run.marks["air_restart"] = time.monotonic()
        procs.start(air_argv, ready="air node listening")
        out1.wait("neighbour_new: neighbour 2 heard", m1)
        out2.wait("neighbour_new: neighbour 1 heard", m2)

        both_tracking()
        # 4. vehicle 1 killed and restarted on the same endpoint; a pilot takes off with it
        m = out1.mark()
        run.marks["vehicle_kill"] = time.monotonic()
        procs.kill(vehicles[1])
        # both follow the kill; their order is a race between the state and control loops
        m = max(out1.wait("link_lost:", m), out1.wait("commanding_stopped:", m))
        run.marks["vehicle_restart"] = time.monotonic()
        procs.start(vehicle_argv[1], ready="listening")
        m = out1.wait("link_restored:", m)
        asyncio.run(_pilot_takes_off(ports[1]))
        out1.wait("commanding_resumed:", m)

        # 5. daemon 2 SIGKILLed while its drone cruises: drone 2 falls silent
        both_tracking()

        def cruising() -> bool:
            last = run.truth2[-1]
            return abs(math.hypot(last.vn_mps, last.ve_mps) - 0.5) < 0.05

        wait_until(cruising, what="drone 2 to cruise at the nominal 0.5 m/s", timeout_s=WAIT_S)
        m = out1.mark()
        run.marks["daemon_kill"] = time.monotonic()
        procs.kill(d2)
        out1.wait("neighbour_lost: neighbour 2", m)
        t_kill = run.marks["daemon_kill"]
        wait_until(
            lambda: any(p.t_s > t_kill + 2.0 and math.hypot(p.vn_mps, p.ve_mps) < 0.05
                        for p in run.truth2[-40:]),
            what="vehicle 2 to stop on its own",
            timeout_s=20.0,
        )  # fmt: skip

        # 6. the daemon that went through all of it stops cleanly on SIGTERM
        assert d1.poll() is None, "daemon 1 exited during the faults"
        d1.send_signal(signal.SIGTERM)
        run.d1_exit = d1.wait(timeout=30)
        yield run
    finally:
        faulty_radio.unregister()
        if observer is not None:
            observer.close()
        procs.close()


# -- helpers over the logs -------------------------------------------------------------------


def _kinds(events: list[dict]) -> list[str]:
    return [e["kind"] for e in events]


def _index(events: list[dict], kind: str, start: int = 0, **detail) -> int:
    for i in range(start, len(events)):
        e = events[i]
        if e["kind"] == kind and all(e["detail"].get(k) == v for k, v in detail.items()):
            return i
    raise AssertionError(f"no {kind} {detail} from event {start} on: {_kinds(events)[start:]}")


def _config(path: Path) -> dict:
    """The configuration the daemon logged in its MCAP metadata (its own view of its limits)."""
    with open(path, "rb") as f:  # a stream read: a killed daemon's log has no summary
        for rec in StreamReader(f).records:
            if isinstance(rec, Metadata) and rec.name == "swarmlink":
                return json.loads(rec.metadata["config"])
    raise AssertionError(f"{path} has no swarmlink metadata")


def _estimates_of(run: Run, node: int, sender: int, lo: float, hi: float) -> list[dict]:
    return [
        r.data
        for r in run.records(node, {"/estimate"})
        if r.data["sender_id"] == sender and lo <= r.data["t_s"] <= hi
    ]


def _lost_then_found(run: Run, node: int, sender: int, since: str, until: str) -> tuple[dict, dict]:
    """The neighbour_lost and the next neighbour_new of `sender`, and no cone in between."""
    events = run.events(node, since, until)
    lost = _index(events, "neighbour_lost", sender_id=sender)
    found = _index(events, "neighbour_new", lost, sender_id=sender)
    t_lost = events[lost]["t_s"]
    # an estimate after the free comes from the new filter only (fed after the free)
    stale = [
        e
        for e in _estimates_of(run, node, sender, t_lost, events[found]["t_s"])
        if e["last_rx_s"] <= t_lost
    ]
    assert not stale, f"drone {node} still had a filter/cone for {sender} after freeing it"
    return events[lost], events[found]


# -- the outcomes ----------------------------------------------------------------------------


def test_radio_raising_is_restarted_with_backoff_while_neighbours_age_out(faulted: Run):
    events = faulted.events(1, "raise", "hang")
    kinds = _kinds(events)
    first_error = kinds.index("radio_error")
    up = kinds.index("radio_up")
    retries = [e for e in events[first_error:up] if "reopen failed" in e["message"]]
    assert retries, kinds  # it was unplugged: the first reopen attempts failed, then it worked
    assert "restart" in events[up]["message"]
    lost, found = _lost_then_found(faulted, 1, 2, "raise", "hang")
    assert events[first_error]["t_s"] < lost["t_s"] < events[up]["t_s"] < found["t_s"]
    # the drone flew on meanwhile: commands went out while the radio was down
    cmds = [
        r.data["t_s"]
        for r in faulted.records(1, {"/command"})
        if events[first_error]["t_s"] < r.data["t_s"] < events[up]["t_s"]
    ]
    assert len(cmds) >= 5, cmds


def test_a_hung_radio_is_detected_and_restarted(faulted: Run):
    events = faulted.events(1, "hang", "air_kill")
    hung = next(i for i, e in enumerate(events) if "send hung" in e["message"])
    up = _index(events, "radio_up", hung)
    assert "restart" in events[up]["message"]
    lost, found = _lost_then_found(faulted, 1, 2, "hang", "air_kill")
    assert lost["t_s"] < found["t_s"] and events[up]["t_s"] < found["t_s"]


def test_air_node_restart_drones_lose_then_find_each_other(faulted: Run):
    for node, other in ((1, 2), (2, 1)):
        lost, found = _lost_then_found(faulted, node, other, "air_kill", "vehicle_kill")
        assert faulted.marks["air_kill"] < lost["t_s"]
        assert faulted.marks["air_restart"] < found["t_s"]
        receptions = [
            r.data
            for r in faulted.records(node, {"/reception"})
            if r.data["sender_id"] == other and found["t_s"] <= r.data["t_s"]
        ]
        assert len(receptions) > 3  # heard again, steadily


def test_autopilot_restart_is_noticed_and_survived_without_a_daemon_restart(faulted: Run):
    log = faulted.logs[1]
    limits = _config(log)
    events = faulted.events(1, "vehicle_kill", "daemon_kill")
    lost = _index(events, "link_lost")
    stopped = _index(events, "commanding_stopped", lost)
    restored = _index(events, "link_restored", stopped)
    resumed = _index(events, "commanding_resumed", restored)
    assert lost < stopped < restored < resumed
    delay = events[lost]["detail"]["detection_delay_s"]
    assert 0.0 < delay <= limits["autopilot"]["link_timeout_s"] + MARGIN_S, delay
    t_lost, t_back = events[lost]["t_s"], events[restored]["t_s"]
    cmds = [r.data for r in faulted.records(1, {"/command"})]
    assert not [c for c in cmds if t_lost <= c["t_s"] <= t_back]  # nothing into the void
    assert [c for c in cmds if c["t_s"] > events[resumed]["t_s"]]
    assert all(c["state_age_s"] <= limits["safety"]["stale_state_s"] for c in cmds)
    # the same daemon process all along: one start, one clean stop
    all_kinds = _kinds(faulted.events(1))
    assert all_kinds.count("started") == 1


def test_silent_neighbour_is_freed_after_the_timeout_and_its_cone_disappears(faulted: Run):
    events = faulted.events(1, "daemon_kill")
    lost = events[_index(events, "neighbour_lost", sender_id=2)]
    heard = [
        r.data["rx_time_s"]
        for r in faulted.records(1, {"/reception"})
        if r.data["sender_id"] == 2 and r.data["t_s"] < lost["t_s"]
    ]
    silence = lost["t_s"] - max(heard)
    timeout = _config(faulted.logs[1])["ekf"]["neighbour_timeout_s"]
    assert silence >= timeout, silence  # never forgotten early
    # ... and forgotten in the first control step past the timeout. Counted in steps, by the
    # daemon's own clock, not as a wall-clock bound on `silence`: a loaded machine can stall
    # the daemon between steps, which delays the step, not the order of things. Steps that
    # began past the timeout and sent their setpoint before the event: only the one that
    # forgot it (a step sends first and logs its events after).
    steps = [r.data for r in faulted.records(1, {"/command"})]
    late = [
        c for c in steps if c["t_s"] - c["step_s"] > max(heard) + timeout and c["t_s"] < lost["t_s"]
    ]
    assert len(late) <= 1, f"{len(late)} steps past the timeout before neighbour 2 was forgotten"
    assert not _estimates_of(faulted, 1, 2, lost["t_s"], math.inf)
    assert "neighbour_new" not in _kinds(events)


def test_sigkilled_daemon_log_is_readable_and_its_vehicle_stops_on_its_own(faulted: Run):
    t_kill = faulted.marks["daemon_kill"]
    records = faulted.records(2)
    assert records, "the killed daemon's flight log does not read back"
    last_t = max(r.data["t_s"] for r in records)
    flush_s = _config(faulted.logs[2])["log"]["flush_interval_s"]
    assert t_kill - 1.0 <= last_t <= t_kill, (t_kill - last_t, flush_s)
    assert "stopping" not in _kinds(faulted.events(2))  # it really was killed
    # ArduPilot GUIDED keeps the last velocity 3 s, then stops (vehicle time). The last
    # setpoint went out between the last one logged and the kill.
    t_cmd = max(r.data["t_s"] for r in records if r.topic == "/command")
    after = [p for p in faulted.truth2 if p.t_s > t_kill]
    speed = [(p.t_s, math.hypot(p.vn_mps, p.ve_mps)) for p in after]
    moving = [t for t, v in speed if v > 0.3]
    stopped = [t for t, v in speed if v < 0.05]
    assert moving and stopped, speed[:: max(1, len(speed) // 20)]
    assert max(moving) > t_cmd + 2.3, (max(moving) - t_cmd, t_kill - t_cmd)
    assert t_cmd + 2.5 < min(stopped) < t_kill + 5.0, (min(stopped) - t_cmd, t_kill - t_cmd)


def test_the_daemon_never_exited_and_stops_cleanly(faulted: Run):
    assert faulted.d1_exit == 0
    events = faulted.events(1)
    assert _kinds(events)[-2:] == ["stopping", "shutdown_action"]
    stats = events[-2]["detail"]["stats"]
    assert stats["radio_restarts"] >= 2 and stats["links_lost"] == 1, stats
