"""Three drones on stock ArduPilot SITL through `swarmlink sim --autopilot ardupilot`: the run's
ground station (what `swarmlink ground` runs, on each vehicle's SERIAL2) sees the vehicles and
their companions as an operator would, and `swarmlink ground report` of its record agrees with
the run's metrics.json (truth from the simulator's own state, SIMSTATE)."""

from __future__ import annotations

import io
import json
import re
import subprocess
import sys
from collections import defaultdict

import pytest

from companion.flightlog import read_flightlog
from sitl_harness.fullstack.launchers import DEFAULT_ORIGIN_LAT_LON_ALT
from sitl_harness.fullstack.run import run_sim
from sitl_harness.fullstack.scenario import Scenario
from tests.ardupilot.sitl import GUIDED, ROOT, find_binary

pytestmark = pytest.mark.timeout(300)  # the module's flight is set up in the first test
STANDBY, ACTIVE = 3, 4
#: what both the sim's metrics.json and the ground report carry (ground.metrics.run_metrics)
SHARED_KEYS = ("flight_time_s", "collided", "collisions", "coverage", "left_arena", "density",
               "pairs", "range_rmse_m", "bearing_rmse_rad", "convergence_time_s")  # fmt: skip


@pytest.fixture(scope="module")
def flight(tmp_path_factory: pytest.TempPathFactory):
    binary, defaults, _ = find_binary()
    out = tmp_path_factory.mktemp("ardupilot_swarm") / "run"
    scenario = Scenario(
        drones=3, duration_s=20.0, autopilot="ardupilot", radio="uwb", live="plain",
        ardupilot={"binary": binary, "defaults": defaults},
    )  # fmt: skip
    stream = io.StringIO()
    result = run_sim(scenario, out, stream)
    return result, stream.getvalue(), out


def test_three_ardupilot_drones_fly_and_the_ground_sees_vehicles_only(flight) -> None:
    result, text, out = flight
    assert result.exit_code == 0, (result.error, text[-3000:])
    m = result.metrics
    assert m["ended_by"] == "duration" and all(v > 3.0 for v in m["distance_flown_m"].values())
    # the operator's view: systems 1-3 and their companions, never the truth bridges' 250
    heard = set(re.findall(r"\[ground\] system (\d+) heard on", text))
    assert heard == {"1", "2", "3"}, text[-2000:]
    assert set(re.findall(r"\[ground\] companion of (\d+) heard", text)) == {"1", "2", "3"}
    topics = {f"/mavlink/{t}" for t in ("HEARTBEAT", "SYS_STATUS", "GLOBAL_POSITION_INT")}
    recs = list(read_flightlog(out / "ground.mcap", topics))
    status: dict[int, list[int]] = defaultdict(list)
    modes: dict[int, set[tuple[int, bool]]] = defaultdict(set)
    for r in recs:
        d = r.data
        if r.topic == "/mavlink/HEARTBEAT" and d["compid"] == 191:
            if not status[d["sysid"]] or status[d["sysid"]][-1] != d["system_status"]:
                status[d["sysid"]].append(d["system_status"])
        elif r.topic == "/mavlink/HEARTBEAT" and d["compid"] == 1:
            modes[d["sysid"]].add((d["custom_mode"], bool(d["base_mode"] & 128)))
    # STANDBY while it waits and takes off, ACTIVE while commanding, STANDBY once it stopped
    assert {s: v for s, v in status.items()} == {s: [STANDBY, ACTIVE, STANDBY] for s in (1, 2, 3)}
    assert all((GUIDED, True) in modes[s] for s in (1, 2, 3)), dict(modes)
    battery = {r.data["sysid"] for r in recs if r.topic == "/mavlink/SYS_STATUS"
               and 0 < r.data["battery_remaining"] <= 100}  # fmt: skip
    assert battery == {1, 2, 3}  # streams asked for by the ground on each SERIAL2
    top = {s: max(r.data["relative_alt"] for r in recs if r.topic == "/mavlink/GLOBAL_POSITION_INT"
                  and r.data["sysid"] == s) / 1000 for s in (1, 2, 3)}  # fmt: skip
    assert all(1.3 < h < 1.8 for h in top.values()), top


def test_the_ground_report_of_the_record_agrees_with_the_run_metrics(flight, tmp_path) -> None:
    result, text, out = flight
    assert result.exit_code == 0, result.error
    lat, lon = DEFAULT_ORIGIN_LAT_LON_ALT[:2]
    proc = subprocess.run(
        [sys.executable, "-m", "swarmlink", "ground", "report", str(out / "ground.mcap"),
         "--out", str(tmp_path), "--origin", f"{lat},{lon}", "--arena-m", "4", "--no-plots"],
        cwd=ROOT, capture_output=True, text=True, timeout=120,
    )  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    report = json.loads((tmp_path / "report.json").read_text())
    metrics = json.loads((out / "metrics.json").read_text())
    assert all(k in report and k in metrics for k in SHARED_KEYS)
    # the autopilots' EKF positions (ground) against the simulator's state (truth) differ by a
    # few cm; the estimates reach the ground at 1 Hz and are held, the daemons log them at 10 Hz
    # (UWB: 0.11 m in the daemons' logs, 0.20 m held at 1 Hz). Each vehicle's own local frame
    # in place of GPS positions gives metres.
    # (`left_arena` is not compared: a centre a cm or two past the border, in truth, is within
    # the EKF's 2-4 cm of it; wall strikes are measured with their excursion in metres)
    assert report["collided"] == metrics["collided"]
    assert report["range_rmse_m"] == pytest.approx(metrics["range_rmse_m"], abs=0.12)
    assert report["bearing_rmse_rad"] == pytest.approx(metrics["bearing_rmse_rad"], abs=0.2)
    assert report["flight_time_s"] == pytest.approx(metrics["flight_time_s"], abs=6.0)
    assert report["coverage"] == pytest.approx(metrics["coverage"], abs=0.05)
    assert {(p["rx_node"], p["tx_node"]) for p in report["pairs"]} == {
        (int(p["rx_node"]), int(p["tx_node"])) for p in metrics["pairs"]
    }
