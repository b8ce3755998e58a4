"""Full-stack `swarmlink sim` runs: real processes, real MAVLink, real zenoh, the real daemons.

One 3-drone run (60 s of flight, its ground view also served to Foxglove) is shared by the first
tests, including the ground path (ground.mcap, `swarmlink ground report`); then a no-avoidance
collision,
a crash of a vehicle mid-run, and Ctrl-C of the `swarmlink sim` process. Nothing here times the
machine: waits poll for conditions with generous limits.
"""

from __future__ import annotations

import io
import json
import math
import os
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from companion.flightlog import read_flightlog
from ground.metrics import estimate_errors
from sitl_harness.fullstack.outputs import load_run_arrays
from sitl_harness.fullstack.processes import pid_alive, supervised_popen
from sitl_harness.fullstack.run import SwarmRun, run_sim
from sitl_harness.fullstack.scenario import Scenario, load_scenario
from sitl_harness.fullstack.truthlog import read_truth


def _alive_with(text: str) -> list[int]:
    """PIDs of live processes whose command line mentions `text` (our run's directory/port)."""
    found = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit() or int(entry) == os.getpid():
            continue
        try:
            cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().replace(b"\0", b" ")
        except OSError:
            continue
        if text.encode() in cmdline and pid_alive(int(entry)):
            found.append(int(entry))
    return found


def _no_child_left(metrics: dict, out_dir: Path) -> None:
    pids = [p["pid"] for p in metrics["processes"]]
    assert pids and not [p for p in pids if pid_alive(p)]
    assert _alive_with(str(out_dir)) == []


FLIGHT_S = 60.0  #: flight time of the shared 3-drone run (see three_drones for why)

#: The shared run flies FLIGHT_S of real time (plus start-up, stop and plotting) inside the setup
#: of whichever of its tests runs first: the suite's 120 s per-test limit, a hang guard, is less
#: than that takes on a busy machine (`-k avoid` under a CPU hog: test_avoidance_fires errored
#: with "Timeout (>120.0s)" while the report plotted). The guard here allows for the flights.
pytestmark = pytest.mark.timeout(600)


@pytest.fixture(scope="module")
def three_drones(tmp_path_factory):
    out = tmp_path_factory.mktemp("sim3") / "run"
    # UWB ranges and 60 s of flight: range-only estimates of a neighbour flying a straight line
    # are ambiguous (the mirror image about the relative velocity fits as well) until one of the
    # two turns, so some pairs need more than 20 s to converge. The batch simulator, noise-free
    # own state like here, 3 drones, 4 m: the check below fails in 14 of 88 collision-free runs
    # of 30 s and in none of 87 of 45 s (RSSI needs longer still; the runs below fly RSSI).
    # With the vehicle dynamics fitted to ArduPilot (smoother turns than the paper's lag) the
    # relative tracks stay straight longer: batch, 0.1 m drones (fewer runs end in a collision), 80
    # seeds: the check fails in 4 of 52 collision-free runs of 45 s (paper lag: 0 of 49) and in
    # 1 of 52 of 60 s, hence 60 s
    scenario = Scenario(drones=3, duration_s=FLIGHT_S, seed=3, radio="uwb", live="plain")
    stream = io.StringIO()
    seen: dict = {}  # what a Foxglove client received from the run's ground view
    watcher = threading.Thread(target=_watch_foxglove, args=(stream, seen), daemon=True)
    watcher.start()
    result = run_sim(scenario, out, stream, foxglove="127.0.0.1:0")
    watcher.join(5.0)
    return scenario, result, stream.getvalue(), seen


def _watch_foxglove(stream: io.StringIO, seen: dict) -> None:
    """Once the run serves Foxglove and flies, subscribe to the scene and one estimate topic."""
    import asyncio

    from tests.ground.test_foxglove import _subscribe_and_receive

    deadline = time.monotonic() + 300
    while time.monotonic() < deadline:
        text = stream.getvalue()
        url = re.search(r"Foxglove: (ws://\S+)", text)
        if url and "airborne (" in text:
            # within the 60 s flight: up to three clients of 15 s each (one client sometimes
            # hears neither topic in its window, seen on loaded machines and not understood
            # yet; each failure is kept, so a run where none succeeds says what each lacked)
            topics = ["/scene", "/drone/1/estimate/2"]
            failures = []
            for _ in range(3):
                try:
                    seen.update(asyncio.run(_subscribe_and_receive(url[1], topics, 15.0)))
                    seen.pop("error", None)
                    seen["failed_clients"] = failures
                    return
                except Exception as exc:  # reported by the test that asserts on it
                    failures.append(repr(exc))
                    seen["error"] = "; ".join(failures)
            return
        time.sleep(0.2)
    seen["error"] = "the run never served Foxglove and flew"


def test_three_drones_start_fly_and_stop(three_drones):
    scenario, result, text, _ = three_drones
    assert result.exit_code == 0, (result.error, text)
    assert result.ended_by == "duration"
    m = result.metrics
    names = sorted(p["name"] for p in m["processes"])
    assert names == sorted(["air"] + [f"{k}{i}" for k in ("vehicle", "daemon") for i in (1, 2, 3)])
    # every process stopped on its own when asked (nobody had to be killed), exit code 0
    assert all(p["returncode"] == 0 and not p["forced"] for p in m["processes"]), m["processes"]
    _no_child_left(m, result.out_dir)
    assert m["recorded_s"] == pytest.approx(FLIGHT_S, abs=1.0)
    for node, flown in m["distance_flown_m"].items():
        assert flown > 5.0, f"drone {node} flew only {flown:.1f} m in {FLIGHT_S} s"
    assert "all 3 drones airborne" in text
    # the plain line printed with the news shows the heights that made it true (not -0.0 m)
    airborne = text.split("all 3 drones airborne")[0].splitlines()[-1]
    assert airborne.startswith("[sim airborne"), text[-3000:]
    heights = [float(h) for h in re.findall(r":\w+/(-?[\d.]+)m/", airborne)]
    assert len(heights) == 3 and min(heights) >= 0.8 * scenario.takeoff_height_m - 0.05, airborne


def test_estimates_converge(three_drones):
    _, result, _, _ = three_drones
    m = result.metrics
    data = load_run_arrays(result.out_dir, m["nodes"])  # from the first truth sample on
    _, bearing_err = estimate_errors(data.pos_ne_m, data.yaw_rad, data.est_rel_body_m)
    valid = data.est_valid
    k0 = int(np.argmax(valid.any(axis=(1, 2))))  # first estimate of anyone
    t = data.t_s - data.t_s[k0]
    first = (t >= 0) & (t < 5.0)
    last = t > t[-1] - 10.0
    err_first = np.abs(bearing_err[first][valid[first]]).mean()
    err_last = np.abs(bearing_err[last][valid[last]]).mean()
    assert err_last < 0.5 * err_first, (err_first, err_last)
    assert err_last < math.radians(20)
    # every drone estimated every neighbour
    assert all(q["samples"] > 100 for q in m["pairs"])


def test_avoidance_fires(three_drones):
    _, result, _, _ = three_drones
    counts = result.metrics["rule_counts"]
    assert counts["M2"] > 0 and counts["NONE"] > 0
    assert sum(counts.values()) > 3 * FLIGHT_S * 5  # at least 5 setpoints/s per drone were logged


def test_outputs_exist_and_parse(three_drones):
    import matplotlib.image

    scenario, result, _, _ = three_drones
    out = result.out_dir
    metrics = json.loads((out / "metrics.json").read_text())
    for key in ("flight_time_s", "collided", "collisions", "coverage", "pairs"):
        assert key in metrics
    assert {"range_rmse_m", "bearing_rmse_rad"} <= set(metrics["pairs"][0])
    assert len(metrics["pairs"]) == 6
    assert load_scenario(out / "scenario.toml") == scenario
    assert json.loads((out / "seeds.json").read_text())["scenario"] == 3
    assert matplotlib.image.imread(out / "report.png").shape[1] > 900
    tracks = read_truth(out / "truth.mcap")
    assert sorted(tracks) == ["1", "2", "3"] and all(len(tr.t_s) > 300 for tr in tracks.values())
    for node in ("1", "2", "3"):
        topics = {r.topic for r in read_flightlog(out / f"drone{node}.mcap")}
        assert {"/estimate", "/command", "/own_state", "/reception"} <= topics
        assert (out / "configs" / f"drone{node}.toml").exists()
        assert (out / "logs" / f"daemon{node}.log").stat().st_size > 0
        # the daemon-vehicle link was signed and signing required: every packet the vehicle
        # took was signed with the drone's key, and none was refused
        assert metrics["mavlink_signing"]
        vehicle_log = (out / "logs" / f"vehicle{node}.log").read_text()
        assert "signing required" in vehicle_log, vehicle_log[-2000:]
        stopped = re.search(
            r"(\d+) messages received.* (\d+) refused by signing (\S+)", vehicle_log
        )
        assert stopped, vehicle_log[-2000:]
        received, refused, counts = int(stopped[1]), int(stopped[2]), stopped[3]
        assert refused == 0 and counts == f"signed={received}", stopped[0]


#: `swarmlink ground report` on the run's ground.mcap against the run's metrics.json, overall
#: RMSEs. The ground hears each companion's estimates once a second; at the report's defaults it
#: holds one for up to 3 s, and a held range goes stale as the drones move (0.5 m/s each):
#: measured 0.21 vs 0.09 m (45 s flight), 0.24 vs 0.09 m (30 s). Counted only while fresh
#: (`--rate-hz 50 --max-age-s 0.1`) the same record gave 0.098 vs 0.093 m and 0.488 vs 0.484 rad.
#: The run's own range RMSE is checked too: what the UWB filters (0.1 m noise) give, not what a
#: report that agrees with a filter ignoring its measurements would.
GROUND_HELD_RANGE_TOL_M = 0.2
RUN_RANGE_RMSE_M = 0.2
GROUND_HELD_BEARING_TOL_RAD = 0.25
GROUND_FRESH_RANGE_TOL_M = 0.05
GROUND_FRESH_BEARING_TOL_RAD = 0.1


def test_the_ground_heard_every_companion_through_the_vehicles(three_drones):
    _, result, text, _ = three_drones
    out = result.out_dir
    assert result.files["ground"] == out / "ground.mcap"
    heartbeats, estimates = set(), set()
    topics = {"/mavlink/HEARTBEAT", "/mavlink/NAMED_VALUE_FLOAT"}
    for rec in read_flightlog(out / "ground.mcap", topics):
        d = rec.data
        if d["compid"] != 191:
            continue
        if rec.topic.endswith("HEARTBEAT"):
            heartbeats.add(d["sysid"])
        elif d["name"][:1] in ("R", "B") and d["name"][1:].isdigit():
            estimates.add((d["sysid"], int(d["name"][1:]), d["name"][0]))
    # every companion's heartbeat, and its range and bearing of each neighbour, came through
    # the vehicle's routing (companion port -> GCS port) to the ground
    assert heartbeats == {1, 2, 3}
    want = {(rx, tx, f) for rx in (1, 2, 3) for tx in (1, 2, 3) if rx != tx for f in "RB"}
    assert estimates == want
    # the live lines are the ground's view: vehicle mode and companion state as it heard them
    for node in ("1", "2", "3"):
        assert f" {node}:GUIDED/" in text and re.search(rf" {node}:GUIDED/[\d.]+m/active", text)


def _ground_report(record: Path, out_dir: Path, *args: str) -> dict:
    done = subprocess.run(
        [sys.executable, "-m", "swarmlink", "ground", "report", str(record), "--out", str(out_dir),
         "--no-plots", *args],
        capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return json.loads((out_dir / "report.json").read_text())


def test_ground_report_of_the_run_matches_its_metrics(three_drones, tmp_path):
    scenario, result, _, _ = three_drones
    out = result.out_dir
    shape = ["--arena-m", f"{scenario.arena_m:g}", "--diameter-m", f"{scenario.diameter_m:g}"]
    held = _ground_report(out / "ground.mcap", tmp_path / "held", *shape)
    fresh = _ground_report(
        out / "ground.mcap", tmp_path / "fresh", *shape, "--rate-hz", "50", "--max-age-s", "0.1"
    )
    metrics = json.loads((out / "metrics.json").read_text())
    metric_keys = {"flight_time_s", "collided", "collisions", "coverage", "range_rmse_m",
                   "bearing_rmse_rad", "convergence_time_s", "pairs"}  # fmt: skip
    assert metric_keys <= set(metrics) and metric_keys <= set(held)
    assert set(held["pairs"][0]) == set(metrics["pairs"][0])
    pairs = lambda m: {(q["rx_node"], q["tx_node"]) for q in m["pairs"]}  # noqa: E731
    assert pairs(held) == {(int(a), int(b)) for a, b in pairs(metrics)}
    assert all(q["samples"] > 100 for q in held["pairs"]), held["pairs"]
    assert held["collided"] == metrics["collided"]
    # it heard the whole flight (its grid spans take-off to landing: more than the sim's record,
    # which starts once every drone is airborne); flight_time_s cannot say so when a run collided
    assert (held["samples"] - 1) / held["rate_hz"] >= metrics["recorded_s"] - 1.0
    assert metrics["range_rmse_m"] < RUN_RANGE_RMSE_M
    for report, range_tol, bearing_tol in (
        (held, GROUND_HELD_RANGE_TOL_M, GROUND_HELD_BEARING_TOL_RAD),
        (fresh, GROUND_FRESH_RANGE_TOL_M, GROUND_FRESH_BEARING_TOL_RAD),
    ):
        assert report["range_rmse_m"] == pytest.approx(metrics["range_rmse_m"], abs=range_tol)
        assert report["bearing_rmse_rad"] == pytest.approx(
            metrics["bearing_rmse_rad"], abs=bearing_tol
        )


def test_foxglove_showed_the_run(three_drones):
    """`swarmlink sim --foxglove`: a foxglove.sdk.v1 client got the scene and an estimate."""
    _, _, text, seen = three_drones
    assert "Foxglove: ws://127.0.0.1:" in text
    assert "error" not in seen, seen.get("error")
    channels, messages = seen["channels"], seen["messages"]
    assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert len(messages["/scene"]) > 50  # three drones, their estimates, the arena
    estimate = json.loads(messages["/drone/1/estimate/2"])  # drone 1's estimate of drone 2
    assert estimate["range_m"] > 0 and estimate["true_range_m"] is not None


def test_no_avoidance_collides_where_truth_says(tmp_path):
    out = tmp_path / "run"
    scenario = load_scenario(
        Path(__file__).resolve().parents[3] / "configs" / "scenarios" / "no_avoidance.toml",
        {"duration_s": 20.0, "live": "plain", "seed": 5, "stop_on_collision": True},
    )
    stream = io.StringIO()
    result = run_sim(scenario, out, stream)
    assert result.exit_code == 0, (result.error, stream.getvalue())
    assert result.ended_by == "collision"
    m = result.metrics
    assert m["recorded_s"] < 10.0
    assert m["rule_counts"]["M2"] == 0  # the cones really were off
    assert m["collided"] and m["collisions"][0]["nodes"] == ["1", "2"]
    event = m["collisions"][0]
    # independent check on the raw truth samples, interpolated to 1 ms
    tracks = read_truth(out / "truth.mcap")
    a, b = tracks["1"], tracks["2"]
    t = np.arange(max(a.rx_t_s[0], b.rx_t_s[0]), min(a.rx_t_s[-1], b.rx_t_s[-1]), 0.001)
    pa = np.stack([np.interp(t, a.rx_t_s, a.north_m), np.interp(t, a.rx_t_s, a.east_m)], -1)
    pb = np.stack([np.interp(t, b.rx_t_s, b.north_m), np.interp(t, b.rx_t_s, b.east_m)], -1)
    after = t >= m["t0_monotonic_s"]
    k = int(np.argmax(after & (np.linalg.norm(pa - pb, axis=-1) < scenario.diameter_m)))
    assert k > 0
    mid = 0.5 * (pa[k] + pb[k])
    assert event["t_s"] + m["t0_monotonic_s"] == pytest.approx(t[k], abs=0.06)
    assert event["north_m"] == pytest.approx(mid[0], abs=0.05)
    assert event["east_m"] == pytest.approx(mid[1], abs=0.05)
    # the drones fly from opposite corners towards the centre: they meet near it
    centre = scenario.arena_m / 2
    assert math.hypot(mid[0] - centre, mid[1] - centre) < 0.4
    assert "COLLISION of drones 1 and 2" in stream.getvalue()
    _no_child_left(m, out)


def test_crashed_child_is_reported_and_run_still_written(tmp_path):
    out = tmp_path / "run"
    stream = io.StringIO()
    run = SwarmRun(Scenario(drones=2, duration_s=60.0, live="plain", seed=2), out, stream)
    killed: list[int] = []

    def kill_vehicle_when_airborne() -> None:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            if "airborne" in stream.getvalue() and run.supervisor is not None:
                child = next(c for c in run.supervisor.children if c.name == "vehicle2")
                time.sleep(1.0)  # let it fly a moment
                os.kill(child.pid, signal.SIGKILL)
                killed.append(child.pid)
                return
            time.sleep(0.05)

    helper = threading.Thread(target=kill_vehicle_when_airborne, daemon=True)
    helper.start()
    result = run.run()
    helper.join(timeout=5)
    assert killed, stream.getvalue()
    assert result.exit_code == 1 and result.ended_by == "crash"
    assert "vehicle2" in result.error and "signal 9" in result.error
    last_line = (out / "logs" / "vehicle2.log").read_text().splitlines()[-1]
    assert last_line in result.error  # the crash report quotes the vehicle's last log lines
    m = json.loads((out / "metrics.json").read_text())
    assert m["ended_by"] == "crash" and "vehicle2" in m["error"]
    assert (out / "truth.mcap").exists() and (out / "drone1.mcap").exists()
    _no_child_left(m, out)


def test_ctrl_c_leaves_no_child_and_writes_outputs(tmp_path):
    out = tmp_path / "run"
    proc = supervised_popen(
        [sys.executable, "-m", "swarmlink", "sim", "--drones", "2", "--duration", "120",
         "--out", str(out), "--live", "plain", "--seed", "4"],
        stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
    )  # fmt: skip
    lines: list[str] = []
    airborne = threading.Event()

    def read() -> None:
        for line in proc.stdout:
            lines.append(line)
            if "airborne" in line:
                airborne.set()

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        assert airborne.wait(90), "".join(lines)
        time.sleep(2.0)  # fly a little, then Ctrl-C
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=90) == 130, "".join(lines)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        reader.join(timeout=5)
        proc.stdout.close()
    text = "".join(lines)
    assert "interrupted" in text and "report: " in text
    m = json.loads((out / "metrics.json").read_text())
    assert m["ended_by"] == "interrupted" and 1.0 < m["recorded_s"] < 60.0
    assert all(not p["forced"] for p in m["processes"])
    assert len(read_truth(out / "truth.mcap")["1"].t_s) > 20
    assert any(r.topic == "/command" for r in read_flightlog(out / "drone2.mcap"))
    assert (out / "report.png").exists()
    _no_child_left(m, out)
