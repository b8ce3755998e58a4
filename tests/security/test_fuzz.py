"""Fuzz in the suite (hypothesis, a smaller number than the tool scripts/fuzz_protocol.py).

Whatever bytes arrive: the message decoder raises only MessageDecodeError (with a known reason),
the NLink frame parser only NLinkFormatError, the NLink stream decoder nothing, and the key file
parser only KeyFileError. Inputs are random and mutated valid ones, including ones signed with
the key (an insider's) so the checks after the tag are reached.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from companion import protocol
from companion.core.types import NeighbourMessage
from companion.errors import KeyFileError, MessageDecodeError
from companion.keys import parse_swarm_keys
from radio_drivers import nlink
from radio_drivers.nlink import NLinkDecoder, NLinkFormatError

KEY, OLD = bytes(range(32)), bytes(range(100, 116))
T0 = 1_800_000_000.0
FUZZ = settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])


def _codec(now_s: float) -> protocol.SwarmCodec:
    return protocol.SwarmCodec(
        KEY,
        accept=(OLD,),
        allowed_senders={1, 2, 3},
        freshness=protocol.Freshness(5.0, 5.0),
        wall_clock=lambda: now_s,
    )


messages = st.builds(
    NeighbourMessage,
    st.integers(0, 65535),
    st.integers(protocol.sequence_start(T0 - 20), protocol.sequence_start(T0 + 20)),
    st.floats(-327, 327),
    st.floats(-327, 327),
    st.floats(-1e6, 1e6),
    st.floats(-327, 327),
    st.integers(0, 255),
)


@st.composite
def mutated(draw: st.DrawFn, base: bytes) -> bytes:
    """`base` with a few overwrites, insertions and deletions."""
    buf = bytearray(base)
    for _ in range(draw(st.integers(1, 4))):
        op = draw(st.integers(0, 2))
        at = draw(st.integers(0, len(buf)))
        if op == 0 and at < len(buf):
            buf[at] = draw(st.integers(0, 255))
        elif op == 1:
            buf[at:at] = draw(st.binary(min_size=1, max_size=8))
        else:
            del buf[at : at + draw(st.integers(1, 8))]
    return bytes(buf)


@st.composite
def message_inputs(draw: st.DrawFn) -> bytes:
    kind = draw(st.integers(0, 3))
    if kind == 0:
        return draw(st.binary(max_size=40))
    msg = draw(messages)
    frame = protocol.encode(msg, draw(st.sampled_from([None, KEY, OLD, bytes(16)])))
    if kind == 1:
        return frame
    frame = draw(mutated(frame))
    if kind == 3 and len(frame) >= protocol.BODY_BYTES:  # an insider signs the mutation
        body = frame[: protocol.BODY_BYTES]
        frame = body + protocol._tag(KEY, body)
    return frame


@FUZZ
@given(st.lists(message_inputs(), min_size=1, max_size=5), st.floats(-15, 15))
def test_message_decoder_raises_only_its_typed_error(frames, dt_s):
    codec = _codec(T0 + dt_s)
    for frame in frames:
        try:
            msg = codec.decode(frame)
        except MessageDecodeError as exc:
            assert exc.reason in protocol.REJECT_REASONS
            continue
        assert msg.sender_id in {1, 2, 3}
        assert abs(protocol.seq_age_s(msg.seq, T0 + dt_s)) <= 5.0
    stats = codec.stats
    assert stats.accepted + stats.total_rejected == len(frames)
    for frame in frames:  # and the plain function, unkeyed and keyed, without the extras
        for key in (None, KEY, [KEY, OLD]):
            try:
                protocol.decode(frame, key)
            except MessageDecodeError:
                pass


@st.composite
def nlink_frames(draw: st.DrawFn) -> bytes:
    count = draw(st.integers(0, 4))
    mark = draw(st.sampled_from(list(nlink.Mark)))
    if mark is nlink.Mark.NODE_FRAME0:
        nodes = tuple(
            nlink.NodeData(draw(st.integers(0, 255)), draw(st.binary(max_size=20)))
            for _ in range(count)
        )
        return nlink.build_frame(nlink.NodeFrame0(draw(st.integers(0, 255)), nodes))
    ranges = tuple(
        nlink.NodeRange(
            draw(st.integers(0, 255)),
            draw(st.floats(0, 8000)),
            draw(st.floats(-127, 0)),
            draw(st.floats(-127, 0)),
        )
        for _ in range(count)
    )
    cls = nlink.NodeFrame2 if mark is nlink.Mark.NODE_FRAME2 else nlink.NodeFrame3
    return nlink.build_frame(cls(draw(st.integers(0, 255)), ranges))


@st.composite
def nlink_inputs(draw: st.DrawFn) -> bytes:
    kind = draw(st.integers(0, 2))
    if kind == 0:
        data = draw(st.binary(max_size=300))
    else:
        data = draw(mutated(draw(nlink_frames())))
    if draw(st.booleans()) and len(data) >= 5:  # repair header, length and checksum
        buf = bytearray(data)
        buf[0], buf[2], buf[3] = nlink.HEADER, len(buf) & 0xFF, len(buf) >> 8
        buf[-1] = nlink.checksum(buf[:-1])
        data = bytes(buf)
    return data


@FUZZ
@given(st.lists(nlink_inputs(), min_size=1, max_size=4), st.data())
def test_nlink_parser_raises_only_its_typed_error_and_the_stream_never(inputs, data):
    whole, split = NLinkDecoder(), NLinkDecoder()
    got_whole, got_split = [], []
    for buf in inputs:
        try:
            nlink.parse_frame(buf)
        except NLinkFormatError:
            pass
        got_whole += whole.feed(buf)
        cut = data.draw(st.integers(0, len(buf)))
        got_split += split.feed(buf[:cut]) + split.feed(buf[cut:])
    # where the wire cuts a buffer changes nothing: the same frames as fed whole (repr: NaN)
    assert [repr(f) for f in got_split] == [repr(f) for f in got_whole]
    assert split.stats == whole.stats


@FUZZ
@given(st.one_of(st.binary(max_size=200), st.text(max_size=200).map(str.encode)))
def test_key_file_parser_raises_only_key_file_error(data):
    try:
        keys = parse_swarm_keys(data)
    except KeyFileError:
        return
    assert 16 <= len(keys.current) <= 64


def test_valid_frames_from_the_corpus_still_parse():
    """The fuzzers' valid seeds are valid (otherwise they would fuzz nothing deep)."""
    frame = protocol.encode(NeighbourMessage(2, protocol.sequence_start(T0), 1, 0, 0, 1, 0), KEY)
    assert _codec(T0).decode(frame).sender_id == 2
    nf = nlink.build_frame(nlink.NodeFrame3(1, (nlink.NodeRange(2, 3.5, -80, -79),)))
    assert nlink.parse_frame(nf).nodes[0].range_m == pytest.approx(3.5)
    assert len(NLinkDecoder().feed(nf)) == 1


def test_the_fuzzing_tool_runs_clean_on_a_small_budget():
    """scripts/fuzz_protocol.py (the long fuzz, run by hand): the tool itself works."""
    root = Path(__file__).resolve().parents[2]
    done = subprocess.run(
        [sys.executable, str(root / "scripts" / "fuzz_protocol.py"), "--inputs", "3000"],
        cwd=root, capture_output=True, text=True, timeout=60, check=True,
    )  # fmt: skip
    report = json.loads(done.stdout)
    assert report["inputs"] == 3000 and report["crashes"] == 0, report
    assert set(report["targets"]) == {"message", "nlink_frame", "nlink_stream"}
