"""Swarm key files: load them safely, and rotate keys without grounding the swarm.

A key file must be a regular file that neither group nor others may read or write
(`chmod 600`); anything else is refused with a message that says how to fix it. Two formats:

- **hex text** (what `python -c 'import secrets; print(secrets.token_hex(32))'` prints). Either
  one key on its own (whitespace inside it is ignored), or labelled lines for a changeover:

      # swarmlink swarm key (chmod 600); '#' starts a comment
      current  5f0c...e1   # signs what this drone sends, and verifies
      previous 9a1b...07   # verifies only, while the others still sign with it

  Labels are `current` (exactly one) and at most one of `previous` / `next`: a receiver
  accepts two keys at most. Every key has 16 to 64 bytes (32 is good).
- **raw bytes**: a file holding anything but printable ASCII is the key itself, 16 to 64 bytes
  (e.g. `head -c 32 /dev/urandom > swarm.key`). A raw file holds one key: no rotation.

Rotation, with every drone reachable in turn (each step is a file edit and a daemon restart;
a drone in any step talks to drones in the neighbouring step):

1. make the new key; on every drone add `next <new>` (all still sign with the old one);
2. on every drone make it `current <new>` and the old one `previous <old>` (drones already
   switched sign with the new key; the others still verify it thanks to step 1);
3. on every drone remove the `previous` line.

Start a step on any drone only once the step before is done on all of them: drones two steps
apart may share no key.
"""

from __future__ import annotations

import os
import stat
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path

from companion import protocol
from companion.errors import KeyFileError

MAX_KEY_BYTES = 64
LABELS = ("current", "previous", "next")
_PRINTABLE = frozenset(range(0x20, 0x7F)) | {0x09, 0x0A, 0x0D}


@dataclass(frozen=True, slots=True)
class SwarmKeys:
    """The keys of one drone: `current` signs and verifies; `other` (if any) only verifies."""

    current: bytes
    other: bytes | None = None
    other_label: str | None = None  #: "previous" or "next"

    @property
    def accepted(self) -> tuple[bytes, ...]:
        """Every key a receiver accepts, current first."""
        return (self.current,) if self.other is None else (self.current, self.other)

    def codec(self, **options: object) -> protocol.SwarmCodec:
        """A SwarmCodec that signs with `current` and accepts both keys (options as SwarmCodec)."""
        accept = () if self.other is None else (self.other,)
        return protocol.SwarmCodec(self.current, accept=accept, **options)  # type: ignore[arg-type]


def check_key_file_mode(path: Path) -> os.stat_result:
    """Refuse a path that is missing, not a regular file, or open to group/others."""
    try:
        st = path.stat()
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror}") from exc
    if not stat.S_ISREG(st.st_mode):
        raise KeyFileError(f"key file {path} is not a regular file")
    if st.st_mode & 0o077:
        raise KeyFileError(
            f"key file {path} has mode {stat.S_IMODE(st.st_mode):04o}: group/others may read "
            f"it; run `chmod 600 {path}`"
        )
    return st


def read_key_file(path: str | os.PathLike[str]) -> bytes:
    """A key file's bytes, its mode checked first (chmod 600): the rule of every key file here
    (the swarm keys, a MAVLink signing key); KeyFileError says what is wrong and where."""
    path = Path(path)
    check_key_file_mode(path)
    try:
        return path.read_bytes()
    except OSError as exc:
        raise KeyFileError(f"cannot read key file {path}: {exc.strerror}") from exc


def load_swarm_keys(path: str | os.PathLike[str]) -> SwarmKeys:
    """Read a key file (mode checked first); KeyFileError says what is wrong and where."""
    return parse_swarm_keys(read_key_file(path), str(path))


def parse_swarm_keys(data: bytes, where: str = "key file") -> SwarmKeys:
    """The keys in a key file's bytes (format in the module docstring)."""
    if not data.strip():
        raise KeyFileError(f"{where} is empty; put a key in it: {_HOW}")
    if any(b not in _PRINTABLE for b in data):
        return SwarmKeys(_sized(data, f"{where} (raw bytes)"))
    text = data.decode("ascii")
    lines = [line.split("#", 1)[0].strip() for line in text.splitlines()]
    lines = [line for line in lines if line]
    if not any(line.split()[0].lower() in LABELS for line in lines):
        return SwarmKeys(_hex("".join("".join(lines).split()), where))
    found: dict[str, bytes] = {}
    for number, line in enumerate(lines, 1):
        parts = line.split()
        label = parts[0].lower()
        if label not in LABELS or len(parts) != 2:
            raise KeyFileError(
                f"{where}: line {number} should be `<current|previous|next> <hex key>`, "
                f"got {line[:20]!r}..."
            )
        if label in found:
            raise KeyFileError(f"{where}: more than one `{label}` key")
        found[label] = _hex(parts[1], f"{where} ({label})")
    if "current" not in found:
        raise KeyFileError(f"{where}: no `current` key (the one this drone signs with)")
    if "previous" in found and "next" in found:
        raise KeyFileError(
            f"{where}: both `previous` and `next`; a changeover accepts two keys at most "
            "(finish one rotation before starting the next)"
        )
    label = "previous" if "previous" in found else "next" if "next" in found else None
    other = found.get(label) if label else None
    if other == found["current"]:
        raise KeyFileError(f"{where}: the `{label}` key is the same as `current`")
    return SwarmKeys(found["current"], other, label)


_HOW = "`python -c 'import secrets; print(secrets.token_hex(32))' > swarm.key; chmod 600 swarm.key`"


def _hex(text: str, where: str) -> bytes:
    try:
        key = bytes.fromhex(text)
    except ValueError:
        raise KeyFileError(f"{where} must hold the key as hex digits (make one: {_HOW})") from None
    return _sized(key, where)


def _sized(key: bytes, where: str) -> bytes:
    if not protocol.MIN_KEY_BYTES <= len(key) <= MAX_KEY_BYTES:
        raise KeyFileError(
            f"{where} holds a key of {len(key)} bytes; use {protocol.MIN_KEY_BYTES} to "
            f"{MAX_KEY_BYTES} random bytes (32 is good)"
        )
    return key


def swarm_codec(
    key_file: str | os.PathLike[str] | None,
    *,
    node_id: int | None = None,
    allowed_senders: Iterable[int] | None = None,
    max_message_age_s: float | None = None,
) -> protocol.SwarmCodec:
    """The codec a daemon's config asks for: keys from `key_file` (None: unkeyed), the optional
    sender allow-list (this drone's own id is added, so its echoes are not counted as unknown)
    and the optional freshness rule (`max_message_age_s` either way of this clock)."""
    allowed = None
    if allowed_senders is not None:
        allowed = set(allowed_senders) | ({node_id} if node_id is not None else set())
    freshness = None
    if max_message_age_s is not None:
        freshness = protocol.Freshness(max_message_age_s, max_message_age_s)
    options = {"allowed_senders": allowed, "freshness": freshness}
    if key_file is None:
        return protocol.SwarmCodec(None, **options)  # type: ignore[arg-type]
    return load_swarm_keys(key_file).codec(**options)
