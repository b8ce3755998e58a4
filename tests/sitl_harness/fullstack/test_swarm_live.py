"""Live status: truth-derived range/bearing, what the ground heard, TTY redraw vs plain lines."""

from __future__ import annotations

import io
import math
import re

import pytest

from sitl_harness.fullstack.live import (
    LiveView,
    drone_views,
    ground_status,
    status_lines,
    true_relative,
)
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
    status = {"1": {"mode": "GUIDED", "companion": "active", "estimates": {"2": {"range_m": 2.5,
              "bearing_rad": -1.5}}}}  # fmt: skip
    views = drone_views(["1", "2", "3", "4"], _truth(), status)
    assert [v.mode for v in views] == ["GUIDED", "armed", "disarmed", "no truth"]
    assert views[0].speed_mps == pytest.approx(0.5)
    text = "\n".join(status_lines(12.0, 60.0, views, collisions=1))
    assert "collisions so far: 1" in text and "companion=active" in text
    assert "range est  2.50 / true  3.00 m" in text
    assert "range est     ? / true  4.00 m" in text  # no estimate of drone 3 yet
    assert "bearing est   -86 / true   -90 deg" in text


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _visible(text: str) -> str:
    """What a terminal shows of rich's output: the text without its escape sequences."""
    return re.sub(r"\x1b\[[0-9;?]*[A-Za-z]", "", text)


def test_tty_redraws_a_table_in_place_and_plain_is_rate_limited():
    views = drone_views(["1", "2"], _truth(), {"1": {"companion": "LOST"}})
    tty = _Tty()
    live = LiveView(tty)
    assert live.mode == "tty"
    live.update(1.0, 60.0, views, 0)
    first = len(tty.getvalue())
    live.update(2.0, 60.0, views, 0)
    out = tty.getvalue()
    assert out.count("swarmlink sim") == 2
    assert "\x1b[1A" in out[first:]  # the second table is drawn over the first, not under it
    shown = _visible(out[first:])
    assert "t=   2.0/60 s" in shown and "companion" in shown  # the header and the columns
    row = next(line for line in shown.splitlines() if line.split()[:1] == ["1"])
    assert row.split()[:5] == ["1", "armed", "1.50", "0.50", "LOST"]
    assert "\x1b[1;31m" in out  # a lost companion is drawn red
    assert re.search(r"-> 2\s+\?\s+/\s+3\.00\s+\?\s+/\s+-90", shown)  # no estimate of 2 yet
    live.message("child crashed")
    after = _visible(tty.getvalue()[len(out) :])
    assert after.index("child crashed") < after.index("swarmlink sim")  # above the table
    live.banner = "Foxglove: ws://127.0.0.1:8765"
    mark = len(tty.getvalue())
    live.update(3.0, 60.0, views, 0)
    last = _visible(tty.getvalue()[mark:])
    assert last.rstrip().endswith("Foxglove: ws://127.0.0.1:8765")  # under the table
    live.close()
    assert tty.getvalue().endswith("\x1b[?25h")  # the cursor is shown again

    pipe = io.StringIO()
    plain = LiveView(pipe, plain_interval_s=3600)
    assert plain.mode == "plain"
    for k in range(5):
        plain.update(float(k), 60.0, views, 0)
    lines = pipe.getvalue().splitlines()
    assert len(lines) == 1 and "\x1b" not in lines[0] and "1:armed/1.5m/LOST" in lines[0]
    plain.update(5.0, 60.0, views, 0, phase="airborne")  # a new phase prints at once
    plain.update(6.0, 60.0, views, 0, phase="airborne")
    lines = pipe.getvalue().splitlines()
    assert len(lines) == 2 and lines[1].startswith("[sim airborne 5s]")
    with pytest.raises(ValueError, match="auto|tty|plain|off"):
        LiveView(pipe, mode="fancy")


def _decoded(mav, msg):
    """`msg` as a receiver decodes it (source ids, fields) from its MAVLink 2 bytes."""
    from pymavlink.dialects.v20 import common as mavlink2

    rx = mavlink2.MAVLink(None)
    (out,) = rx.parse_buffer(msg.pack(mav))
    return out


def test_ground_status_is_what_the_ground_heard():
    """The live rows come from the ground's SwarmView: mode, companion state, estimates."""
    from pymavlink.dialects.v20 import common as mavlink2

    from ground.view import SwarmView

    view = SwarmView()
    ap = mavlink2.MAVLink(None, srcSystem=1, srcComponent=1)
    comp = mavlink2.MAVLink(None, srcSystem=1, srcComponent=191)
    guided_armed = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    msgs = [
        _decoded(ap, ap.heartbeat_encode(2, 3, guided_armed, 4, 4)),  # ArduPilot GUIDED
        _decoded(comp, comp.heartbeat_encode(18, 8, 0, 0, 4)),  # ACTIVE
        _decoded(comp, comp.named_value_float_encode(1000, b"R2", 2.5)),
        _decoded(comp, comp.named_value_float_encode(1000, b"B2", -45.0)),
        _decoded(comp, comp.named_value_float_encode(1000, b"R3", 4.0)),  # no bearing yet
    ]
    for k, msg in enumerate(msgs):
        view.handle(msg, "tcp:127.0.0.1:1", 10.0 + 0.01 * k)
    status = ground_status(view, ["1", "2"])
    assert set(status) == {"1"}  # nothing heard of drone 2
    st = status["1"]
    assert st["mode"] == "GUIDED" and st["companion"] == "active"
    assert set(st["estimates"]) == {"2"}  # only complete estimates
    assert st["estimates"]["2"]["range_m"] == pytest.approx(2.5)
    assert st["estimates"]["2"]["bearing_rad"] == pytest.approx(math.radians(-45.0))
    views = drone_views(["1", "2", "3"], _truth(), status)
    text = "\n".join(status_lines(1.0, 60.0, views, 0))
    assert "GUIDED" in text and "companion=active" in text
    assert "range est  2.50 / true  3.00 m" in text


def test_heights_never_show_minus_zero():
    pose = TruthPose("1", 1.0, 0.0, 0.0, -0.001, 0.0, 0.0, 0.0, False)
    (view,) = drone_views(["1"], {"1": pose})
    assert "-0.0" not in "\n".join(status_lines(1.0, 60.0, [view], 0))
    from sitl_harness.fullstack.live import plain_line

    assert "1:disarmed/0.0m/?" in plain_line(1.0, [view], 0)


def test_phase_in_header():
    views = drone_views(["1"], _truth())
    assert "taking off (3 s)" in status_lines(3.2, 60.0, views, 0, phase="taking off")[0]
    assert "t=   3.2/60 s" in status_lines(3.2, 60.0, views, 0)[0]
