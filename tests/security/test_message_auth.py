"""Who may speak: 24,000 forged, mutated and replayed frames at a running keyed daemon.

A real `Daemon` (in this process, its autopilot the built-in vehicle in another process) listens
on an in-memory radio; the test is the attacker and the genuine neighbours on the same medium,
and advances the wall clock the daemon's codec reads (so freshness is tested deterministically).
Every bad frame's expected refusal reason is known when it is made; the daemon's per-reason
counts must equal them exactly, and its flight log must hold every genuine message and nothing
else. Then the same path without the daemon: rotation keys, allow-list, freshness off/on.
"""

from __future__ import annotations

import asyncio
import bisect
import secrets
import socket
import time
from collections import Counter

import numpy as np
import pytest

from companion import protocol
from companion.config import drone_config
from companion.core.types import NeighbourMessage
from companion.daemon import Daemon
from companion.errors import MessageDecodeError
from companion.flightlog import FlightLog, RejectRecorder, read_flightlog, reject_counts
from companion.keys import SwarmKeys, swarm_codec
from radio_drivers.memory import MemoryMedium
from tests.companion.test_daemon import Procs, procs  # noqa: F401 - the fixture
from tests.conftest import free_port

GENUINE = (2, 3, 4, 5)
ROUND_S = 0.1  #: each genuine neighbour sends once per round of (simulated) wall time
BAD_PER_ROUND = 80
#: 24,000 bad frames, 1,200 genuine: every refusal reason at least ~300 times (what the flood
#: test needs; 100,000 took 70 s on a loaded 2-core machine and tested nothing more)
ROUNDS = 300
ROUNDS_PER_BATCH = 10  #: < the radio queue (1024 frames): the test never overflows it
T0 = 1_800_000_000.0


def expected_reason(frame: bytes) -> str:
    """Why a frame that is not genuine is refused (length, version, tag: in the decoder's order)."""
    if len(frame) not in (protocol.BODY_BYTES, protocol.KEYED_BYTES):
        return "bad_length"
    if frame[0] != protocol.VERSION:
        return "bad_version"
    return "untagged" if len(frame) == protocol.BODY_BYTES else "bad_tag"


class Attacker:
    """Makes each round's genuine frames and 80 bad ones, each with the reason it must fail."""

    def __init__(self, key: bytes, seed: int) -> None:
        self.key, self.wrong = key, secrets.token_bytes(32)
        self.rng = np.random.default_rng(seed)
        self.seq: dict[int, int | None] = dict.fromkeys(GENUINE)
        self.history: list[list[bytes]] = []  #: genuine frames per round
        self.genuine: dict[tuple[int, int], NeighbourMessage] = {}

    def _message(self, sender: int, seq: int) -> NeighbourMessage:
        r = self.rng
        return NeighbourMessage(
            sender,
            seq,
            round(float(r.uniform(-2, 2)), 2),
            round(float(r.uniform(-2, 2)), 2),
            float(r.uniform(-3.1, 3.1)),
            round(float(r.uniform(0, 10)), 2),
            int(r.integers(0, 256)),
        )

    def round(self, k: int, t_s: float) -> list[tuple[bytes, str | None]]:
        genuine = []
        for sender in GENUINE:
            self.seq[sender] = protocol.next_sequence(self.seq[sender], t_s)
            msg = self._message(sender, self.seq[sender])
            self.genuine[(sender, msg.seq)] = msg
            genuine.append(protocol.encode(msg, self.key))
        self.history.append(genuine)
        bad = [self._bad(k, t_s, genuine) for _ in range(BAD_PER_ROUND)]
        out: list[tuple[bytes, str | None]] = [(f, None) for f in genuine] + bad
        # any order: this round's mutations fail on the tag whatever came first, and replays
        # only copy earlier rounds' frames, which were delivered before
        return [out[i] for i in self.rng.permutation(len(out))]

    def _old(self, k: int, lo: int, hi: int) -> bytes | None:
        if k < lo:
            return None
        rounds = self.history[max(0, k - hi) : k - lo + 1]
        frames = rounds[int(self.rng.integers(len(rounds)))]
        return frames[int(self.rng.integers(len(frames)))]

    def _bad(self, k: int, t_s: float, genuine: list[bytes]) -> tuple[bytes, str]:
        r = self.rng
        kind = int(r.integers(10))
        pick = genuine[int(r.integers(len(genuine)))]
        if kind == 0:  # forged with a wrong key, fresh sequence number
            sender = int(r.choice(GENUINE))
            seq = protocol.sequence_start(t_s)
            return protocol.encode(self._message(sender, seq), self.wrong), "bad_tag"
        if kind == 1:  # a random tag on a plausible body
            return pick[:16] + bytes(r.integers(0, 256, 8, dtype=np.uint8)), "bad_tag"
        if kind == 2:  # the genuine body without its tag
            return pick[:16], "untagged"
        if kind == 3:  # mutated: 1-3 bytes changed
            frame = bytearray(pick)
            for pos in r.choice(len(frame), int(r.integers(1, 4)), replace=False):
                frame[pos] ^= int(r.integers(1, 256))
            return bytes(frame), "bad_version" if frame[0] != pick[0] else "bad_tag"
        if kind == 4:  # truncated or extended
            n = int(r.choice([i for i in range(40) if i not in (16, 24)]))
            frame = (pick + bytes(r.integers(0, 256, 16, dtype=np.uint8)))[:n]
            return frame, "bad_length"
        if kind == 5:  # random bytes
            frame = bytes(r.integers(0, 256, int(r.integers(0, 30)), dtype=np.uint8))
            if r.random() < 0.5 and frame:
                frame = bytes([protocol.VERSION]) + frame[1:]
            return frame, expected_reason(frame)
        if kind == 6:  # a genuine frame again, within the window (0.1 .. 1 s later)
            old = self._old(k, 1, 10)
            if old is not None:
                return old, "replay_duplicate"
        if kind == 7:  # recorded and re-sent after the window moved on (3 .. 3.5 s later)
            old = self._old(k, 30, 35)
            if old is not None:
                return old, "replay_old"
        if kind == 8:  # recorded and re-sent much later (8 .. 60 s): freshness
            old = self._old(k, 80, 600)
            if old is not None:
                return old, "stale"
        if kind == 9:  # an insider: the right key, but an id not on the allow-list or a seq
            if r.random() < 0.5:  # ahead of the clock (to poison the replay window)
                msg = self._message(42, protocol.sequence_start(t_s))
                return protocol.encode(msg, self.key), "unknown_sender"
            msg = self._message(int(r.choice(GENUINE)), protocol.sequence_start(t_s + 60.0))
            return protocol.encode(msg, self.key), "future"
        return pick[:16], "untagged"  # an old-frame kind before there is history


def assert_within_reject_budget(records: list[dict], recorder: RejectRecorder) -> None:
    """The /reject records keep the recorder's documented budget, whatever the flood's speed.

    Per (reason, why): windows are rebuilt from the full records' own times (a window starts
    at the first reject `window_s` or more after the previous one started); each holds at most
    `per_s` in full and two summaries, and the total stays within `max_records` of the span
    the rejects took.
    """
    by_kind: dict[tuple[str, str], list[dict]] = {}
    for rec in records:
        by_kind.setdefault((rec["reason"], rec["why"]), []).append(rec)
    for kind, recs in by_kind.items():
        full = sorted(r["t_s"] for r in recs if "suppressed" not in r)
        starts: list[float] = []
        in_window = 0
        for t_s in full:
            if not starts or t_s - starts[-1] >= recorder.window_s:
                starts.append(t_s)
                in_window = 0
            in_window += 1
            assert in_window <= recorder.per_s, (kind, t_s)
        summaries = Counter(
            bisect.bisect_right(starts, r["first_t_s"]) for r in recs if "suppressed" in r
        )
        assert max(summaries.values(), default=0) <= 2, (kind, summaries)
        last_s = max(r.get("last_t_s", r["t_s"]) for r in recs)
        assert len(recs) <= recorder.max_records(last_s - full[0]), (kind, len(recs))


def test_reject_budget_bounds_the_worst_timing(tmp_path):
    """Rejects spaced to open the most windows stay within max_records, and none is lost."""
    path = tmp_path / "budget.mcap"
    times = [w * 1.0 + i * 0.01 for w in range(5) for i in range(10)]  # 5 windows, 10 each
    with FlightLog(path, clock_t_s=0.0) as flog:
        recorder = RejectRecorder(flog, per_s=3, window_s=1.0)
        for n, t_s in enumerate(times, 1):
            if n == 46:  # the caller's flush runs ahead of the last window's frames
                recorder.flush(times[-1] + 1.0)
            if recorder.admit(t_s, "auth", "bad_tag", n):
                flog.write("/reject", t_s, {"reason": "auth", "why": "bad_tag", "count": n})
        recorder.close(times[-1] + 1.0)
    records = [r.data for r in read_flightlog(path, {"/reject"})]
    # 5 windows of 3 in full + 1 summary, and the late frames' second summary in the last
    assert len(records) == 5 * (3 + 1) + 1 <= recorder.max_records(times[-1] - times[0])
    assert_within_reject_budget(records, recorder)
    assert reject_counts(path) == {("auth", "bad_tag"): 50}
    assert recorder.max_records(0.0) == 5 and recorder.max_records(0.999) == 5


async def test_bad_frame_flood_at_a_running_daemon_none_accepted_none_lost(tmp_path, procs):  # noqa: F811
    key = secrets.token_bytes(32)
    key_path = tmp_path / "swarm.key"
    key_path.write_text(f"current {key.hex()}\n")
    key_path.chmod(0o600)
    port = free_port(socket.SOCK_DGRAM)
    procs.vehicle(port)
    medium = f"auth{port}"
    cfg = drone_config(
        1,
        key_file=str(key_path),
        allowed_senders=list(GENUINE),
        max_message_age_s=5.0,
        autopilot={"connection": f"udpout:127.0.0.1:{port}", "connect_timeout_s": 20.0},
        radio={"spec": f"mem:{medium}/1"},
        log={"path": str(tmp_path / "auth.mcap"), "flush_interval_s": 1.0},
        safety={"shutdown_action": "handback"},
    )
    daemon = Daemon(cfg)
    now = [T0]
    daemon.codec.wall_clock = lambda: now[0]  # the wall clock its freshness check reads
    run = asyncio.create_task(daemon.run())
    attacker = Attacker(key, seed=9)
    expected: Counter[str] = Counter()
    sent = genuine_sent = 0
    radio = MemoryMedium.named(medium).radio("air")
    try:
        deadline = time.monotonic() + 60.0
        while not daemon.ready.is_set():
            assert not run.done(), run.result()
            assert time.monotonic() < deadline, "daemon did not start"
            await asyncio.sleep(0.05)
        async with radio:
            for k0 in range(0, ROUNDS, ROUNDS_PER_BATCH):
                for k in range(k0, k0 + ROUNDS_PER_BATCH):
                    now[0] = T0 + k * ROUND_S
                    for frame, reason in attacker.round(k, now[0]):
                        await radio.send(frame)
                        sent += 1
                        if reason is None:
                            genuine_sent += 1
                        else:
                            expected[reason] += 1
                while daemon.codec.stats.accepted + daemon.codec.stats.total_rejected < sent:
                    assert not run.done(), run.result()
                    assert time.monotonic() < deadline + 120, "daemon stopped consuming"
                    await asyncio.sleep(0.001)
                while radio.pending():  # the daemon's own transmissions: not ours to check
                    await radio.recv()
    finally:
        daemon.stop("test over")
        await asyncio.wait_for(run, 30.0)

    assert sum(expected.values()) == ROUNDS * BAD_PER_ROUND == 24_000
    assert daemon.radio is None or daemon.radio.stats.dropped == 0
    stats = daemon.codec.stats
    assert stats.accepted == genuine_sent == len(attacker.genuine) == 1_200  # none lost
    assert dict(stats.rejected) == dict(expected)  # none accepted, each for the right reason
    for reason in protocol.REJECT_REASONS:
        if reason != "unexpected_tag":  # a keyed receiver cannot see that one
            assert expected[reason] > 250, (reason, expected)
    assert daemon.stats.received == 1_200
    assert sum(daemon.stats.rejected.values()) == 24_000
    # the flight log: every genuine message reached the Brain's input, exactly, and nothing else
    log_path = tmp_path / "auth.mcap"
    receptions = [r.data for r in read_flightlog(log_path, {"/reception"})]
    assert len(receptions) == 1_200
    for rec in receptions:
        msg = attacker.genuine[(rec["sender_id"], rec["seq"])]
        assert rec["vx_body_mps"] == pytest.approx(msg.vx_body_mps, abs=0.006)
        assert rec["height_m"] == pytest.approx(msg.height_m, abs=0.006)
        assert rec["flags"] == msg.flags
    assert {(r["sender_id"], r["seq"]) for r in receptions} == set(attacker.genuine)
    whys = reject_counts(log_path, "why")  # records in full + rate-limited summaries
    assert whys == expected
    # a flood fills no disk: the log keeps the recorder's budget over the time the flood took
    # (a rate: a slower machine spreads the same frames over more seconds, more records)
    assert daemon.rejects is not None
    assert_within_reject_budget(
        [r.data for r in read_flightlog(log_path, {"/reject"})], daemon.rejects
    )
    stopping = [
        r.data for r in read_flightlog(log_path, {"/event"}) if r.data["kind"] == "stopping"
    ]
    assert stopping[-1]["detail"]["stats"]["auth"]["bad_tag"] == expected["bad_tag"]


def _m(sender: int, seq: int) -> NeighbourMessage:
    return NeighbourMessage(sender, seq, 0.5, 0.0, 0.1, 1.0, 0)


def test_during_a_changeover_both_keys_verify_and_only_current_signs():
    old, new = secrets.token_bytes(32), secrets.token_bytes(32)
    codec = SwarmKeys(new, old, "previous").codec()
    assert codec.decode(protocol.encode(_m(2, 10), old)).seq == 10
    assert codec.decode(protocol.encode(_m(2, 11), new)).seq == 11
    frame = codec.encode(_m(1, 5))
    assert frame == protocol.encode(_m(1, 5), new)
    with pytest.raises(MessageDecodeError) as err:
        codec.decode(protocol.encode(_m(2, 12), secrets.token_bytes(32)))
    assert err.value.reason == "bad_tag"
    assert codec.stats.as_dict()["accepted"] == 2 and codec.stats.rejected == {"bad_tag": 1}


def test_allow_list_adds_own_id_and_refuses_insiders_with_other_ids(tmp_path):
    key = secrets.token_bytes(16)
    path = tmp_path / "k"
    path.write_text(key.hex())
    path.chmod(0o600)
    codec = swarm_codec(path, node_id=1, allowed_senders=[2, 3])
    assert codec.allowed_senders == {1, 2, 3}
    for sender in (1, 2, 3):
        codec.decode(protocol.encode(_m(sender, 1), key))
    with pytest.raises(MessageDecodeError, match="not on this swarm's allow-list") as err:
        codec.decode(protocol.encode(_m(4, 1), key))
    assert err.value.reason == "unknown_sender"
    assert 4 not in codec.replay  # a refused message leaves no trace in the replay window


def test_a_recording_is_caught_after_a_receiver_restart_only_with_freshness():
    """The honest limit: the replay window alone forgets on restart; freshness does not."""
    key = secrets.token_bytes(32)
    t_rec = T0
    recording = [protocol.encode(_m(2, protocol.sequence_start(t_rec) + i), key) for i in range(5)]
    later = [T0 + 30.0]
    restarted = protocol.SwarmCodec(key)  # a fresh window, no freshness
    assert [restarted.decode(f).seq for f in recording]  # accepted once more: the limit
    strict = protocol.SwarmCodec(
        key, freshness=protocol.Freshness(5.0), wall_clock=lambda: later[0]
    )
    for frame in recording:
        with pytest.raises(MessageDecodeError, match=r"made (29\.9|30\.0) s ago") as err:
            strict.decode(frame)
        assert err.value.reason == "stale"
    later[0] = t_rec + 4.0  # within max_age_s of the original: still accepted (documented)
    assert strict.decode(recording[0]).sender_id == 2


def test_sender_sequence_follows_the_wall_clock_and_stays_monotonic():
    seq = protocol.next_sequence(None, T0)
    assert seq == protocol.sequence_start(T0)
    burst = [seq]
    for _ in range(100):  # a burst faster than 32/s runs ahead, one by one
        burst.append(protocol.next_sequence(burst[-1], T0))
    assert burst == list(range(seq, seq + 101))
    assert protocol.next_sequence(burst[-1], T0 + 60.0) == protocol.sequence_start(T0 + 60.0)
    wrap = protocol.SEQ_MODULUS - 1
    assert protocol.next_sequence(wrap, 0.0) == 0  # wraps, stays newer (serial arithmetic)
    assert protocol.seq_age_s(protocol.sequence_start(T0), T0 + 2.0) == pytest.approx(2.0)
    assert protocol.seq_age_s(protocol.sequence_start(T0 + 2.0), T0) == pytest.approx(-2.0)
    with pytest.raises(ValueError, match="max_age_s"):
        protocol.Freshness(0.0)
