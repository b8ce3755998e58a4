"""MAVLink 2 framing with pymavlink's generated dialect: one encoder, one parser per peer.

Malformed bytes (bad CRC, truncated frames, unknown garbage) never raise: they are counted in
`malformed` and parsing resumes at the next frame. Bytes before a frame's start marker that are
no MAVLink at all (ArduPilot SITL prints its boot console, "Init ArduCopter ...", on SERIAL0)
are counted apart, in `stray` (runs of such bytes, pymavlink's "Bad prefix"). With a
`MavlinkSigning`, every packet sent is signed and every packet received is checked (MAVLink 2
signing, see `companion.autopilot.signing`): refusals are counted per reason in
`signing_stats`, apart from `malformed`. Shared by the client backend and the vehicle.
"""

from __future__ import annotations

import os

os.environ.setdefault("MAVLINK20", "1")  # before importing pymavlink: MAVLink 2 from the start

import hashlib  # noqa: E402
import hmac  # noqa: E402
import struct  # noqa: E402
import time  # noqa: E402
from collections import Counter  # noqa: E402
from collections.abc import Callable, Hashable  # noqa: E402

from pymavlink.dialects.v20 import ardupilotmega as mavlink2  # noqa: E402

from companion.autopilot.signing import (  # noqa: E402
    NEW_STREAM_WINDOW,
    MavlinkSigning,
    signing_timestamp,
)

__all__ = ["SIGNING_REASONS", "MavlinkCodec", "mavlink2"]

#: keys of `MavlinkCodec.signing_stats`: accepted ones first, then the reasons for refusing
SIGNING_REASONS = (
    "signed",  #: good signature, newer timestamp: accepted
    "unsigned_accepted",  #: unsigned, and signing is not required: accepted
    "unsigned",  #: unsigned while signing is required: refused
    "bad_signature",  #: signed with another key, or altered: refused
    "replayed",  #: timestamp not newer than the last of its stream: refused
    "stale_stream",  #: a new stream more than a minute behind our time: refused
)
_INVALID_SIGNATURE = "Invalid signature"  # pymavlink's BAD_DATA reason for a refused packet
_BAD_PREFIX = "Bad prefix"  # pymavlink's BAD_DATA reason for bytes that start no frame
_TIMESTAMP = struct.Struct("<IH")


class _Parser(mavlink2.MAVLink):
    """pymavlink's parser with the codec's signature check (checked before any state moves)."""

    def __init__(self, codec: MavlinkCodec):
        super().__init__(None)
        self.robust_parsing = True
        self._codec = codec
        if codec.signing is not None:
            self.signing = codec._state  # one signing state per codec, shared by all peers
            self.signing.allow_unsigned_callback = codec._unsigned

    def decode(self, msgbuf: bytearray) -> mavlink2.MAVLink_message:
        self._codec._signed_packet = False
        return super().decode(msgbuf)

    def check_signature(self, msgbuf: bytearray, srcSystem: int, srcComponent: int) -> bool:  # noqa: N803
        return self._codec._check_signature(msgbuf, srcSystem, srcComponent)


class MavlinkCodec:
    """Packs outgoing messages as (system, component); parses incoming bytes per peer."""

    def __init__(
        self,
        system: int,
        component: int,
        signing: MavlinkSigning | None = None,
        wall_clock: Callable[[], float] = time.time,
    ):
        self._encoder = mavlink2.MAVLink(None, srcSystem=system, srcComponent=component)
        self._parsers: dict[Hashable, _Parser] = {}
        self.signing = signing
        self._wall_clock = wall_clock
        self._state = self._encoder.signing
        if signing is not None:
            self._state.secret_key = signing.key
            self._state.sign_outgoing = True
            self._state.link_id = signing.link_id
            self._state.timestamp = signing_timestamp(wall_clock())
        self._signed_packet = False
        self.malformed = 0
        self.stray = 0  #: runs of non-MAVLink bytes between frames (console text, line noise)
        self.received = 0
        self.signing_stats: Counter[str] = Counter()

    @property
    def mav(self) -> mavlink2.MAVLink:
        """The encoder: use its `*_encode` methods to build messages for `pack`."""
        return self._encoder

    @property
    def system(self) -> int:
        return self._encoder.srcSystem

    @system.setter
    def system(self, value: int) -> None:
        self._encoder.srcSystem = value

    @property
    def refused(self) -> int:
        """Packets refused by the signature check (every reason)."""
        return sum(n for k, n in self.signing_stats.items() if k not in SIGNING_REASONS[:2])

    def pack(self, msg: mavlink2.MAVLink_message) -> bytes:
        """Serialise one message with the next sequence number (signed when signing is set)."""
        enc = self._encoder
        if self.signing is not None:  # the timestamp follows the clock, and never goes back
            self._state.timestamp = max(self._state.timestamp, self._now())
        buf = msg.pack(enc)
        enc.seq = (enc.seq + 1) % 256
        return buf

    def feed(self, peer: Hashable, data: bytes) -> list[mavlink2.MAVLink_message]:
        """The complete, valid (and, with signing, accepted) messages in `data`."""
        parser = self._parsers.get(peer)
        if parser is None:
            parser = self._parsers[peer] = _Parser(self)
        try:
            msgs = parser.parse_buffer(data) or []
        except Exception:  # pymavlink raises assorted errors on hostile input: drop the buffer
            self.malformed += 1
            self._parsers.pop(peer, None)
            return []
        good = []
        for m in msgs:
            if m.get_type() == "BAD_DATA" or m.get_msgId() < 0:
                reason = getattr(m, "reason", "")
                if reason == _BAD_PREFIX:
                    self.stray += 1
                elif reason != _INVALID_SIGNATURE:  # those are counted apart
                    self.malformed += 1
            else:
                good.append(m)
        self.received += len(good)
        return good

    def drop_peer(self, peer: Hashable) -> None:
        """Forget a peer's partial frame (after a TCP disconnect)."""
        self._parsers.pop(peer, None)

    # -- signing ----------------------------------------------------------------------------

    def _now(self) -> int:
        return signing_timestamp(self._wall_clock())

    def _check_signature(self, msgbuf: bytearray, system: int, component: int) -> bool:
        """The spec's check: signature first, then the stream's timestamp (only then stored)."""
        assert self.signing is not None
        self._signed_packet = True
        state = self._state
        digest = hashlib.sha256(self.signing.key + bytes(msgbuf[:-6])).digest()[:6]
        if not hmac.compare_digest(digest, bytes(msgbuf[-6:])):
            self.signing_stats["bad_signature"] += 1
            return False
        low, high = _TIMESTAMP.unpack(bytes(msgbuf[-12:-6]))
        stamp = low | high << 32
        stream = (msgbuf[-13], system, component)
        last = state.stream_timestamps.get(stream)
        if last is not None and stamp <= last:
            self.signing_stats["replayed"] += 1
            return False
        if last is None and stamp + NEW_STREAM_WINDOW < max(state.timestamp, self._now()):
            self.signing_stats["stale_stream"] += 1
            return False
        state.stream_timestamps[stream] = stamp
        state.timestamp = max(state.timestamp, stamp)
        self.signing_stats["signed"] += 1
        return True

    def _unsigned(self, mav: mavlink2.MAVLink, msg_id: int) -> bool:
        """pymavlink's allow_unsigned_callback: also called for a refused signed packet."""
        if self._signed_packet:
            return False  # a wrong signature is never excused as "unsigned"
        assert self.signing is not None
        if self.signing.require:
            self.signing_stats["unsigned"] += 1
            return False
        self.signing_stats["unsigned_accepted"] += 1
        return True
