"""MAVLink 2 message signing on the autopilot link: the key file, the settings, the timestamps.

A signing key is 32 secret bytes shared by the companion and the autopilot (MAVLink's
SETUP_SIGNING size). The key file holds it as 64 hex digits (comments after `#` and whitespace
are ignored) or as exactly 32 raw bytes, and, like the swarm key, must be `chmod 600`:

    python -c 'import secrets; print(secrets.token_hex(32))' > mavlink.key; chmod 600 mavlink.key

Timestamps follow the MAVLink 2 signing specification: units of 10 microseconds since
2015-01-01 00:00:00 UTC, never decreasing, at least one step per signed packet; a receiver
refuses a packet whose timestamp is not newer than the last one of its stream (link id, system,
component) and a new stream more than one minute behind its own time. The checks themselves run
in `companion.autopilot.codec.MavlinkCodec`.
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass

from companion.autopilot.errors import SigningKeyError
from companion.errors import KeyFileError

__all__ = [
    "KEY_BYTES",
    "NEW_STREAM_WINDOW",
    "SIGNING_EPOCH_UNIX_S",
    "MavlinkSigning",
    "load_signing_key",
    "signing_timestamp",
]

KEY_BYTES = 32
SIGNING_EPOCH_UNIX_S = 1_420_070_400  #: 2015-01-01T00:00:00Z
TICKS_PER_S = 100_000  #: one timestamp tick is 10 microseconds
NEW_STREAM_WINDOW = 60 * TICKS_PER_S  #: a new stream may be at most one minute behind
_HOW = (
    "make one with `python -c 'import secrets; print(secrets.token_hex(32))' > mavlink.key; "
    "chmod 600 mavlink.key` and give the autopilot the same key"
)


def signing_timestamp(unix_s: float) -> int:
    """A wall-clock time as a MAVLink 2 signing timestamp (10 us ticks since 2015-01-01 UTC)."""
    return max(0, int((unix_s - SIGNING_EPOCH_UNIX_S) * TICKS_PER_S))


@dataclass(frozen=True, slots=True)
class MavlinkSigning:
    """How one end of the link signs: the key, whether unsigned packets are refused, the link id.

    With `require=True` every unsigned packet is refused and counted; with `require=False`
    unsigned packets are accepted (and counted), while a signed packet with a wrong signature
    or an old timestamp is refused either way.
    """

    key: bytes
    require: bool = True
    link_id: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.key, bytes) or len(self.key) != KEY_BYTES:
            raise SigningKeyError(f"a MAVLink signing key has {KEY_BYTES} bytes; {_HOW}")
        if not 0 <= self.link_id <= 255:
            raise SigningKeyError(f"signing link id must be 0..255, got {self.link_id}")

    @classmethod
    def from_file(
        cls, path: str | os.PathLike[str], *, require: bool = True, link_id: int = 0
    ) -> MavlinkSigning:
        """Settings with the key read (and its file mode checked) by `load_signing_key`."""
        return cls(load_signing_key(path), require=require, link_id=link_id)

    def __repr__(self) -> str:  # never print the key
        return f"MavlinkSigning(key=<hidden>, require={self.require}, link_id={self.link_id})"


def load_signing_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte key in a key file; SigningKeyError says what is wrong (mode, size, format)."""
    from companion.keys import read_key_file  # the swarm key's rule: chmod 600

    try:
        data = read_key_file(path)
    except KeyFileError as exc:
        raise SigningKeyError(f"MAVLink signing {exc}") from None
    return parse_signing_key(data, str(path))


def parse_signing_key(data: bytes, where: str = "signing key file") -> bytes:
    """The key in a key file's bytes: 64 hex digits (comments, whitespace ignored) or 32 raw."""
    try:
        text = data.decode("ascii")
    except UnicodeDecodeError:
        text = None
    if text is not None:
        digits = "".join(line.split("#", 1)[0] for line in text.splitlines())
        digits = re.sub(r"\s+", "", digits)
        if re.fullmatch(r"[0-9a-fA-F]{64}", digits):
            return bytes.fromhex(digits)
    if len(data) == KEY_BYTES:
        return bytes(data)
    if not data.strip():
        raise SigningKeyError(f"{where} is empty; {_HOW}")
    raise SigningKeyError(
        f"{where} holds neither 64 hex digits nor {KEY_BYTES} raw bytes ({len(data)} bytes); {_HOW}"
    )
