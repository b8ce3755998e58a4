"""Flight log: MCAP with JSON schemas, read back by `mcap` and by `read_flightlog`, kill-safe."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader

from companion.core.brain import NeighbourDiagnostics
from companion.flightlog import TOPICS, FlightLog, FlightLogError, estimate_record, read_flightlog
from sitl_harness.fullstack.processes import supervised_popen

REPO = Path(__file__).resolve().parents[2]
_JSON_TYPES = {
    "number": (int, float),
    "integer": int,
    "string": str,
    "object": dict,
    "array": list,
    "boolean": bool,
    "null": type(None),
}


def _conforms(value, schema) -> bool:
    types = schema.get("type")
    if types is not None:
        names = types if isinstance(types, list) else [types]
        if not any(
            isinstance(value, _JSON_TYPES[n]) and not (n != "boolean" and isinstance(value, bool))
            for n in names
        ):
            return False
    if isinstance(value, dict):
        if any(k not in value for k in schema.get("required", [])):
            return False
        return all(
            _conforms(value[k], s) for k, s in schema.get("properties", {}).items() if k in value
        )
    if isinstance(value, list) and "items" in schema:
        return all(_conforms(v, schema["items"]) for v in value)
    return True


def _fill(log: FlightLog, n: int) -> None:
    for i in range(n):
        t = 10.0 + 0.1 * i
        log.write(
            "/own_state",
            t,
            {
                "vx_body_mps": 0.5,
                "vy_body_mps": 0.0,
                "yaw_rad": 0.1,
                "height_m": 1.5,
                "north_m": i * 0.05,
                "east_m": 0.0,
                "state_t_s": t - 0.01,
            },
        )
        log.write(
            "/reception",
            t,
            {
                "sender_id": 2,
                "seq": i,
                "rx_time_s": t,
                "rssi_dbm": -60.0,
                "range_m": None,
                "vx_body_mps": 0.1,
                "vy_body_mps": 0.0,
                "yaw_rad": 0.0,
                "height_m": 1.4,
            },
        )
        log.write(
            "/estimate",
            t,
            {
                "sender_id": 2,
                "x_m": 1.0,
                "y_m": -0.5,
                "range_m": 1.1,
                "bearing_rad": -0.46,
                "state": [1.0, -0.5] + [0.0] * 8,
                "variance": [1.0] * 10,
                "cov_xy": 0.0,
            },
        )
        log.write(
            "/command",
            t,
            {
                "vx_body_mps": 0.5,
                "vy_body_mps": 0.0,
                "vn_mps": 0.49,
                "ve_mps": 0.05,
                "yaw_rad": 0.1,
                "rule": "M2",
                "state_age_s": 0.01,
                "clamped": False,
            },
        )
    log.write("/reject", 20.0, {"reason": "auth", "count": 3, "link_address": "zenoh:x/9"})
    log.event(20.0, "link_lost", "no heartbeat", detection_delay_s=0.52)


def test_round_trip_with_mcap_reader_and_schemas(tmp_path):
    path = tmp_path / "f.mcap"
    with FlightLog(path, metadata={"node_id": "1"}, clock_t_s=10.0) as log:
        _fill(log, 30)
        assert log.counts["/command"] == 30
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        assert summary.statistics.message_count == 30 * 4 + 2
        assert {c.topic for c in summary.channels.values()} == set(TOPICS)
        for schema in summary.schemas.values():
            assert schema.encoding == "jsonschema"
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        metadata = list(reader.iter_metadata())
        assert metadata[0].metadata == {"node_id": "1"}
        n = 0
        for schema, channel, message in reader.iter_messages():
            data = json.loads(message.data)
            assert _conforms(data, json.loads(schema.data)), (channel.topic, data)
            n += 1
        assert n == 122
    records = list(read_flightlog(path))
    assert [r.topic for r in records[:4]] == ["/own_state", "/reception", "/estimate", "/command"]
    assert records[-1].data == {
        "t_s": 20.0,
        "kind": "link_lost",
        "message": "no heartbeat",
        "detail": {"detection_delay_s": 0.52},
    }
    assert records[1].data["range_m"] is None
    # log times are wall-clock ns, spaced like the daemon's monotonic stamps
    assert records[4].log_time_ns - records[0].log_time_ns == pytest.approx(1e8, abs=1e3)


def test_the_daemons_estimate_record_keeps_the_variances_and_the_position_block(tmp_path):
    """What the daemon writes per neighbour conforms to the schema and reads back to 1e-6."""
    rng = np.random.default_rng(7)
    a = rng.normal(size=(10, 10))
    P, x = a @ a.T + np.eye(10), rng.normal(size=10) * 3.0
    P[5, 5] = np.nan  # a filter gone bad before its reset: logged as null, not refused
    n = NeighbourDiagnostics(4, 0, x, P, (1.0, 2.0), (0.1, 0.0), 2.24, 1.1, 0.3, 9.5)
    path = tmp_path / "e.mcap"
    with FlightLog(path, clock_t_s=0.0) as log:
        log.write("/estimate", 1.0, estimate_record(n))
    (rec,) = list(read_flightlog(path))
    assert _conforms(rec.data, TOPICS["/estimate"])
    assert rec.data["sender_id"] == 4 and rec.data["x_m"] == 1.0 and rec.data["range_m"] == 2.24
    np.testing.assert_allclose(rec.data["state"], x, rtol=0, atol=5e-7)
    variance = np.array([np.nan if v is None else v for v in rec.data["variance"]])
    np.testing.assert_allclose(variance, P.diagonal(), rtol=0, atol=5e-7)
    assert rec.data["variance"][5] is None
    assert abs(rec.data["cov_xy"] - P[0, 1]) <= 5e-7


def test_non_finite_values_become_null_and_unknown_topic_is_refused(tmp_path):
    with FlightLog(tmp_path / "n.mcap", clock_t_s=0.0) as log:
        log.write("/event", 0.0, {"kind": "x", "detail": {"v": float("nan")}})
        with pytest.raises(FlightLogError, match="unknown flight-log topic"):
            log.write("/nope", 0.0, {})
    (rec,) = read_flightlog(tmp_path / "n.mcap")
    assert rec.data["detail"] == {"v": None}
    with pytest.raises(FlightLogError, match="closed"):
        log.write("/event", 1.0, {"kind": "late"})


def test_every_truncation_reads_back_a_prefix(tmp_path):
    path = tmp_path / "t.mcap"
    log = FlightLog(path, flush_interval_s=0.3, clock_t_s=10.0)
    try:
        _fill(log, 20)
        log.flush()
        data = path.read_bytes()
    finally:
        log.close()
    full = [r.data for r in read_flightlog(path)]
    assert len(full) == 82
    cut_path = tmp_path / "cut.mcap"
    seen = set()
    for cut in range(0, len(data), 23):
        cut_path.write_bytes(data[:cut])
        got = [r.data for r in read_flightlog(cut_path)]
        assert got == full[: len(got)]
        seen.add(len(got))
    assert len(seen) > 3  # chunks every 0.3 s of log time: several prefixes appear
    (tmp_path / "junk.mcap").write_bytes(b"not an mcap file at all")
    with pytest.raises(FlightLogError, match="not an MCAP"):
        list(read_flightlog(tmp_path / "junk.mcap"))


_WRITER = textwrap.dedent(
    """
    import sys, time
    from companion.flightlog import FlightLog
    log = FlightLog(sys.argv[1], flush_interval_s=0.25)
    i = 0
    while True:
        t = time.monotonic()
        log.event(t, "tick", i=i)
        print(f"{i} {t!r}", flush=True)
        i += 1
        time.sleep(0.01)
    """
)


def test_sigkill_loses_at_most_the_flush_interval(tmp_path):
    path = tmp_path / "k.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = supervised_popen(
        [sys.executable, "-c", _WRITER, str(path)], stdout=subprocess.PIPE, text=True, env=env
    )
    try:
        last = None
        for line in proc.stdout:
            last = line.split()
            if int(last[0]) >= 120:
                break
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()
    printed_t = float(last[1])
    ticks = [r.data for r in read_flightlog(path)]
    assert ticks and ticks[0]["detail"]["i"] == 0
    assert [t["detail"]["i"] for t in ticks] == list(range(len(ticks)))
    # by the writer's own clock: what is in the file reaches within one flush interval of
    # the last record it reported written
    assert ticks[-1]["t_s"] >= printed_t - 0.25 - 0.05


_FULL_DISK = textwrap.dedent(
    """
    import resource, signal, sys
    from companion.flightlog import FlightLog
    signal.signal(signal.SIGXFSZ, signal.SIG_IGN)      # writes past the limit fail with EFBIG
    resource.setrlimit(resource.RLIMIT_FSIZE, (6000, 6000))
    log = FlightLog(sys.argv[1], flush_interval_s=0.1, clock_t_s=0.0)
    for i in range(400):
        log.event(0.05 * i, "tick", i=i)
    log.close()
    print(log.failed.errno if log.failed else None, log.dropped, log.counts["/event"])
    """
)


def test_a_failing_disk_stops_recording_not_the_caller(tmp_path):
    path = tmp_path / "full.mcap"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run([sys.executable, "-c", _FULL_DISK, str(path)], capture_output=True,
                         text=True, env=env, timeout=60)  # fmt: skip
    assert out.returncode == 0, out.stderr
    errno_, dropped, written = (int(v) for v in out.stdout.split())
    assert errno_ == 27 and dropped > 0 and written + dropped >= 400  # EFBIG
    assert "recording stops, flying goes on" in out.stderr
    ticks = [r.data["detail"]["i"] for r in read_flightlog(path)]
    assert ticks and ticks == list(range(len(ticks)))  # what reached the disk reads back
    with pytest.raises(FlightLogError, match="cannot write flight log"):
        FlightLog("/dev/full")


def test_a_flood_of_rejects_is_rate_limited_and_every_count_is_kept(tmp_path):
    from collections import Counter

    import numpy as np

    from companion.flightlog import RejectRecorder, reject_counts

    rng = np.random.default_rng(15)
    kinds = [("auth", "bad_tag"), ("auth", "untagged"), ("replay", "replay_duplicate")]
    times = np.sort(rng.uniform(0.0, 2.5, 100_000))
    picks = rng.integers(0, len(kinds), times.size)
    path = tmp_path / "flood.mcap"
    sent: Counter[tuple[str, str]] = Counter()
    running: Counter[str] = Counter()
    with FlightLog(path, clock_t_s=0.0) as log:
        rejects = RejectRecorder(log, per_s=10)
        for t, k in zip(times.tolist(), picks.tolist(), strict=True):
            reason, why = kinds[k]
            sent[reason, why] += 1
            running[reason] += 1
            if rejects.admit(t, reason, why, running[reason], "zenoh:x/9"):
                log.write("/reject", t, {"reason": reason, "why": why, "count": running[reason]})
            if k == 0 and sent[reason, why] % 5000 == 0:
                rejects.flush(t)  # the daemon's flush loop, now and then
        # a trickle after the flood: below the limit, every one in full, no summary
        for i in range(5):
            t = 3.0 + 0.3 * i
            running["length"] += 1
            sent["length", "short"] += 1
            assert rejects.admit(t, "length", "short", running["length"])
            log.write("/reject", t, {"reason": "length", "why": "short", "count": i + 1})
        rejects.close(4.5)
    records = [r.data for r in read_flightlog(path, {"/reject"})]
    # 3 windows (0-1, 1-2, 2-2.5 s) x 3 kinds: 10 in full + 1 summary each, and the trickle
    assert len(records) <= 3 * 3 * 11 + 5, len(records)
    assert reject_counts(path) == sent  # exact, not one lost
    assert reject_counts(path, "why")["bad_tag"] == sent["auth", "bad_tag"]
    summaries = [r for r in records if "suppressed" in r]
    assert rejects.summaries == len(summaries) and rejects.suppressed == sum(
        r["suppressed"] for r in summaries
    )
    assert all(r["first_t_s"] <= r["last_t_s"] <= r["t_s"] for r in summaries)
    last_auth = max((r for r in records if r["reason"] == "auth"), key=lambda r: r["count"])
    assert last_auth["count"] == running["auth"]  # the running count survives summing
    assert not [r for r in summaries if r["reason"] == "length"]
    assert all(_conforms(r, TOPICS["/reject"]) for r in records)
    with pytest.raises(ValueError, match="per_s"):
        RejectRecorder(log, per_s=0)
