"""The MAVLink codec: round trip, per-peer reassembly, malformed bytes counted and survived."""

from __future__ import annotations

import random

from companion.autopilot.codec import MavlinkCodec, mavlink2


def _heartbeat(codec: MavlinkCodec) -> bytes:
    return codec.pack(codec.mav.heartbeat_encode(2, 12, 1, 6 << 16, 4))


def test_round_trip_is_mavlink2_with_increasing_sequence() -> None:
    tx, rx = MavlinkCodec(7, 1), MavlinkCodec(1, 191)
    frames = [_heartbeat(tx) for _ in range(3)]
    assert all(f[0] == 0xFD for f in frames)  # MAVLink 2 start byte
    msgs = rx.feed("a", b"".join(frames))
    assert [m.get_seq() for m in msgs] == [0, 1, 2]
    assert {(m.get_srcSystem(), m.get_srcComponent()) for m in msgs} == {(7, 1)}
    assert msgs[0].custom_mode == 6 << 16 and rx.malformed == 0


def test_frames_split_across_chunks_reassemble_per_peer() -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 191)
    a, b = _heartbeat(tx), _heartbeat(tx)
    assert rx.feed("p1", a[:5]) == [] and rx.feed("p2", b[:7]) == []
    assert len(rx.feed("p1", a[5:])) == 1 and len(rx.feed("p2", b[7:])) == 1


def test_garbage_and_corruption_are_counted_and_parsing_resumes() -> None:
    tx, rx = MavlinkCodec(1, 1), MavlinkCodec(2, 191)
    rng = random.Random(4)
    good = _heartbeat(tx)
    corrupt = bytearray(_heartbeat(tx))
    corrupt[-3] ^= 0xFF  # payload byte: the CRC no longer matches
    noise = bytes(rng.randrange(256) for _ in range(300))
    msgs = rx.feed("x", good + bytes(corrupt) + noise)
    msgs += rx.feed("x", b"\x00" * 300 + _heartbeat(tx) + _heartbeat(tx))
    assert rx.malformed >= 2
    assert sum(m.get_type() == "HEARTBEAT" for m in msgs) >= 2
    assert all(m.get_type() != "BAD_DATA" for m in msgs)
    assert isinstance(msgs[0], mavlink2.MAVLink_heartbeat_message)


def test_console_text_before_mavlink_is_stray_not_malformed() -> None:
    """ArduPilot SITL prints its boot console on SERIAL0 before MAVLink starts: those bytes
    start no frame (stray), they are not broken frames (malformed)."""
    sender, receiver = MavlinkCodec(1, 1), MavlinkCodec(1, 191)
    heartbeat = sender.pack(sender.mav.heartbeat_encode(2, 3, 0, 0, 3))
    data = b"\n\nInit ArduCopter V4.7.0-dev\n\nFree RAM: 131072\n" + heartbeat
    msgs = receiver.feed("ap", data)
    assert [m.get_type() for m in msgs] == ["HEARTBEAT"]
    assert receiver.stray >= 1 and receiver.malformed == 0
    broken = bytearray(sender.pack(sender.mav.heartbeat_encode(2, 3, 0, 0, 3)))
    broken[-1] ^= 0xFF  # a frame with a bad checksum is malformed
    receiver.feed("ap", bytes(broken) + heartbeat)
    assert receiver.malformed == 1
