"""The swarm message on the air: a fixed binary layout that fits one legacy BLE advertisement.

Layout, version 1 (little-endian, 16 bytes of body, then an optional 8-byte tag: 24 bytes keyed):

    offset size type    field          resolution / range
    0      1    uint8   version        1
    1      1    uint8   flags          MessageFlags bits (airborne, estimate ok, armed, ...)
    2      2    uint16  sender_id      0 .. 65535 (the drone's swarm id)
    4      4    uint32  seq            0 .. 2**32-1, serial-number arithmetic (RFC 1982)
    8      2    int16   vx_body        0.01 m/s, -327.68 .. 327.67 m/s (body frame, x forward)
    10     2    int16   vy_body        0.01 m/s, -327.68 .. 327.67 m/s (body frame, y right)
    12     2    uint16  yaw            2*pi/65536 rad (0.0055 deg); any finite yaw is wrapped;
                                       decoded into [-pi, pi)
    14     2    int16   height         0.01 m, -327.68 .. 327.67 m (up)
    16     8    bytes   tag            HMAC-SHA256(key, bytes 0..15) truncated to 8 bytes;
                                       present if and only if the swarm has a key

A receiver with a key rejects untagged messages and a receiver without one rejects tagged ones
(a swarm is keyed or it is not: a mix is a configuration error, reported as MessageAuthError).

Who may speak, checked in this order (each refusal is one typed error with a `reason`, counted
per reason by `AuthStats`; the names are `REJECT_REASONS`):

1. length and version (`bad_length`, `bad_version`);
2. the tag (`untagged`, `unexpected_tag`, `bad_tag`). During a key changeover a receiver accepts
   a tag made with any of its keys (current + previous or next, see companion/keys.py); a sender
   always signs with its current key;
3. the sender id against an optional allow-list (`unknown_sender`): a key holder with an id the
   swarm does not have;
4. freshness (`stale`, `future`), optional: senders number their messages from the wall clock
   (`next_sequence`: never less than `sequence_start(now)`, 32 per second), so a receiver whose
   clock agrees within a few seconds refuses a message whose sequence number says it was made
   more than `Freshness.max_age_s` ago. This is what catches a message recorded and re-sent
   later once the replay window has forgotten it (after a receiver restart, or after the
   neighbour timed out and was forgotten);
5. the replay window (`replay_duplicate`, `replay_old`): per sender the newest sequence number
   and a bitmap of the 64 before it, so reordered messages are accepted once and repeats or
   ones that fell out of the window are refused. Only a message that passed 1-4 is recorded.

Limits, honestly: without freshness a recording is accepted again by a receiver that has no state
for its sender (just started, or forgot it), once; with freshness that stays possible within
`max_age_s` of the original, and freshness needs clocks agreeing within a few seconds (GPS or
NTP) and senders that average at most 32 messages per second. Nothing here stops a relay that
re-transmits genuine messages live elsewhere (a wormhole): the message is genuine, only the RSSI
it is heard with is not. The tag is 64 bits: forging one blindly takes about 2**63 tries.
"""

from __future__ import annotations

import enum
import hashlib
import hmac
import math
import numbers
import struct
import time
from collections import Counter
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field

from numpy import bool_ as np_bool

from companion.core.types import NeighbourMessage
from companion.errors import (
    MessageAuthError,
    MessageDecodeError,
    MessageEncodeError,
    MessageKeyError,
    MessageLengthError,
    MessageReplayError,
    MessageSenderError,
    MessageStaleError,
    MessageVersionError,
)

VERSION = 1
_BODY = struct.Struct("<BBHIhhHh")
BODY_BYTES = _BODY.size  #: 16
TAG_BYTES = 8
KEYED_BYTES = BODY_BYTES + TAG_BYTES  #: 24, the most a message ever takes
MIN_KEY_BYTES = 16

VELOCITY_RESOLUTION_MPS = 0.01
HEIGHT_RESOLUTION_M = 0.01
YAW_RESOLUTION_RAD = 2.0 * math.pi / 65536
SEQ_MODULUS = 2**32
SEQ_PER_S = 32  #: sequence numbers per second of wall time (`sequence_start`)

#: every reason a message is refused, in the order the checks run
REJECT_REASONS = (
    "bad_length",
    "bad_version",
    "untagged",
    "unexpected_tag",
    "bad_tag",
    "unknown_sender",
    "stale",
    "future",
    "replay_duplicate",
    "replay_old",
)

#: what `decode` accepts as a key: None (unkeyed swarm), one key, or the keys accepted in turn
KeyArg = bytes | bytearray | Sequence[bytes] | None


class MessageFlags(enum.IntFlag):
    """Status bits a drone announces about itself (byte 1 of the message)."""

    NONE = 0
    AIRBORNE = 1 << 0  #: in the air (not landed)
    ESTIMATE_OK = 1 << 1  #: its own velocity/height estimate is healthy
    ARMED = 1 << 2  #: motors armed
    AVOIDING = 1 << 3  #: currently following an avoidance (M2) command
    LOW_BATTERY = 1 << 4  #: about to land


def _check_key(key: bytes | None) -> bytes | None:
    if key is None:
        return None
    if not isinstance(key, bytes | bytearray):
        raise MessageKeyError(f"swarm key must be bytes, got {type(key).__name__}")
    if len(key) < MIN_KEY_BYTES:
        raise MessageKeyError(
            f"swarm key has {len(key)} bytes; use at least {MIN_KEY_BYTES} random bytes "
            "(e.g. `python -c 'import secrets; print(secrets.token_hex(32))'`)"
        )
    return bytes(key)


def _tag(key: bytes, body: bytes) -> bytes:
    return hmac.new(key, body, hashlib.sha256).digest()[:TAG_BYTES]


def _int_field(name: str, value: object, lo: int, hi: int) -> int:
    if isinstance(value, bool | np_bool) or not isinstance(value, numbers.Integral):
        raise MessageEncodeError(f"{name} must be an integer, got {value!r}")
    value = int(value)
    if not lo <= value <= hi:
        raise MessageEncodeError(f"{name}={value} outside {lo} .. {hi}")
    return value


def _finite(name: str, value: object) -> float:
    if isinstance(value, bool | np_bool) or not isinstance(value, numbers.Real):
        raise MessageEncodeError(f"{name} must be a finite number, got {value!r}")
    out = float(value)
    if not math.isfinite(out):
        raise MessageEncodeError(f"{name} must be a finite number, got {value!r}")
    return out


def _fixed_field(name: str, value: object, resolution: float) -> int:
    value = _finite(name, value)
    q = round(value / resolution)
    if not -32768 <= q <= 32767:
        lo, hi = -32768 * resolution, 32767 * resolution
        raise MessageEncodeError(f"{name}={value} outside {lo:.2f} .. {hi:.2f}")
    return q


def _check_keys(key: KeyArg) -> tuple[bytes, ...]:
    """The keys of a `KeyArg` as a tuple (empty for an unkeyed swarm), each checked."""
    if key is None:
        return ()
    if isinstance(key, bytes | bytearray):
        return (_check_key(key),)  # type: ignore[return-value]
    if isinstance(key, str) or not isinstance(key, Sequence):
        raise MessageKeyError(f"swarm key must be bytes or a sequence of them, got {key!r:.40}")
    keys = tuple(_check_key(k) for k in key)
    if not keys or any(k is None for k in keys):
        raise MessageKeyError("a sequence of swarm keys must hold at least one key and no None")
    return keys  # type: ignore[return-value]


def encode(message: NeighbourMessage, key: KeyArg = None) -> bytes:
    """Pack a message (16 bytes, or 24 with the tag); refuses bad values.

    With several keys (a changeover), the first one signs.
    """
    keys = _check_keys(key)
    yaw = _finite("yaw_rad", message.yaw_rad)
    yaw_q = round((yaw % (2.0 * math.pi)) / YAW_RESOLUTION_RAD) % 65536
    body = _BODY.pack(
        VERSION,
        _int_field("flags", message.flags, 0, 255),
        _int_field("sender_id", message.sender_id, 0, 65535),
        _int_field("seq", message.seq, 0, SEQ_MODULUS - 1),
        _fixed_field("vx_body_mps", message.vx_body_mps, VELOCITY_RESOLUTION_MPS),
        _fixed_field("vy_body_mps", message.vy_body_mps, VELOCITY_RESOLUTION_MPS),
        yaw_q,
        _fixed_field("height_m", message.height_m, HEIGHT_RESOLUTION_M),
    )
    return body if not keys else body + _tag(keys[0], body)


def decode(
    payload: bytes,
    key: KeyArg = None,
    replay: ReplayWindow | None = None,
    *,
    allowed_senders: frozenset[int] | None = None,
    freshness: Freshness | None = None,
    now_unix_s: float | None = None,
) -> NeighbourMessage:
    """Unpack and check a message; raises only MessageDecodeError subclasses, whatever the bytes.

    `key` may be several keys (any of them verifies). The checks run in the module docstring's
    order; with `replay`, the sender's sequence number is recorded once every other check passed.
    `freshness` needs `now_unix_s` (the receiver's wall clock).
    """
    return _decode(payload, _check_keys(key), replay, allowed_senders, freshness, now_unix_s)


def _decode(
    payload: object,
    keys: tuple[bytes, ...],
    replay: ReplayWindow | None,
    allowed_senders: frozenset[int] | None,
    freshness: Freshness | None,
    now_unix_s: float | None,
) -> NeighbourMessage:
    if not isinstance(payload, bytes | bytearray | memoryview):
        raise MessageLengthError(f"payload is not bytes: {type(payload).__name__}")
    data = bytes(payload)
    if len(data) not in (BODY_BYTES, KEYED_BYTES):
        raise MessageLengthError(
            f"message of {len(data)} bytes; expected {BODY_BYTES} (unkeyed) "
            f"or {KEYED_BYTES} (keyed)"
        )
    if data[0] != VERSION:
        raise MessageVersionError(f"message version {data[0]}; this build speaks {VERSION}")
    body, tag = data[:BODY_BYTES], data[BODY_BYTES:]
    if not keys and tag:
        raise MessageAuthError(
            "tagged message but this receiver has no swarm key", "unexpected_tag"
        )
    if keys:
        if not tag:
            raise MessageAuthError("untagged message in a keyed swarm", "untagged")
        good = False
        for k in keys:  # every key is tried (no early exit), so timing says nothing
            good |= hmac.compare_digest(tag, _tag(k, body))
        if not good:
            raise MessageAuthError("bad authentication tag (wrong key or tampered message)")
    _, flags, sender_id, seq, vx_q, vy_q, yaw_q, height_q = _BODY.unpack(body)
    if allowed_senders is not None and sender_id not in allowed_senders:
        raise MessageSenderError(f"sender id {sender_id} is not on this swarm's allow-list")
    if freshness is not None:
        if now_unix_s is None:
            raise MessageStaleError("freshness check without the receiver's wall clock")
        freshness.check(sender_id, seq, now_unix_s)
    if replay is not None:
        replay.check(sender_id, seq)
    yaw = yaw_q * YAW_RESOLUTION_RAD
    if yaw >= math.pi:
        yaw -= 2.0 * math.pi
    return NeighbourMessage(
        sender_id=sender_id,
        seq=seq,
        vx_body_mps=vx_q * VELOCITY_RESOLUTION_MPS,
        vy_body_mps=vy_q * VELOCITY_RESOLUTION_MPS,
        yaw_rad=yaw,
        height_m=height_q * HEIGHT_RESOLUTION_M,
        flags=flags,
    )


def sequence_start(unix_time_s: float) -> int:
    """A first sequence number that grows with wall time (32 per second), so restarts look new.

    Valid while the sender sends at most 32 messages per second on average.
    """
    return int(unix_time_s * SEQ_PER_S) % SEQ_MODULUS


def next_sequence(previous: int | None, unix_time_s: float) -> int:
    """The sequence number after `previous`: one more, but never behind the wall clock.

    Keeps a sender's numbers within a tick of `sequence_start(now)` (at up to 32 messages per
    second), which is what lets receivers check freshness.
    """
    now = sequence_start(unix_time_s)
    if previous is None:
        return now
    following = (previous + 1) % SEQ_MODULUS
    return now if seq_newer(now, following) else following


def seq_age_s(seq: int, unix_time_s: float) -> float:
    """How long ago (s, negative: ahead) a wall-clock-numbered `seq` was made, seen at a time."""
    diff = (sequence_start(unix_time_s) - seq) % SEQ_MODULUS
    if diff >= SEQ_MODULUS // 2:
        diff -= SEQ_MODULUS
    return diff / SEQ_PER_S


@dataclass(frozen=True, slots=True)
class Freshness:
    """The freshness rule: a message's sequence number must say it was made within these bounds.

    `max_age_s` bounds how late a recording can be re-sent (and must exceed clock offset plus
    delivery delay); `max_ahead_s` allows for a sender's clock running ahead (and for a sender
    bursting above 32 messages per second for a while).
    """

    max_age_s: float = 5.0
    max_ahead_s: float = 5.0

    def __post_init__(self) -> None:
        for name in ("max_age_s", "max_ahead_s"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"Freshness.{name}={value!r} must be a number > 0")

    def check(self, sender_id: int, seq: int, now_unix_s: float) -> None:
        """MessageStaleError if `seq` is older than `max_age_s` or over `max_ahead_s` ahead."""
        age_s = seq_age_s(seq, now_unix_s)
        if age_s > self.max_age_s:
            raise MessageStaleError(
                f"sender {sender_id} seq {seq} was made {age_s:.1f} s ago (limit "
                f"{self.max_age_s:g} s): recorded and re-sent, or that sender's clock is behind",
                "stale",
            )
        if -age_s > self.max_ahead_s:
            raise MessageStaleError(
                f"sender {sender_id} seq {seq} is {-age_s:.1f} s ahead of this clock (limit "
                f"{self.max_ahead_s:g} s): a clock out of sync, or a sender above 32 msg/s",
                "future",
            )


def seq_newer(a: int, b: int) -> bool:
    """True when sequence number `a` comes after `b` in serial-number arithmetic (RFC 1982)."""
    diff = (a - b) % SEQ_MODULUS
    return 0 < diff < SEQ_MODULUS // 2


@dataclass(slots=True)
class _SenderState:
    newest: int
    seen: int  #: bit i set: newest - i was seen (bit 0 is newest itself)


class ReplayWindow:
    """Per-sender anti-replay state: each sequence number once, within `size` of the newest."""

    def __init__(self, size: int = 64) -> None:
        if not 1 <= size <= 1024:
            raise ValueError(f"replay window size {size} outside 1 .. 1024")
        self.size = size
        self._senders: dict[int, _SenderState] = {}

    def check(self, sender_id: int, seq: int) -> None:
        """Record `seq` from `sender_id`; MessageReplayError if it is a repeat or too old."""
        state = self._senders.get(sender_id)
        if state is None:
            self._senders[sender_id] = _SenderState(newest=seq, seen=1)
            return
        if seq_newer(seq, state.newest):
            shift = (seq - state.newest) % SEQ_MODULUS
            seen = (state.seen << shift) | 1 if shift < self.size else 1
            state.newest, state.seen = seq, seen & ((1 << self.size) - 1)
            return
        back = (state.newest - seq) % SEQ_MODULUS
        if back >= self.size:
            raise MessageReplayError(
                f"sender {sender_id} seq {seq} is {back} behind its newest {state.newest} "
                f"(window {self.size}): replayed or from before a restart",
                "replay_old",
            )
        if state.seen >> back & 1:
            raise MessageReplayError(
                f"sender {sender_id} seq {seq} already received", "replay_duplicate"
            )
        state.seen |= 1 << back

    def forget(self, sender_id: int) -> None:
        """Drop what is known about a sender (e.g. when its neighbour slot is released)."""
        self._senders.pop(sender_id, None)

    def __contains__(self, sender_id: int) -> bool:
        return sender_id in self._senders


@dataclass
class AuthStats:
    """Per-reason counts of what a receiver refused, and how many it accepted.

    The daemon puts these in its flight log and stats; `radio scan` shows them per source.
    """

    accepted: int = 0
    rejected: Counter[str] = field(default_factory=Counter)

    def count(self, error: MessageDecodeError) -> str:
        """Count one refusal; returns its reason."""
        self.rejected[error.reason] += 1
        return error.reason

    @property
    def total_rejected(self) -> int:
        return sum(self.rejected.values())

    def as_dict(self) -> dict[str, int]:
        """{"accepted": n, <every reason>: n} with zeros, for logs and JSON."""
        out = {"accepted": self.accepted}
        out.update({reason: self.rejected.get(reason, 0) for reason in REJECT_REASONS})
        out.update({r: n for r, n in self.rejected.items() if r not in out})
        return out


class SwarmCodec:
    """What a daemon needs to encode and decode: the keys, the checks, the replay window, counts.

    `key` signs and verifies; `accept` are further keys that only verify (a changeover, see
    companion/keys.py). `allowed_senders` (None: anyone with the key) and `freshness` (None: off;
    it reads `wall_clock`, Unix seconds) are the optional checks of the module docstring.
    """

    def __init__(
        self,
        key: bytes | None = None,
        window: int = 64,
        *,
        accept: Iterable[bytes] = (),
        allowed_senders: Iterable[int] | None = None,
        freshness: Freshness | None = None,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        self.key = _check_key(key)
        extra = tuple(_check_key(k) for k in accept)
        if extra and self.key is None:
            raise MessageKeyError("keys to accept given but no current key to sign with")
        self.keys: tuple[bytes, ...] = (
            () if self.key is None else (self.key, *(k for k in extra if k != self.key))
        )  # type: ignore[assignment]
        self.allowed_senders = None if allowed_senders is None else frozenset(allowed_senders)
        self.freshness = freshness
        self.wall_clock = wall_clock
        self.replay = ReplayWindow(window)
        self.stats = AuthStats()

    def encode(self, message: NeighbourMessage) -> bytes:
        return encode(message, self.key)

    def decode(self, payload: bytes) -> NeighbourMessage:
        """Decode and check one payload; counts the outcome in `stats`, raises as `decode`."""
        now = self.wall_clock() if self.freshness is not None else None
        try:
            msg = _decode(
                payload, self.keys, self.replay, self.allowed_senders, self.freshness, now
            )
        except MessageDecodeError as exc:
            self.stats.count(exc)
            raise
        self.stats.accepted += 1
        return msg
