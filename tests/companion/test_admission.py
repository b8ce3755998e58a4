"""FrameAdmission alone: which frames become Receptions, and how every other one is counted and
logged (a real codec with a key, a real flight log; frames built by hand)."""

from __future__ import annotations

import secrets
from collections import Counter

from companion import protocol
from companion.admission import FrameAdmission
from companion.core.sanity import SanityLimits
from companion.core.types import NeighbourMessage
from companion.flightlog import FlightLog, RejectRecorder, read_flightlog, reject_counts
from companion.stats import DaemonStats
from radio_drivers.base import Frame

ME = 1


def _msg(sender: int, seq: int, speed_mps: float = 0.5) -> NeighbourMessage:
    return NeighbourMessage(sender, seq, speed_mps, 0.0, 0.3, 1.0)


def _admission(tmp_path, key: bytes, per_s: int = 20):
    log = FlightLog(tmp_path / "a.mcap", clock_t_s=0.0)
    stats, rejects = DaemonStats(), RejectRecorder(log, per_s=per_s)
    admission = FrameAdmission(
        protocol.SwarmCodec(key), ME, SanityLimits(), stats=stats, flightlog=log, rejects=rejects
    )
    return admission, stats, log, rejects


def _frame(payload: bytes, t_s: float = 1.0, **measured) -> Frame:
    return Frame(payload, "link-5", t_s, **measured)


def test_good_frames_become_receptions_and_the_others_are_counted_by_reason(tmp_path):
    key = secrets.token_bytes(32)
    admission, stats, log, _ = _admission(tmp_path, key)
    good, forger = protocol.SwarmCodec(key), protocol.SwarmCodec(secrets.token_bytes(32))
    seq = protocol.sequence_start(1_000.0)
    first = good.encode(_msg(5, seq))
    frames = [
        _frame(first, rssi_dbm=-60.0),
        _frame(good.encode(_msg(ME, seq))),  # our own message heard back
        _frame(forger.encode(_msg(5, seq + 1))),  # auth
        _frame(protocol.encode(_msg(5, seq + 2))),  # untagged: auth
        _frame(first),  # replay
        _frame(first[:-3]),  # length
        _frame(bytes([9]) + first[1:]),  # version
        _frame(good.encode(_msg(5, seq + 3, speed_mps=80.0))),  # authentic but absurd
        _frame(good.encode(_msg(5, seq + 4)), rssi_dbm=60.0),  # an RSSI no radio measures
        _frame(good.encode(_msg(6, seq + 5)), t_s=2.0, range_m=2.5),
    ]
    got = admission.admit(frames)
    assert [
        (r.message.sender_id, r.message.seq, r.rx_time_s, r.rssi_dbm, r.range_m) for r in got
    ] == [
        (5, seq, 1.0, -60.0, None),
        (6, seq + 5, 2.0, None, 2.5),
    ]
    want = Counter(auth=2, replay=1, length=1, version=1, implausible=2)
    assert stats.rejected == want and stats.own_echoes == 1 and stats.received == 2
    log.close()
    assert reject_counts(tmp_path / "a.mcap", "reason") == want
    records = [r.data for r in read_flightlog(tmp_path / "a.mcap", {"/reject"})]
    assert all(r["link_address"] == "link-5" for r in records)
    implausible = [r for r in records if r["reason"] == "implausible"]
    assert [r["count"] for r in implausible] == [1, 2] and "sender 5" in implausible[0]["message"]


def test_a_flood_is_counted_in_full_but_logged_at_the_recorders_rate(tmp_path):
    admission, stats, log, rejects = _admission(tmp_path, secrets.token_bytes(32), per_s=3)
    forger = protocol.SwarmCodec(secrets.token_bytes(32))
    seq = protocol.sequence_start(1_000.0)
    flood = [_frame(forger.encode(_msg(5, seq + i)), t_s=1.0 + i / 1000) for i in range(50)]
    assert admission.admit(flood) == []
    assert stats.rejected == Counter(auth=50)
    rejects.close(2.0)  # as the daemon does before its log closes
    log.close()
    records = [r.data for r in read_flightlog(tmp_path / "a.mcap", {"/reject"})]
    assert len(records) == 3 + 1  # three in full, then one summary of the other 47
    assert records[-1]["suppressed"] == 47 and records[-1]["count"] == 50
    assert reject_counts(tmp_path / "a.mcap", "reason") == Counter(auth=50)
