"""`swarmlink ground` against real MAVLink over UDP: a process plays three vehicles with their
companions (tests/support/fake_swarm.py); the ground discovers them, shows them, records them,
steers them, and survives bad input."""

from __future__ import annotations

import contextlib
import io
import json
import math
import socket
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from companion.flightlog import read_flightlog
from ground.app import Ground
from ground.endpoints import parse_endpoint
from ground.errors import EndpointError
from ground.record import GroundRecorder
from ground.report import load_flight, write_report
from ground.table import render
from sitl_harness.fullstack.processes import supervised_popen
from tests.conftest import free_port, wait_until
from tests.support.fake_swarm import BEARING_BIAS_DEG, RANGE_BIAS_M

ROOT = Path(__file__).resolve().parents[2]
UDP = socket.SOCK_DGRAM


@contextlib.contextmanager
def fake_swarm(port: int, *extra: str) -> Iterator[subprocess.Popen[str]]:
    proc = supervised_popen(
        [sys.executable, "-m", "tests.support.fake_swarm", "--port", str(port), *extra],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        yield proc
    finally:
        proc.kill()
        proc.wait(timeout=10)
        proc.stdout.close()


def ground_cli(*args: str, timeout_s: float = 60.0) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "swarmlink", "ground", *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout_s,
    )


@pytest.mark.parametrize(
    ("spec", "url", "kind"),
    [
        ("udpin:0.0.0.0:14550", "udpin:0.0.0.0:14550", "udpin"),
        ("udpin://:14550", "udpin:0.0.0.0:14550", "udpin"),
        ("udp://:14540", "udpin:0.0.0.0:14540", "udpin"),
        ("udpout://10.0.0.5:14550", "udpout:10.0.0.5:14550", "udpout"),
        ("tcp:127.0.0.1:5760", "tcp:127.0.0.1:5760", "tcp"),
        ("tcpout://127.0.0.1:5770", "tcp:127.0.0.1:5770", "tcp"),
        ("tcpin://0.0.0.0:5760", "tcpin:0.0.0.0:5760", "tcpin"),
        ("/dev/ttyUSB0,921600", "/dev/ttyUSB0", "serial"),
        ("serial:///dev/ttyACM0:57600", "/dev/ttyACM0", "serial"),
    ],
)
def test_endpoint_spellings(spec, url, kind):
    ep = parse_endpoint(spec)
    assert (ep.url, ep.kind) == (url, kind)


@pytest.mark.parametrize("spec", ["nope:1:2", "udpin:host", "tcp:h:99999", "serial:///x:fast", "x"])
def test_bad_endpoints_are_refused_with_the_reason(spec):
    with pytest.raises(EndpointError, match=repr(spec)):
        parse_endpoint(spec)


def test_discovers_shows_records_and_survives_garbage_and_a_vehicle_that_disappears(
    tmp_path, request
):
    port = free_port(UDP)
    record = tmp_path / "ground.mcap"
    out = io.StringIO()
    with fake_swarm(port, "--silent-after-s", "3:3", "--estimate-hz", "10"):
        recorder = GroundRecorder(record)
        request.addfinalizer(recorder.close)  # closed even when an assertion fails (idempotent)
        endpoint = parse_endpoint(f"udpin:127.0.0.1:{port}")
        with Ground([endpoint], recorder=recorder, out=out, lost_after_s=2.0) as g:

            def tracked() -> bool:
                g.step(0.05)
                v = g.view.vehicles
                return all(
                    s in v and v[s].companion is not None and {1, 2, 3} - {s} <= set(
                        e for e, est in v[s].companion.estimates.items() if est.complete
                    )
                    # the vehicle's own heartbeat and battery, which arrive on their own schedule
                    and v[s].mode != "-" and v[s].battery_pct is not None
                    for s in (1, 2, 3)
                )  # fmt: skip

            wait_until(tracked, 20.0, "three vehicles, their companions and their estimates")
            v1 = g.view.vehicles[1]
            assert (v1.mode, v1.armed, v1.battery_pct, v1.companion.state) == (
                "GUIDED", True, 87.0, "active"
            )  # fmt: skip
            est = v1.companion.estimates[2]
            true_range, true_bearing = g.view.true_relative(1, 2)
            # the fake adds a known bias to the truth: the ground's truth recovers it (the
            # estimate is up to 0.1 s older than the positions: a loose bound)
            assert est.range_m - true_range == pytest.approx(RANGE_BIAS_M, abs=0.15)
            table = render(g.view, g.clock())
            assert "GUIDED" in table and "neighbour 2" in table and "true" in table
            garbage = socket.socket(socket.AF_INET, UDP)
            for _ in range(50):
                garbage.sendto(b"\xfe\x09 not mavlink at all \x00\xff" * 8, ("127.0.0.1", port))
            garbage.close()
            lost = lambda: g.step(0.05) >= 0 and g.view.vehicles[3].lost  # noqa: E731
            wait_until(lost, 20.0, "system 3 to be reported lost")
            heard_after = g.view.messages
            wait_until(lambda: g.step(0.05) >= 0 and g.view.messages > heard_after + 100, 10.0)
            assert not g.view.vehicles[1].lost
            assert g.links[0].bad_bytes > 0
        recorder.close()
    taken = g.view.messages
    text = out.getvalue()
    assert "system 3 silent: lost" in text and "companion of 3 silent" in text
    topics: dict[str, int] = {}
    for rec in read_flightlog(record):
        topics[rec.topic] = topics.get(rec.topic, 0) + 1
    assert topics["/mavlink/HEARTBEAT"] > 20 and topics["/mavlink/NAMED_VALUE_FLOAT"] > 20
    assert topics["/ground/event"] >= 8  # 3 vehicles + 3 companions found, 3 lost, ...
    # nothing lost from the record: every message the view took is in it
    assert sum(n for t, n in topics.items() if t.startswith("/mavlink/")) >= taken

    # the fake's schedule: 10 estimates a second of each neighbour, none skipped
    flight = load_flight(record)
    for pair, rows in flight.estimates.items():
        span_s = rows[-1][0] - rows[0][0]
        if pair[0] != 3 and pair[1] != 3:  # (3 fell silent after 3 s)
            assert len(rows) == pytest.approx(10.0 * span_s + 1, abs=3), (pair, len(rows), span_s)
    # on a grid finer than the estimates, each is sampled over all of the time it is held
    report = write_report(record, tmp_path / "report", rate_hz=50.0, with_plots=True)
    sim_keys = {"flight_time_s", "collided", "collisions", "coverage", "left_arena", "density",
                "pairs", "range_rmse_m", "bearing_rmse_rad", "convergence_time_s"}  # fmt: skip
    saved = json.loads((tmp_path / "report" / "report.json").read_text())
    assert sim_keys <= set(saved) and saved["nodes"] == [1, 2, 3]
    assert (tmp_path / "report" / "tracks.png").stat().st_size > 1000
    # each estimate is the truth at the middle of the 0.1 s it is held for, plus the bias: the
    # error is the bias, give or take what the pair moves in 0.05 s and the network's delay
    assert report["range_rmse_m"] == pytest.approx(RANGE_BIAS_M, abs=0.03)
    for q in report["pairs"]:
        assert q["bearing_rmse_rad"] == pytest.approx(math.radians(BEARING_BIAS_DEG), abs=0.03)


def test_pause_resume_and_parameters_on_one_or_all_companions():
    port = free_port(UDP)
    with fake_swarm(port), Ground([parse_endpoint(f"udpin:127.0.0.1:{port}")]) as g:
        assert g.wait_for_companions([1, 2, 3], 20.0) == [1, 2, 3]
        answers = g.command("pause", [2])
        assert answers[2].ok and answers[2].text == "pause: accepted"
        wait_until(lambda: g.step(0.05) >= 0 and g.view.vehicles[2].companion.state == "standby")
        assert g.view.vehicles[1].companion.state == "active"
        assert g.command("resume", [2])[2].ok
        assert not g.command("land", [1])[1].ok  # the fake says UNSUPPORTED
        answers = g.set_param("SWL_SPEED", 0.8, [1, 2, 3])
        assert all(a.ok and a.value == pytest.approx(0.8) for a in answers.values())
        refused = g.set_param("SWL_SPEED", 5.0, [1])[1]
        assert not refused.ok and refused.value == pytest.approx(0.8)  # the current value
        assert "refused" in refused.text


def test_the_command_line_sets_a_parameter_on_all_companions():
    port = free_port(UDP)
    with fake_swarm(port):
        done = ground_cli(f"udpin://127.0.0.1:{port}", "--set", "SWL_AVOID=0", "--discover-s", "20")
    assert done.returncode == 0, done.stderr
    assert sorted(line for line in done.stdout.splitlines() if "SWL_AVOID" in line) == [
        f"system {s}: SWL_AVOID = 0" for s in (1, 2, 3)
    ]


def test_bad_input_on_the_command_line():
    bad = ground_cli("nope:1")
    assert bad.returncode == 2 and "unknown scheme 'nope'" in bad.stderr
    assert "Traceback" not in bad.stderr
    with socket.socket(socket.AF_INET, UDP) as taken:
        taken.bind(("127.0.0.1", 0))
        busy = ground_cli(f"udpin:127.0.0.1:{taken.getsockname()[1]}", "--duration-s", "1")
    assert busy.returncode == 2 and "cannot listen on 127.0.0.1" in busy.stderr
    # a TCP server that is not there (yet): said once, retried, no crash
    closed = ground_cli(f"tcp:127.0.0.1:{free_port()}", "--duration-s", "2", "--plain")
    assert closed.returncode == 0, closed.stderr
    assert closed.stdout.count("down (cannot open") == 1 and "no vehicle heard yet" in closed.stdout
    missing = ground_cli("report", "/nonexistent/ground.mcap", "--out", "/tmp/x")
    assert missing.returncode == 1 and "no recording at" in missing.stderr


class _TcpVehicle:
    """A TCP server (as SITL is) whose one client gets heartbeats of system 7, in a thread."""

    def __init__(self, port: int) -> None:
        import threading

        from pymavlink.dialects.v20 import common as mavlink2

        self.server = socket.create_server(("127.0.0.1", port))
        self.server.settimeout(0.2)
        self.stop = threading.Event()
        self._mav = mavlink2.MAVLink(None, srcSystem=7, srcComponent=1)
        self.thread = threading.Thread(target=self._serve, daemon=True)
        self.thread.start()

    def _serve(self) -> None:
        while not self.stop.is_set():
            try:
                client, _ = self.server.accept()
            except TimeoutError:
                continue
            with client:
                while not self.stop.is_set():
                    hb = self._mav.heartbeat_encode(2, 3, 0, 0, 3)
                    try:
                        client.sendall(hb.pack(self._mav))
                    except OSError:
                        break
                    self.stop.wait(0.1)

    def close(self) -> None:
        self.stop.set()
        self.thread.join(5)
        self.server.close()


def test_a_tcp_endpoint_that_comes_up_late_goes_away_and_comes_back():
    port = free_port()
    out = io.StringIO()
    with Ground([parse_endpoint(f"tcp:127.0.0.1:{port}")], out=out, lost_after_s=1.0) as g:
        wait_until(lambda: g.step(0.05) >= 0 and "down (cannot open" in out.getvalue(), 10.0)
        vehicle = _TcpVehicle(port)  # the server comes up: the ground connects by itself
        try:
            wait_until(lambda: g.step(0.05) >= 0 and 7 in g.view.vehicles, 20.0, "system 7")
        finally:
            vehicle.close()  # ... and goes away
        wait_until(lambda: g.step(0.05) >= 0 and g.view.vehicles[7].lost, 20.0, "7 lost")
        vehicle = _TcpVehicle(port)  # ... and comes back
        try:
            wait_until(lambda: g.step(0.05) >= 0 and not g.view.vehicles[7].lost, 20.0, "7 back")
        finally:
            vehicle.close()
    text = out.getvalue()
    assert text.count("system 7 heard") == 1 and "system 7 back" in text
    assert g.links[0].opened >= 2


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_the_live_table_is_redrawn_in_place_on_a_terminal_and_printed_plain_elsewhere():
    """On a TTY the table is redrawn over itself (rich's Live); elsewhere each table is printed
    after the last one, without escape sequences."""
    ticks = iter(range(10_000))
    for out in (_Tty(), io.StringIO()):
        g = Ground([], out=out, clock=lambda: 0.1 * next(ticks))
        g.run(duration_s=2.0, refresh_s=0.5)
        drawn = out.getvalue()
        assert drawn.count("(no vehicle heard yet)") >= 2
        if isinstance(out, _Tty):
            assert "\x1b[1A" in drawn and drawn.endswith("\x1b[?25h")  # over itself; cursor back
        else:
            assert "\x1b" not in drawn
