"""MAVLink endpoints of the ground tool: their spellings, and links that come and go.

`parse_endpoint` takes what a user types, in pymavlink's or MAVSDK's spelling, and gives the
pymavlink connection string:

- listen on a UDP port (telemetry radio, router, SITL out): `udpin:0.0.0.0:14550`,
  `udpin://:14550`, `udp://:14550`;
- send to a UDP port (a vehicle's udpin): `udpout:10.0.0.5:14550`, `udpout://10.0.0.5:14550`;
- connect to a TCP server (SITL): `tcp:127.0.0.1:5760`, `tcpout://...`, `tcp://...`;
- accept one TCP client: `tcpin:0.0.0.0:5760`, `tcpin://0.0.0.0:5760`;
- a serial port at a baud rate: `/dev/ttyUSB0,57600`, `serial:///dev/ttyUSB0:57600`.

`EndpointLink` runs one endpoint in a thread: it (re)opens it with back-off, hands every
message it receives to a callback, sends for the ground tool, and says when it went down or came
back. A link that cannot open (a TCP server not up yet, a serial adapter unplugged) is retried;
only a spelling error or a UDP port that cannot be bound stops the tool (EndpointError).
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from companion.autopilot import connection
from companion.autopilot.errors import EndpointError

log = logging.getLogger(__name__)

GCS_SYSTEM_ID = 255  #: the ground tool's MAVLink identity (a GCS)
GCS_COMPONENT_ID = 190  #: MAV_COMP_ID_MISSIONPLANNER
BACKOFF_S = (0.5, 1.0, 2.0, 5.0)  #: waits between attempts to (re)open an endpoint
DEFAULT_BAUD = 57_600
UDP_RCVBUF_BYTES = 4 << 20  #: asked of the kernel (it may cap it at net.core.rmem_max)


@dataclass(frozen=True, slots=True)
class Endpoint:
    """One endpoint: what the user typed, the pymavlink URL, and how it behaves."""

    spec: str
    url: str  #: pymavlink connection string
    kind: str  #: the pymavlink scheme of `url`: "udpin", "udpout", "tcp", "tcpin" or "serial"
    baud: int = DEFAULT_BAUD

    @property
    def listens(self) -> bool:
        """True when it waits for the other side (it can only send after hearing a packet)."""
        return self.kind in ("udpin", "tcpin")


def parse_endpoint(spec: str) -> Endpoint:
    """The Endpoint `spec` names (pymavlink or MAVSDK spelling); EndpointError if none. The
    spelling is the autopilot link's (`companion.autopilot.connection`): one parser for both."""
    link = connection.parse_endpoint(spec)
    if link.kind == "serial":
        return Endpoint(spec, link.device, "serial", link.baud)
    url = link.pymavlink()
    return Endpoint(spec, url, url.partition(":")[0])


def check_bindable(endpoint: Endpoint) -> None:
    """For a listening UDP/TCP endpoint: EndpointError now if its address cannot be bound."""
    if endpoint.kind not in ("udpin", "tcpin"):
        return
    host, _, port = endpoint.url.partition(":")[2].rpartition(":")
    kind = socket.SOCK_DGRAM if endpoint.kind == "udpin" else socket.SOCK_STREAM
    try:
        with socket.socket(socket.AF_INET, kind) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind((host, int(port)))
    except OSError as exc:
        raise EndpointError(
            f"endpoint {endpoint.spec!r}: cannot listen on {host}:{port}: {exc.strerror}"
        ) from None


def _counting_post(conn: Any) -> Callable[[Any], None]:
    """A stand-in for pymavlink's `post_message` that keeps only its loss count.

    pymavlink's own files every message into per-system state, copying each one with an
    instance field (a NAMED_VALUE_FLOAT per name): over a third of the cost of receiving a
    message, for state the ground never reads (it keeps its own `SwarmView`). What stays:
    `mav_count` and `mav_loss` (sequence gaps per source), as pymavlink counts them, and an
    (empty) entry per system, without which `recv_match` drops that system's messages.
    """
    from pymavlink.mavutil import mavfile_state

    last_seq: dict[tuple[int, int], int] = conn.last_seq
    systems: dict[int, Any] = conn.sysid_state

    def post(msg: Any) -> None:
        sysid = msg.get_srcSystem()
        if sysid not in systems:
            systems[sysid] = mavfile_state()
        if msg.get_msgId() < 0:  # BAD_DATA and unknown messages carry no sequence
            return
        src = (sysid, msg.get_srcComponent())
        seq, prev = msg.get_seq(), last_seq.get(src)
        if prev is not None:
            conn.mav_loss += (seq - prev - 1) % 256
        last_seq[src] = seq
        conn.mav_count += 1

    return post


#: callback(endpoint link, message, receive time by time.monotonic())
OnMessage = Callable[["EndpointLink", Any, float], None]
#: callback(endpoint link, up: bool, why)
OnState = Callable[["EndpointLink", bool, str], None]


class EndpointLink:
    """One endpoint, kept open by a thread; messages go to `on_message` (from that thread)."""

    def __init__(
        self,
        endpoint: Endpoint,
        on_message: OnMessage,
        on_state: OnState | None = None,
        *,
        heartbeat_s: float = 1.0,
        signing_key: bytes | None = None,
    ) -> None:
        self.endpoint = endpoint
        #: MAVLink 2 signing key (32 bytes): sign what is sent, check what is heard (None: off)
        self.signing_key = signing_key
        self.on_message = on_message
        self.on_state = on_state
        self.heartbeat_s = heartbeat_s
        self.up: bool | None = None  #: None until the first attempt to open it
        self.opened = 0  #: how many times it was opened
        self.received = 0
        self.bad_bytes = 0  #: bytes pymavlink could not parse (garbage on the port)
        self._conn: Any = None
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"mav:{endpoint.spec}", daemon=True)

    @property
    def name(self) -> str:
        return self.endpoint.spec

    def start(self) -> EndpointLink:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        self._thread.join(5.0)
        self._close_conn()

    def send(self, build: Callable[[Any], Any]) -> bool:
        """Send `build(mav)` (e.g. `lambda mav: mav.command_long_encode(...)`); False if down."""
        with self._lock:
            conn = self._conn
            if conn is None or not self.up:
                return False
            try:
                conn.mav.send(build(conn.mav))
                return True
            except OSError as exc:  # an unplugged serial port, a reset TCP connection
                log.warning("%s: send failed: %s", self.name, exc)
                return False

    # -- the thread ---------------------------------------------------------------------------

    def _open(self) -> Any:
        os.environ.setdefault("MAVLINK20", "1")
        from pymavlink import mavutil

        ep = self.endpoint
        kwargs: dict[str, Any] = {
            "source_system": GCS_SYSTEM_ID,
            "source_component": GCS_COMPONENT_ID,
            "autoreconnect": False,
        }
        if ep.kind == "serial":
            kwargs["baud"] = ep.baud
        conn = mavutil.mavlink_connection(ep.url, **kwargs)
        conn.robust_parsing = True
        conn.post_message = _counting_post(conn)
        sock = getattr(conn, "port", None)
        if ep.kind in ("udpin", "udpout") and isinstance(sock, socket.socket):
            # 20 drones send ~2,500 datagrams/s: the default buffer overflows in a short stall
            # of this process, and what overflows is lost (answers to our commands among them)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, UDP_RCVBUF_BYTES)
        if self.signing_key is not None:  # a vehicle that enforces signing refuses the unsigned
            conn.setup_signing(self.signing_key, sign_outgoing=True)
        return conn

    def _run(self) -> None:
        attempt = 0
        while not self._stop.is_set():
            try:
                conn = self._open()
            except Exception as exc:  # noqa: BLE001 - pymavlink raises many kinds; retried
                self._set_state(False, f"cannot open: {exc}")
                self._stop.wait(BACKOFF_S[min(attempt, len(BACKOFF_S) - 1)])
                attempt += 1
                continue
            attempt = 0
            with self._lock:
                self._conn = conn
            self.opened += 1
            self._set_state(True, "open")
            try:
                self._pump(conn)
            except Exception as exc:  # noqa: BLE001 - a link that fails is reopened
                self._set_state(False, f"link failed: {exc}")
            self._close_conn()
            self._stop.wait(BACKOFF_S[0])

    def _pump(self, conn: Any) -> None:
        next_hb = 0.0
        while not self._stop.is_set():
            now = time.monotonic()
            if now >= next_hb and (not self.endpoint.listens or self.received):
                self._heartbeat(conn)
                next_hb = now + self.heartbeat_s
            msg = conn.recv_match(blocking=True, timeout=0.1)
            if msg is None:
                continue
            if msg.get_type() == "BAD_DATA":
                self.bad_bytes += len(getattr(msg, "data", b"") or b"")
                continue
            self.received += 1
            self.on_message(self, msg, time.monotonic())

    def _heartbeat(self, conn: Any) -> None:
        from pymavlink.dialects.v20 import common as mav

        with self._lock:
            try:
                conn.mav.heartbeat_send(mav.MAV_TYPE_GCS, mav.MAV_AUTOPILOT_INVALID, 0, 0, 0)
            except OSError as exc:
                log.debug("%s: heartbeat not sent: %s", self.name, exc)

    def _close_conn(self) -> None:
        with self._lock:
            conn, self._conn = self._conn, None
        if conn is not None:
            try:
                conn.close()
            except Exception:  # noqa: BLE001 - closing a broken link
                pass

    def _set_state(self, up: bool, why: str) -> None:
        changed = up != self.up
        self.up = up
        if changed and self.on_state is not None:  # once per change, not at every retry
            self.on_state(self, up, why)
