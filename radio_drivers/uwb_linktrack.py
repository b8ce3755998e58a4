"""UWB radio on a Nooploop LinkTrack module over serial: ranges, RSSI and user data per neighbour.

Spec: `uwb-linktrack:<serial port>[,<baud>]`, e.g. `uwb-linktrack:/dev/ttyUSB0,921600` (921600 is
the module's default; prefer a stable name such as /dev/serial/by-id/...). The module must be set
up (with Nooploop's NAssistant) for distributed ranging with data: it outputs NodeFrame2 or
NodeFrame3 (ranges, first-path and receive power per node) and NodeFrame0 (the data other nodes
sent), see radio_drivers/nlink.py for the layouts and where they are documented.

Each piece of user data becomes one `Frame` from source `"<node id>"` with `range_m` = the newest
range to that node if it is at most `range_max_age_s` old (else None, counted as `unranged`) and
`rssi_dbm` = the receive power of that range. `send` writes the payload to the port, which the
module transmits to the other nodes. The byte stream is resynchronised after garbage or torn
frames; frames with a bad checksum are dropped and counted (`stats.extra["bad_checksum"]`).

A reader thread owns the port. When the device disappears (unplugged, USB reset) the driver logs
it, counts `device_lost`, drops sends meanwhile (counted as `sent_while_down`) and reopens the
same path with exponential back-off; the caller never sees an exception for it.
"""

from __future__ import annotations

import asyncio
import logging
import threading
from typing import Any, Self

import serial

from radio_drivers.base import Capabilities, Frame, RadioDriver
from radio_drivers.errors import RadioLinkError, RadioSpecError
from radio_drivers.nlink import (
    MAX_DATA_BYTES,
    DecoderStats,
    NLinkDecoder,
    NLinkFrame,
    NodeFrame0,
    NodeRange,
)

log = logging.getLogger(__name__)

DEFAULT_BAUD = 921600
READ_CHUNK_BYTES = 4096


class LinkTrackDriver(RadioDriver):
    """A swarm radio on a LinkTrack UWB module: user data in, user data out, range per frame."""

    scheme = "uwb-linktrack"

    def __init__(
        self,
        port: str,
        baudrate: int = DEFAULT_BAUD,
        *,
        range_max_age_s: float = 0.5,
        peer_timeout_s: float = 2.0,
        retry_min_s: float = 0.2,
        retry_max_s: float = 5.0,
        read_timeout_s: float = 0.05,
        **options: Any,
    ) -> None:
        super().__init__(**options)
        if not port:
            raise RadioSpecError("uwb-linktrack spec needs a serial port, e.g. /dev/ttyUSB0")
        if baudrate <= 0:
            raise RadioSpecError(f"baud rate must be positive, got {baudrate}")
        if not 0 < retry_min_s <= retry_max_s:
            raise ValueError("need 0 < retry_min_s <= retry_max_s")
        self.port = port
        self.baudrate = baudrate
        self.range_max_age_s = range_max_age_s
        self.peer_timeout_s = peer_timeout_s
        self.retry_min_s = retry_min_s
        self.retry_max_s = retry_max_s
        self.read_timeout_s = read_timeout_s
        self.node_id: int | None = None  #: this module's id, once it has said so in a frame
        self._serial: serial.Serial | None = None
        self._serial_lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._decoder_stats = DecoderStats()
        self._ranges: dict[int, tuple[float, NodeRange]] = {}
        self._up = asyncio.Event()
        for key in ("device_lost", "reopens", "sent_while_down", "unranged"):
            self.stats.extra[key] = 0
        self._copy_decoder_stats(self._decoder_stats)

    @classmethod
    def from_spec(cls, body: str, **options: Any) -> Self:
        """`<port>[,<baud>]` -> a driver."""
        port, _, baud = body.partition(",")
        if baud:
            try:
                options["baudrate"] = int(baud)
            except ValueError:
                raise RadioSpecError(
                    f"baud rate {baud!r} in uwb-linktrack:{body} is not a number"
                ) from None
        return cls(port.strip(), **options)

    @property
    def capabilities(self) -> Capabilities:
        return Capabilities(
            measures_rssi=True, measures_range=True, max_payload_bytes=MAX_DATA_BYTES
        )

    @property
    def address(self) -> str:
        return str(self.node_id) if self.node_id is not None else self.port

    @property
    def device_up(self) -> bool:
        """True while the serial port is open."""
        return self._up.is_set()

    async def wait_device(self, timeout_s: float) -> None:
        """Wait until the port is (back) open; TimeoutError after `timeout_s`."""
        await asyncio.wait_for(self._up.wait(), timeout_s)

    # ---- life cycle ------------------------------------------------------------------------------

    def _open_port(self) -> serial.Serial:
        return serial.Serial(self.port, self.baudrate, timeout=self.read_timeout_s)

    async def _open(self) -> None:
        loop = asyncio.get_running_loop()
        try:
            self._serial = await loop.run_in_executor(None, self._open_port)
        except (serial.SerialException, OSError, ValueError) as exc:
            raise RadioLinkError(
                f"cannot open LinkTrack port {self.port} at {self.baudrate} baud: {exc} "
                "(is the module plugged in, and may this user open it, e.g. group dialout?)"
            ) from exc
        self._up.set()
        self._thread = threading.Thread(
            target=self._reader, name=f"linktrack {self.port}", daemon=True
        )
        self._thread.start()

    async def _close(self) -> None:
        self._stop.set()
        with self._serial_lock:
            ser = self._serial
        if ser is not None:
            try:
                ser.cancel_read()
            except Exception:  # noqa: BLE001 - closing anyway
                pass
        if self._thread is not None:
            await asyncio.get_running_loop().run_in_executor(None, self._thread.join, 5.0)
        self._drop_port()
        self._up.clear()

    def _drop_port(self) -> None:
        with self._serial_lock:
            ser, self._serial = self._serial, None
        if ser is not None:
            try:
                ser.close()
            except Exception as exc:  # noqa: BLE001 - the device is gone either way
                log.debug("closing %s: %s", self.port, exc)

    # ---- the reader thread -----------------------------------------------------------------------

    def _reader(self) -> None:
        try:
            self._read_loop()
        except Exception as exc:  # noqa: BLE001 - report any bug to the driver's users
            log.exception("LinkTrack reader on %s died", self.port)
            self._call_threadsafe(self.fail, exc)

    def _read_loop(self) -> None:
        decoder = NLinkDecoder(stats=self._decoder_stats)
        delay = self.retry_min_s
        while not self._stop.is_set():
            ser = self._serial
            if ser is None:
                try:
                    ser = self._open_port()
                except (serial.SerialException, OSError) as exc:
                    log.info("LinkTrack %s not back yet: %s", self.port, exc)
                    self._stop.wait(delay)
                    delay = min(2 * delay, self.retry_max_s)
                    continue
                with self._serial_lock:
                    self._serial = ser
                decoder = NLinkDecoder(stats=self._decoder_stats)  # forget a torn frame
                delay = self.retry_min_s
                log.warning("LinkTrack %s is back", self.port)
                self._call_threadsafe(self._on_reopened)
            try:
                chunk = ser.read(max(1, min(ser.in_waiting, READ_CHUNK_BYTES)))
            except (serial.SerialException, OSError, TypeError) as exc:
                if self._stop.is_set():
                    break
                log.warning("LinkTrack %s lost (%s); reopening with back-off", self.port, exc)
                self._drop_port()
                self._call_threadsafe(self._on_lost)
                continue
            if chunk:
                frames = decoder.feed(chunk)
                stats = DecoderStats(**vars(decoder.stats))
                self._call_threadsafe(self._on_frames, frames, self.clock(), stats)

    # ---- on the event loop -----------------------------------------------------------------------

    def _on_lost(self) -> None:
        self._up.clear()
        self.stats.extra["device_lost"] += 1

    def _on_reopened(self) -> None:
        self.stats.extra["reopens"] += 1
        self._up.set()

    def _copy_decoder_stats(self, stats: DecoderStats) -> None:
        self.stats.extra["bad_checksum"] = stats.bad_checksum
        self.stats.extra["malformed"] = stats.malformed
        self.stats.extra["garbage_bytes"] = stats.garbage_bytes
        self.stats.extra["nlink_frames"] = stats.frames

    def _on_frames(self, frames: list[NLinkFrame], rx_time_s: float, stats: DecoderStats) -> None:
        self._copy_decoder_stats(stats)
        for frame in frames:
            self.node_id = frame.node_id
            if isinstance(frame, NodeFrame0):
                for node in frame.nodes:
                    if node.data:
                        self._deliver_data(node.node_id, node.data, rx_time_s, node)
            else:
                for node in frame.nodes:
                    self._ranges[node.node_id] = (rx_time_s, node)
                    self._peer_up(str(node.node_id))
        for node_id, (t, _) in list(self._ranges.items()):
            if rx_time_s - t > self.peer_timeout_s:
                del self._ranges[node_id]
                self._peer_down(str(node_id))

    def _deliver_data(self, node_id: int, data: bytes, rx_time_s: float, raw: Any) -> None:
        ranged = self._ranges.get(node_id)
        range_m = rssi_dbm = None
        if ranged is not None and rx_time_s - ranged[0] <= self.range_max_age_s:
            range_m, rssi_dbm = ranged[1].range_m, ranged[1].rx_rssi_dbm
        else:
            self.stats.extra["unranged"] += 1
        self._deliver(Frame(data, str(node_id), rx_time_s, rssi_dbm, range_m, raw))

    # ---- sending ---------------------------------------------------------------------------------

    def _write(self, payload: bytes) -> bool:
        with self._serial_lock:
            ser = self._serial
            if ser is None:
                return False
            try:
                ser.write(payload)
            except (serial.SerialException, OSError) as exc:
                log.info("write to LinkTrack %s failed: %s", self.port, exc)
                return False
        return True

    async def _send(self, payload: bytes) -> None:
        written = await asyncio.get_running_loop().run_in_executor(None, self._write, payload)
        if not written:
            self.stats.extra["sent_while_down"] += 1
