"""Live status: truth-derived range/bearing, estimates when known, TTY redraw vs plain lines."""

from __future__ import annotations

import io
import math

import pytest

from sitl_harness.fullstack.live import LiveView, drone_views, status_lines, true_relative
from sitl_harness.truth import TruthPose


def _truth():
    # drone 1 at the origin facing east; drone 2 three metres north of it; drone 3 four metres east
    return {
        "1": TruthPose("1", 1.0, 0.0, 0.0, 1.5, math.pi / 2, 0.3, 0.4, True),
        "2": TruthPose("2", 1.0, 3.0, 0.0, 1.5, 0.0, 0.0, 0.0, True),
        "3": TruthPose("3", 1.0, 0.0, 4.0, 1.4, 0.0, 0.0, 0.0, False),
    }


def test_true_relative_is_body_frame():
    t = _truth()
    rng, brg = true_relative(t["1"], t["2"])
    assert rng == pytest.approx(3.0) and brg == pytest.approx(-math.pi / 2)  # north = left
    rng, brg = true_relative(t["1"], t["3"])
    assert rng == pytest.approx(4.0) and brg == pytest.approx(0.0)  # east = ahead


def test_rows_show_estimates_and_unknowns():
    status = {"1": {"mode": "GUIDED", "rule": "M2", "estimates": {"2": {"range_m": 2.5,
              "bearing_rad": -1.5}}}}  # fmt: skip
    views = drone_views(["1", "2", "3", "4"], _truth(), status)
    assert [v.mode for v in views] == ["GUIDED", "armed", "disarmed", "no truth"]
    assert views[0].speed_mps == pytest.approx(0.5)
    text = "\n".join(status_lines(12.0, 60.0, views, collisions=1))
    assert "collisions so far: 1" in text and "rule=M2" in text
    assert "range est  2.50 / true  3.00 m" in text
    assert "range est     ? / true  4.00 m" in text  # no estimate of drone 3 yet
    assert "bearing est   -86 / true   -90 deg" in text


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_tty_redraws_in_place_and_plain_is_rate_limited():
    views = drone_views(["1", "2"], _truth())
    tty = _Tty()
    live = LiveView(tty)
    assert live.mode == "tty"
    live.update(1.0, 60.0, views, 0)
    live.update(2.0, 60.0, views, 0)
    out = tty.getvalue()
    assert "\x1b[" in out and out.count("swarmlink sim") == 2
    live.message("child crashed")
    assert tty.getvalue().endswith("child crashed\n")

    pipe = io.StringIO()
    plain = LiveView(pipe, plain_interval_s=3600)
    assert plain.mode == "plain"
    for k in range(5):
        plain.update(float(k), 60.0, views, 0)
    lines = pipe.getvalue().splitlines()
    assert len(lines) == 1 and "\x1b" not in lines[0] and "1:armed/1.5m/?" in lines[0]
    with pytest.raises(ValueError, match="auto|tty|plain|off"):
        LiveView(pipe, mode="fancy")


def test_flight_log_tail_reads_a_growing_log_once(tmp_path):
    from companion.flightlog import FlightLog
    from sitl_harness.fullstack.live import DaemonStatus, FlightLogTail

    path = tmp_path / "drone1.mcap"
    tail = FlightLogTail(path)
    assert tail.poll() == []  # not there yet
    log = FlightLog(path, flush_interval_s=1e9, clock_t_s=0.0)
    status = DaemonStatus({"1": path})
    seen = []
    for k in range(30):
        log.write("/command", 0.1 * k, {"vx_body_mps": 0.1, "vy_body_mps": 0.0, "vn_mps": 0.1,
                  "ve_mps": 0.0, "yaw_rad": 0.0, "rule": "M2" if k % 2 else "NONE"})  # fmt: skip
        log.write("/estimate", 0.1 * k, {"sender_id": 2, "x_m": 1.0, "y_m": 1.0 + k,
                  "range_m": 2.0 + k, "bearing_rad": 0.5, "state": [0.0] * 10,
                  "variance": [0.0] * 10, "cov_xy": 0.0})  # fmt: skip
        if k % 10 == 9:
            seen += tail.poll({"/command"})  # nothing new until a chunk is flushed
            log.flush(0.1 * k)
            seen += tail.poll({"/command"})
    log.close()
    seen += tail.poll({"/command"})
    assert [m["t_s"] for _, m in seen] == pytest.approx([0.1 * k for k in range(30)])
    st = status.poll()["1"]
    assert st["rule"] == "M2" and st["estimates"]["2"]["range_m"] == 31.0
    assert tail.errors == 0


def test_phase_in_header():
    views = drone_views(["1"], _truth())
    assert "taking off (3 s)" in status_lines(3.2, 60.0, views, 0, phase="taking off")[0]
    assert "t=   3.2/60 s" in status_lines(3.2, 60.0, views, 0)[0]
