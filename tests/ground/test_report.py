"""`ground report` gives the simulator's numbers: fed samples on its grid, it equals
`ground.metrics.run_metrics` on those samples (the code the simulator calls)."""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

from ground.errors import ReportError  # noqa: E402
from ground.metrics import run_metrics, square_arena  # noqa: E402
from ground.record import GroundRecorder  # noqa: E402
from ground.report import flight_arrays, load_flight, write_report  # noqa: E402

RATE_HZ = 10.0


class _Sink:
    def write(self, data: bytes) -> None:
        self.last = bytes(data)


def _parsed(sysid: int, compid: int, build) -> object:
    """A real MAVLink message from system `sysid`, packed and parsed back."""
    sink = _Sink()
    tx = mavlink2.MAVLink(sink, srcSystem=sysid, srcComponent=compid)
    tx.send(build(tx))
    return mavlink2.MAVLink(None).parse_char(sink.last)


def _flight(seed: int = 4, n: int = 3, steps: int = 120):
    """Positions, yaw and estimates (bearing in degrees: as the companions send them) in float32,
    the precision the MAVLink fields carry."""
    rng = np.random.default_rng(seed)
    t = np.arange(steps) / RATE_HZ
    centre = rng.uniform(0.5, 3.5, (n, 2))
    phase = rng.uniform(0, 2 * np.pi, n)
    a = 0.4 * t[:, None] + phase
    pos = (centre + 0.8 * np.stack([np.cos(a), np.sin(a)], -1)).astype(np.float32)
    yaw = np.angle(np.exp(1j * (a + np.pi / 2))).astype(np.float32)
    rng_m = rng.uniform(0.5, 4.0, (steps, n, n)).astype(np.float32)
    brg_deg = rng.uniform(-180, 180, (steps, n, n)).astype(np.float32)
    return t, pos.astype(float), yaw.astype(float), rng_m, brg_deg


def _record(path, t, pos, yaw, rng_m, brg_deg, skip=()) -> None:
    n = pos.shape[1]
    with GroundRecorder(path) as rec:
        for k, tk in enumerate(t):
            for i in range(n):
                s = i + 1
                p, y = pos[k, i], yaw[k, i]

                def local(mav, p=p, k=k):
                    return mav.local_position_ned_encode(k * 100, p[0], p[1], -1.0, 0, 0, 0)

                def attitude(mav, y=y, k=k):
                    return mav.attitude_encode(k * 100, 0.0, 0.0, y, 0.0, 0.0, 0.0)

                rec.message(_parsed(s, 1, local), "test", tk)
                rec.message(_parsed(s, 1, attitude), "test", tk)
                for j in range(n):
                    if j == i or (k, i, j) in skip:
                        continue
                    pair = ((f"R{j + 1}", rng_m[k, i, j]), (f"B{j + 1}", brg_deg[k, i, j]))
                    for name, value in pair:

                        def nvf(mav, name=name, value=value, k=k):
                            return mav.named_value_float_encode(k * 100, name.encode(), value)

                        rec.message(_parsed(s, 191, nvf), "test", tk)


def test_report_equals_the_simulator_metrics_on_the_same_samples(tmp_path):
    t, pos, yaw, rng_m, brg_deg = _flight()
    skip = {(k, 0, 1) for k in range(40, 70)}  # 1 does not hear 2 for 3 s: held, then invalid
    _record(tmp_path / "g.mcap", t, pos, yaw, rng_m, brg_deg, skip)
    arrays = flight_arrays(load_flight(tmp_path / "g.mcap"), RATE_HZ, max_age_s=1.0)
    assert arrays.nodes == [1, 2, 3] and arrays.t_s.size == t.size
    assert np.allclose(arrays.pos_ne_m, pos, atol=1e-6) and np.allclose(arrays.yaw_rad, yaw)
    # the reference: the same samples straight into the simulator's metrics
    brg = np.radians(brg_deg.astype(float))
    est = np.stack([rng_m * np.cos(brg), rng_m * np.sin(brg)], -1).astype(float)
    valid = ~np.eye(3, dtype=bool)[None].repeat(t.size, 0)
    for k in range(40, 70):  # held from step 39 for up to 1 s (10 steps), then invalid
        est[k, 0, 1] = est[39, 0, 1]
        valid[k, 0, 1] = k - 39 <= 10
    arena = square_arena(4.0)
    want = run_metrics(t, pos, yaw, 0.3, arena, est, valid)
    got = write_report(
        tmp_path / "g.mcap", tmp_path / "out", rate_hz=RATE_HZ, max_age_s=1.0, diameter_m=0.3,
        arena_m=4.0, with_plots=False,
    )  # fmt: skip
    for key in ("range_rmse_m", "bearing_rmse_rad", "coverage", "flight_time_s", "density"):
        assert got[key] == pytest.approx(want[key], abs=1e-6), key
    assert got["collided"] == want["collided"] and len(got["collisions"]) == len(want["collisions"])
    for g, w in zip(got["pairs"], want["pairs"], strict=True):
        assert (g["rx"], g["tx"], g["samples"]) == (w["rx"], w["tx"], w["samples"])
        assert g["range_rmse_m"] == pytest.approx(w["range_rmse_m"], abs=1e-6)
        assert g["bearing_rmse_rad"] == pytest.approx(w["bearing_rmse_rad"], abs=1e-6)
        c_g, c_w = g["convergence_time_s"], w["convergence_time_s"]
        assert (math.isnan(c_g) and math.isnan(c_w)) or c_g == pytest.approx(c_w, abs=1e-6)
    assert (tmp_path / "out" / "report.json").exists()


def test_a_record_without_two_positioned_vehicles_is_refused(tmp_path):
    t, pos, yaw, rng_m, brg_deg = _flight(n=1, steps=5)
    _record(tmp_path / "one.mcap", t, pos, yaw, rng_m, brg_deg)
    with pytest.raises(ReportError, match="two or more are needed"):
        write_report(tmp_path / "one.mcap", tmp_path / "out")
    (tmp_path / "junk.mcap").write_bytes(b"this is not an mcap file at all")
    with pytest.raises(ReportError, match="not an MCAP"):
        write_report(tmp_path / "junk.mcap", tmp_path / "out")


EARTH_M = 6_378_137.0  #: metres per radian of latitude, near enough for a test's 1 % tolerance
LAT0, LON0 = 52.0, 4.0


def _local(ms: int, north_m: float, east_m: float):
    return lambda mav: mav.local_position_ned_encode(ms, north_m, east_m, -1.0, 0, 0, 0)


def _global(ms: int, north_m: float, east_m: float):
    lat = LAT0 + math.degrees(north_m / EARTH_M)
    lon = LON0 + math.degrees(east_m / (EARTH_M * math.cos(math.radians(LAT0))))
    return lambda mav: mav.global_position_int_encode(
        ms, round(lat * 1e7), round(lon * 1e7), 0, 1000, 0, 0, 0, 0
    )


def _level(ms: int):
    return lambda mav: mav.attitude_encode(ms, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0)


def _record_frames(path, t, pos, frames: dict[int, str]) -> None:
    """Vehicles 1.. at `pos` (north, east of LAT0/LON0) reported as `frames[s]`: "local"
    (LOCAL_POSITION_NED), "global" (GLOBAL_POSITION_INT) or "both"; yaw 0. Before anything, a
    global fix of 0, 0 (what an autopilot sends before its GPS has one: to be skipped)."""
    with GroundRecorder(path) as rec:
        rec.message(
            _parsed(2, 1, lambda m: m.global_position_int_encode(0, 0, 0, 0, 0, 0, 0, 0, 0)),
            "test",
            t[0],
        )
        for k, tk in enumerate(t):
            for s, frame in frames.items():
                ms, (n, e) = int(tk * 1000), pos[k, s - 1]
                if frame in ("local", "both"):
                    rec.message(_parsed(s, 1, _local(ms, n, e)), "test", tk)
                if frame in ("global", "both"):
                    rec.message(_parsed(s, 1, _global(ms, n, e)), "test", tk)
                rec.message(_parsed(s, 1, _level(ms)), "test", tk)


def _passing(steps: int = 101) -> tuple[np.ndarray, np.ndarray]:
    """1 flies north from (0, 0) along east = 0, 2 south along east = 0.8 (closest: 0.8 m at
    4 s), 3 east along north = 5 into 1 (contact about 5 s in; 2 m from 2 at least); 1 m/s."""
    t = np.arange(steps) / RATE_HZ
    pos = np.zeros((steps, 3, 2))
    pos[:, 0, 0] = t
    pos[:, 1] = np.stack([8.0 - t, np.full(steps, 0.8)], -1)
    pos[:, 2] = np.stack([np.full(steps, 5.0), t - 5.0], -1)
    return t, pos


def test_a_pass_at_0_8_m_is_one_near_miss_and_a_contact_one_collision(tmp_path):
    t, pos = _passing()
    _record_frames(tmp_path / "g.mcap", t, pos, {1: "local", 2: "local", 3: "local"})
    got = write_report(tmp_path / "g.mcap", tmp_path / "out", diameter_m=0.5, with_plots=False)
    # 1 and 3 meet (one collision); 1 and 2 pass 0.8 m apart: within 2 diameters, not touching
    assert [c["nodes"] for c in got["collisions"]] == [[1, 3]]
    miss = {"pair": [0, 1], "nodes": [1, 2], "t_s": pytest.approx(4.0),
            "distance_m": pytest.approx(0.8)}  # fmt: skip
    assert got["near_misses"] == [miss]
    assert got["flight_time_per_collision_s"] == pytest.approx(10.0)  # 10 s flown, 1 collision


@pytest.mark.parametrize(
    "frames",
    [{1: "global", 2: "global", 3: "global"}, {1: "both", 2: "local", 3: "global"}],
    ids=["global-only", "mixed"],
)
def test_global_positions_alone_or_mixed_with_local_ones_keep_every_vehicle(tmp_path, frames):
    t, pos = _passing()
    _record_frames(tmp_path / "g.mcap", t, pos, frames)
    arrays = flight_arrays(load_flight(tmp_path / "g.mcap"), RATE_HZ)
    assert arrays.nodes == [1, 2, 3]
    # about the first real fix (1 at 0, 0: where the local frame is), the 0, 0 fix skipped
    assert np.allclose(arrays.pos_ne_m, pos, rtol=1e-2, atol=0.02)


def test_records_that_do_not_overlap_in_time_are_refused(tmp_path):
    t = np.arange(20) / RATE_HZ
    with GroundRecorder(tmp_path / "g.mcap") as rec:
        for k, tk in enumerate(t):
            s, ms = (1 if k < 10 else 2), int(tk * 1000)  # 1 for the first second, 2 the next
            rec.message(_parsed(s, 1, _local(ms, 0.0, float(s))), "test", tk)
            rec.message(_parsed(s, 1, _level(ms)), "test", tk)
    with pytest.raises(ReportError, match="do not overlap in time"):
        write_report(tmp_path / "g.mcap", tmp_path / "out", with_plots=False)
