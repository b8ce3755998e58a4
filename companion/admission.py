"""Which received frames reach the Brain: decode, authenticate, drop own echoes, refuse the absurd.

`FrameAdmission.admit(frames)` turns a burst of radio frames into Receptions. A frame is refused
(counted in `stats.rejected` per reason, and logged on /reject, rate-limited by the
RejectRecorder so a flood cannot fill the log) when it does not decode or authenticate
(length, version, auth, replay, malformed) or when it is well-formed and authentic but says
something physically absurd (`implausible`, `companion.core.sanity`). The daemon's own messages
heard back are dropped and counted as echoes.
"""

from __future__ import annotations

from companion.core.sanity import SanityLimits, measurement_problem, message_problem
from companion.core.types import Reception
from companion.errors import (
    MessageAuthError,
    MessageDecodeError,
    MessageLengthError,
    MessageReplayError,
    MessageVersionError,
)
from companion.flightlog import FlightLog, RejectRecorder
from companion.protocol import SwarmCodec
from companion.stats import DaemonStats
from radio_drivers.base import Frame

_REJECT_REASONS: tuple[tuple[type[MessageDecodeError], str], ...] = (
    (MessageLengthError, "length"),
    (MessageVersionError, "version"),
    (MessageAuthError, "auth"),
    (MessageReplayError, "replay"),
)


def reject_reason(exc: MessageDecodeError) -> str:
    """The /reject reason of a decode error: length, version, auth, replay or malformed."""
    for cls, reason in _REJECT_REASONS:
        if isinstance(exc, cls):
            return reason
    return "malformed"


class FrameAdmission:
    """Decides, frame by frame, what the Brain may hear; counts and logs what it may not."""

    def __init__(
        self,
        codec: SwarmCodec,
        node_id: int,
        limits: SanityLimits,
        *,
        stats: DaemonStats,
        flightlog: FlightLog,
        rejects: RejectRecorder,
    ) -> None:
        self.codec = codec
        self.node_id = node_id
        self.limits = limits
        self._stats = stats
        self._log = flightlog
        self._rejects = rejects

    def admit(self, frames: list[Frame]) -> list[Reception]:
        """The receptions among `frames` (in order); every other frame is counted."""
        receptions = []
        for frame in frames:
            reception = self._admit_one(frame)
            if reception is not None:
                receptions.append(reception)
        return receptions

    def _admit_one(self, frame: Frame) -> Reception | None:
        try:
            msg = self.codec.decode(frame.payload)
        except MessageDecodeError as exc:
            reason = reject_reason(exc)
            self._reject(frame, reason, exc.reason, str(exc))
            return None
        if msg.sender_id == self.node_id:
            self._stats.own_echoes += 1
            return None
        problem = message_problem(msg, self.limits) or measurement_problem(
            frame.rssi_dbm, frame.range_m, self.limits
        )
        if problem is not None:  # well-formed and authentic, but physically absurd
            self._reject(frame, "implausible", problem, (
                f"sender {msg.sender_id} seq {msg.seq}: v=({msg.vx_body_mps}, "
                f"{msg.vy_body_mps}) yaw={msg.yaw_rad} h={msg.height_m} "
                f"rssi={frame.rssi_dbm} range={frame.range_m}"
            ))  # fmt: skip
            return None
        self._stats.received += 1
        return Reception(msg, frame.rx_time_s, frame.rssi_dbm, frame.range_m)

    def _reject(self, frame: Frame, reason: str, why: str, message: str) -> None:
        counts = self._stats.rejected
        counts[reason] += 1
        if not self._rejects.admit(frame.rx_time_s, reason, why, counts[reason], frame.source):
            return  # a flood: counted in the next summary record
        self._log.write("/reject", frame.rx_time_s, {
            "reason": reason, "count": counts[reason], "link_address": frame.source,
            "message": message, "why": why,
        })  # fmt: skip
