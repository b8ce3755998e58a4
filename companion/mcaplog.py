"""One MCAP file of JSON messages, as the flight log, the ground's record and the truth log
write them: zstd chunks, a channel (and its JSON schema) registered on a topic's first message,
messages numbered in order, `flush` closing the chunk so a kill loses at most what came since."""

from __future__ import annotations

import contextlib
import json
import os
from collections.abc import Mapping
from pathlib import Path
from typing import IO, Any

from mcap.writer import CompressionType, Writer

CHUNK_BYTES = 256 * 1024  #: a chunk is written (and readable after a crash) when this full


class JsonMcapWriter:
    """Writes `path` (created with its folders, truncated). Not thread-safe: a writer shared by
    threads is held under its owner's lock. OSError from the disk reaches the caller, which
    says what failed in its own words."""

    def __init__(
        self, path: str | Path, library: str, metadata: Mapping[str, str] | None = None
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._file: IO[bytes] = open(self.path, "wb")  # noqa: SIM115 - closed in close()
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=CHUNK_BYTES)
        self._writer.start(profile="", library=library)
        if metadata:
            self._writer.add_metadata("swarmlink", {str(k): str(v) for k, v in metadata.items()})
        self._channels: dict[str, int] = {}
        self._schemas: dict[str, int] = {}
        self.count = 0  #: messages written
        self.closed = False

    @property
    def file(self) -> IO[bytes]:
        """The open file (to simulate a kill in tests: flush and close it unfinished)."""
        return self._file

    def channel(self, topic: str, schema: Mapping[str, Any] | None = None) -> int:
        """The channel id of `topic`, registered (with `schema`, a JSON schema whose `title`
        names it) the first time it is asked for."""
        channel_id = self._channels.get(topic)
        if channel_id is None:
            schema_id = 0
            if schema is not None:
                title = str(schema["title"])
                schema_id = self._schemas.get(title, 0)
                if not schema_id:
                    schema_id = self._writer.register_schema(
                        name=title, encoding="jsonschema", data=json.dumps(schema).encode()
                    )
                    self._schemas[title] = schema_id
            channel_id = self._writer.register_channel(topic, "json", schema_id)
            self._channels[topic] = channel_id
        return channel_id

    def write(self, channel_id: int, log_time_ns: int, data: bytes) -> None:
        """Append one message (its publish time is its log time)."""
        self.count += 1
        self._writer.add_message(channel_id, log_time_ns, data, log_time_ns, sequence=self.count)

    def flush(self) -> None:
        """Close the current chunk and hand everything to the OS (survives a SIGKILL)."""
        self._writer.flush()

    def close(self, fsync: bool = True) -> None:
        """Write the summary (index, statistics), fsync and close; idempotent. The file is
        closed even when finishing fails, and that first error is the one raised."""
        if self.closed:
            return
        self.closed = True
        try:
            self._writer.finish()
            self._file.flush()
            if fsync:
                os.fsync(self._file.fileno())
        except BaseException:
            with contextlib.suppress(OSError):
                self._file.close()
            raise
        self._file.close()

    def abort(self) -> None:
        """Close the file without its summary (after a disk error: what was flushed stays
        readable, as after a kill); idempotent."""
        if self.closed:
            return
        self.closed = True
        self._file.close()
