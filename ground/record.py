"""`swarmlink ground --record FILE`: everything the ground saw, in one MCAP (opens in Foxglove).

Topics (JSON messages, readable with `companion.flightlog.read_flightlog`):

- `/mavlink/<TYPE>`: every MAVLink message heard, on any endpoint: `t_s` (the ground's
  monotonic clock at reception), `endpoint`, `sysid`, `compid`, and the message's fields as
  pymavlink names them (bytes as hex);
- `/ground/event`: what the operator was told (vehicle found/lost/back, companion texts);
- `/ground/sent`: what the ground sent (commands, parameter sets) and the answers.

Chunks go to the OS at least every `flush_interval_s`: a crash of the ground tool loses at most
that much, and a killed recording reads back up to its last chunk. Messages from many endpoint
threads may arrive at once: writes are serialised by a lock.
"""

from __future__ import annotations

import json
import math
import threading
import time
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

from ground.errors import ReportError

TOPIC_PREFIX = "/mavlink/"


def _clean(value: Any) -> Any:
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, bytes | bytearray):
        return value.hex()
    if isinstance(value, dict):
        return {str(k): _clean(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_clean(v) for v in value]
    return value


def _hex(value: Any) -> str:
    if isinstance(value, bytes | bytearray):
        return value.hex()
    raise TypeError(f"cannot record a {type(value).__name__}")


#: one encoder for every record: `json.dumps` with options builds a new one per call
_ENCODER = json.JSONEncoder(separators=(",", ":"), allow_nan=False, default=_hex)


def message_record(msg: Any, endpoint: str, t_s: float) -> dict[str, Any]:
    """The JSON body of one MAVLink message as it is recorded (cleaned when it is written):
    the fields `msg.to_dict()` gives, read straight from the message (no copy to pop from)."""
    record = {
        "t_s": t_s,
        "endpoint": endpoint,
        "sysid": msg.get_srcSystem(),
        "compid": msg.get_srcComponent(),
    }
    fields = getattr(msg, "_fieldnames", None)
    if fields is None:  # not a generated pymavlink message (BAD_DATA and the like)
        record.update(msg.to_dict())
        record.pop("mavpackettype", None)
        return record
    for name in fields:
        value = getattr(msg, name)
        if isinstance(value, bytes):  # as pymavlink's format_attr: text without its padding
            value = value.decode(errors="backslashreplace").rstrip("\x00")
        record[name] = value
    return record


class GroundRecorder:
    """An MCAP file of everything seen; `close()` (or the context manager) writes its index."""

    def __init__(self, path: str | Path, flush_interval_s: float = 1.0) -> None:
        self.path = Path(path)
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        except OSError as exc:
            raise ReportError(f"cannot create the record {self.path}: {exc.strerror}") from exc
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
        self._writer.start(profile="", library="swarmlink ground")
        self._offset_ns = time.time_ns() - time.monotonic_ns()
        self._channels: dict[str, int] = {}
        self._lock = threading.Lock()
        self._seq = 0
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self.count = 0
        self._closed = False

    def write(self, topic: str, record: dict[str, Any]) -> None:
        """Append one JSON record (it carries its monotonic `t_s`)."""
        try:  # fast path: finite numbers, text, lists (bytes as hex)
            text = _ENCODER.encode(record)
        except ValueError:  # a NaN or infinity somewhere: written as null
            text = json.dumps(_clean(record), separators=(",", ":"))
        data = text.encode()
        t_ns = self._offset_ns + int(record["t_s"] * 1e9)
        with self._lock:
            if self._closed:
                return
            channel = self._channels.get(topic)
            if channel is None:
                channel = self._channels[topic] = self._writer.register_channel(topic, "json", 0)
            self._seq += 1
            self._writer.add_message(channel, t_ns, data, t_ns, sequence=self._seq)
            self.count += 1
            now = time.monotonic()
            if now - self._last_flush >= self.flush_interval_s:
                self._writer.flush()
                self._file.flush()
                self._last_flush = now

    def message(self, msg: Any, endpoint: str, t_s: float) -> None:
        """Record one MAVLink message."""
        self.write(TOPIC_PREFIX + msg.get_type(), message_record(msg, endpoint, t_s))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.finish()
            self._file.close()

    def __enter__(self) -> GroundRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
