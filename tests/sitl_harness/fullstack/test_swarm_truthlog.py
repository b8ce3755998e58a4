"""Truth recording: poses in, MCAP on disk, arrays back; over a real zenoh session too."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import zenoh

from sitl_harness.fullstack.truthlog import TruthRecorder, read_truth, resample
from sitl_harness.truth import TruthPose, truth_key


def _circle_pose(node: str, t: float) -> TruthPose:
    phase = int(node)
    return TruthPose(
        node, t, math.cos(t + phase), math.sin(t + phase), 1.5, t % math.tau - math.pi, 0.1, 0.2
    )


def test_record_read_resample(tmp_path):
    path = tmp_path / "truth.mcap"
    with TruthRecorder(path) as rec:
        for k in range(200):
            t = 10.0 + 0.02 * k
            for node in ("2", "1", "10"):
                rec.record(_circle_pose(node, t), rx_t_s=t + 0.001)
        rec.on_payload(b"not json")
        assert set(rec.latest()) == {"1", "2", "10"}
        assert rec.bad_payloads == 1 and rec.count == 600
    tracks = read_truth(path)
    assert list(tracks) == ["1", "2", "10"]  # numeric order
    tr = tracks["2"]
    assert len(tr.t_s) == 200 and tr.t_s[0] == pytest.approx(10.0)
    assert tr.north_m[5] == pytest.approx(math.cos(10.1 + 2))
    grid = resample(tracks, dt_s=0.05)
    assert grid.pos_ne_m.shape == (len(grid.t_s), 3, 2)
    t = grid.t_s - 0.001
    np.testing.assert_allclose(grid.pos_ne_m[:, 0, 0], np.cos(t + 1), atol=2e-3)
    np.testing.assert_allclose(grid.vel_ne_mps[:, 1], np.tile([0.1, 0.2], (len(t), 1)))


def test_truncated_file_keeps_flushed_part(tmp_path):
    path = tmp_path / "truth.mcap"
    rec = TruthRecorder(path, flush_interval_s=0.5)
    for k in range(100):
        rec.record(_circle_pose("1", 0.1 * k), rx_t_s=0.1 * k)
    # simulate a kill: the file is never finished; chop the tail mid-record as well
    rec._fh.flush()
    data = path.read_bytes()
    rec._fh.close()
    path.write_bytes(data[:-7])
    tracks = read_truth(path)
    assert 50 <= len(tracks["1"].t_s) < 100


def test_resample_refuses_disjoint_tracks(tmp_path):
    path = tmp_path / "truth.mcap"
    with TruthRecorder(path) as rec:
        for k in range(10):
            rec.record(_circle_pose("1", k), rx_t_s=k)
            rec.record(_circle_pose("2", 100 + k), rx_t_s=100 + k)
    with pytest.raises(ValueError, match="overlap"):
        resample(read_truth(path))


def _session(mode: str, endpoint: str, listen: bool) -> zenoh.Session:
    conf = zenoh.Config()
    conf.insert_json5("mode", f'"{mode}"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    key = "listen/endpoints" if listen else "connect/endpoints"
    conf.insert_json5(key, f'["{endpoint}"]')
    return zenoh.open(conf)


def test_attach_records_from_zenoh(tmp_path, tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    router = _session("router", endpoint, listen=True)
    pub_session = _session("peer", endpoint, listen=False)
    try:
        with TruthRecorder(tmp_path / "truth.mcap") as rec:
            rec.attach(router, "t1")
            pub = pub_session.declare_publisher(truth_key("t1", "3"))
            deadline = time.monotonic() + 30
            k = 0
            while rec.count < 20 and time.monotonic() < deadline:
                pub.put(_circle_pose("3", 0.1 * k).encode())
                k += 1
                time.sleep(0.02)
            good = rec.count
            bad = pub_session.declare_publisher(truth_key("t1", "4"))
            while rec.bad_payloads == 0 and time.monotonic() < deadline:
                bad.put(b"garbage")  # counted, not recorded, nothing raised on zenoh's thread
                time.sleep(0.02)
            assert rec.bad_payloads >= 1 and rec.count == good
        assert rec.count >= 20
        tracks = read_truth(tmp_path / "truth.mcap")
        assert sorted(tracks) == ["3"] and len(tracks["3"].t_s) == rec.count
    finally:
        pub_session.close()
        router.close()
