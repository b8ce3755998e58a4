"""The companion package's exceptions: one tree, so callers can catch what they can act on.

    CompanionError
    ├── MessageEncodeError (also ValueError)  a message that cannot be sent (NaN, out of range)
    ├── MessageKeyError (also ValueError)     an unusable swarm key
    │   └── KeyFileError                      a key file that is unsafe or unreadable (keys.py)
    └── MessageDecodeError                    received bytes that are not an acceptable message
        ├── MessageLengthError                wrong size for any message of this protocol
        ├── MessageVersionError               a protocol version this build does not speak
        ├── MessageAuthError                  missing, unexpected or wrong authentication tag
        │   └── MessageSenderError            a good tag from a sender id not on the allow-list
        └── MessageReplayError                a sequence number this receiver has already seen
            └── MessageStaleError             a sequence number too far from the wall clock
    ConfigError (also ValueError)             a daemon configuration that cannot be used (config.py)
    DaemonError                               the daemon cannot keep flying (daemon.py)
    └── DaemonStartError                      the daemon cannot start (`swarmlink fly` exits 3)
        └── VehicleNotFoundError              no autopilot heartbeat / position in time

`companion.protocol.decode` raises only `MessageDecodeError` subclasses, whatever bytes it is given.
Each carries a `reason` (one of `companion.protocol.REJECT_REASONS`, e.g. "bad_tag",
"replay_old") for per-reason counting (`companion.protocol.AuthStats`).
Other modules of the package add their branches here.
"""

from __future__ import annotations


class CompanionError(Exception):
    """Base of every error raised by the companion package."""


class MessageEncodeError(CompanionError, ValueError):
    """A NeighbourMessage field is NaN, infinite or outside what the wire format can carry."""


class MessageKeyError(CompanionError, ValueError):
    """A swarm key that is too short or not bytes."""


class KeyFileError(MessageKeyError):
    """A swarm key file that is missing, unsafe (group/others may read it) or malformed."""


class MessageDecodeError(CompanionError):
    """Received bytes that are not an acceptable swarm message (base of the decode errors).

    `reason` names why, for counting: a class default, refined per instance where useful.
    """

    reason = "malformed"

    def __init__(self, message: str, reason: str | None = None) -> None:
        super().__init__(message)
        if reason is not None:
            self.reason = reason


class MessageLengthError(MessageDecodeError):
    """The payload has a length no message of this protocol has."""

    reason = "bad_length"


class MessageVersionError(MessageDecodeError):
    """The payload's version byte names a protocol version this build does not speak."""

    reason = "bad_version"


class MessageAuthError(MessageDecodeError):
    """The tag is wrong, or missing in a keyed swarm, or present in an unkeyed one."""

    reason = "bad_tag"  #: or "untagged" / "unexpected_tag"


class MessageSenderError(MessageAuthError):
    """A correctly tagged message whose sender id is not on the receiver's allow-list."""

    reason = "unknown_sender"


class MessageReplayError(MessageDecodeError):
    """The sender's sequence number was already seen or is too old for the replay window."""

    reason = "replay_duplicate"  #: or "replay_old"


class MessageStaleError(MessageReplayError):
    """The sequence number (which follows the sender's wall clock) is too old or too far ahead.

    What catches a message recorded and re-sent later, after the replay window forgot it.
    """

    reason = "stale"  #: or "future"


class ConfigError(CompanionError, ValueError):
    """A configuration that cannot be used; the message lists `field: problem` lines."""


class DaemonError(CompanionError):
    """The companion daemon cannot start, or cannot keep flying safely."""


class DaemonStartError(DaemonError):
    """Something the daemon needs could not be had at start (log, autopilot, radio, take-off).

    Raised before the daemon commands anything; `swarmlink fly` exits with EXIT_CANNOT_START.
    """


class VehicleNotFoundError(DaemonStartError):
    """No autopilot heartbeat within the connect timeout (wrong endpoint, vehicle off), or no
    position from it within the position timeout."""
