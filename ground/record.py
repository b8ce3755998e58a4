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

import threading
import time
from pathlib import Path
from typing import Any

from companion.jsonsafe import dumps_compact
from companion.mcaplog import JsonMcapWriter
from ground.errors import ReportError

TOPIC_PREFIX = "/mavlink/"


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
            self._log = JsonMcapWriter(self.path, library="swarmlink ground")
        except OSError as exc:
            raise ReportError(f"cannot create the record {self.path}: {exc.strerror}") from exc
        self._offset_ns = time.time_ns() - time.monotonic_ns()
        self._lock = threading.Lock()
        self.flush_interval_s = flush_interval_s
        self._last_flush = time.monotonic()
        self._closed = False

    @property
    def count(self) -> int:
        """Messages recorded so far."""
        return self._log.count

    def write(self, topic: str, record: dict[str, Any]) -> None:
        """Append one JSON record (it carries its monotonic `t_s`)."""
        data = dumps_compact(record).encode()  # bytes as hex, a NaN or infinity as null
        t_ns = self._offset_ns + int(record["t_s"] * 1e9)
        with self._lock:
            if self._closed:
                return
            self._log.write(self._log.channel(topic), t_ns, data)
            now = time.monotonic()
            if now - self._last_flush >= self.flush_interval_s:
                self._log.flush()
                self._last_flush = now

    def message(self, msg: Any, endpoint: str, t_s: float) -> None:
        """Record one MAVLink message."""
        self.write(TOPIC_PREFIX + msg.get_type(), message_record(msg, endpoint, t_s))

    def close(self) -> None:
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._log.close(fsync=False)

    def __enter__(self) -> GroundRecorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
