"""Connection strings for an autopilot link, in pymavlink or MAVSDK style, parsed to one Endpoint.

Accepted (pymavlink style, then MAVSDK style):

    udpin:0.0.0.0:14550      udpin://0.0.0.0:14550   udp://:14550   listen on UDP, reply once heard
    udpout:127.0.0.1:14550   udpout://127.0.0.1:14550               send to a listening UDP port
    tcp:127.0.0.1:5760       tcpout://127.0.0.1:5760 tcp://host:port connect to a TCP server
    tcpin:0.0.0.0:5760       tcpin://0.0.0.0:5760                   accept TCP clients
    serial:/dev/ttyAMA0:921600  /dev/ttyAMA0:921600  /dev/ttyAMA0,921600  serial:///dev/ttyUSB0:57600
    COM3  COM3,57600                                                 a Windows serial port

Schemes are case-blind. The ground tool (ground/endpoints.py) parses its endpoints here too.

`udp:` without `//` is pymavlink's listening UDP; `udp://` is MAVSDK's legacy listening UDP.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Literal

from companion.autopilot.errors import EndpointError

Kind = Literal["udpin", "udpout", "tcpout", "tcpin", "serial"]

_ALIASES: dict[str, Kind] = {
    "udpin": "udpin",
    "udp": "udpin",
    "udpout": "udpout",
    "tcp": "tcpout",
    "tcpout": "tcpout",
    "tcpin": "tcpin",
    "serial": "serial",
}
_DEFAULT_BAUD = 57600
_WINDOWS_PORT = re.compile(r"COM\d+\b", re.IGNORECASE)


@dataclass(frozen=True, slots=True)
class Endpoint:
    """Where the link goes: a kind and a host/port, or a serial device and baud rate."""

    kind: Kind
    host: str = ""
    port: int = 0
    device: str = ""
    baud: int = 0

    @property
    def listens(self) -> bool:
        """True for endpoints that wait for the other side (udpin, tcpin)."""
        return self.kind in ("udpin", "tcpin")

    def pymavlink(self) -> str:
        """The same endpoint as a `pymavlink.mavutil.mavlink_connection` string."""
        if self.kind == "serial":
            return f"{self.device},{self.baud}"
        name = {"udpin": "udpin", "udpout": "udpout", "tcpout": "tcp", "tcpin": "tcpin"}[self.kind]
        return f"{name}:{self.host}:{self.port}"

    def mavsdk(self) -> str:
        """The same endpoint as a MAVSDK 4 connection URL."""
        if self.kind == "serial":
            return f"serial://{self.device}:{self.baud}"
        return f"{self.kind}://{self.host}:{self.port}"

    def __str__(self) -> str:
        return self.pymavlink()


def parse_endpoint(spec: str) -> Endpoint:
    """Parse a pymavlink- or MAVSDK-style connection string; EndpointError says what is wrong."""
    if not isinstance(spec, str) or not spec.strip():
        raise EndpointError(f"empty autopilot connection string {spec!r}: try udpin:0.0.0.0:14550")
    text = spec.strip()
    if text.startswith("/") or _WINDOWS_PORT.match(text):
        return _serial(text, spec)
    m = re.fullmatch(r"([a-zA-Z]+):(//)?(.*)", text)
    if m is None or m.group(1).lower() not in _ALIASES:
        scheme = "" if m is None else f"unknown scheme {m.group(1)!r}; "
        raise EndpointError(
            f"unknown autopilot connection {spec!r}: {scheme}use one of udpin:HOST:PORT, "
            "udpout:HOST:PORT, tcp:HOST:PORT, tcpin:HOST:PORT, serial:DEVICE:BAUD (or the MAVSDK "
            "forms udpin://...)"
        )
    kind = _ALIASES[m.group(1).lower()]
    rest = m.group(3)
    if kind == "serial":
        return _serial(rest, spec)
    host, sep, port_text = rest.rpartition(":")
    if not sep:
        raise EndpointError(f"{spec!r} needs HOST:PORT after {m.group(1)}:")
    if not host:
        if kind in ("udpout", "tcpout"):
            raise EndpointError(f"{spec!r}: {kind} needs the host to send to")
        host = "0.0.0.0"
    try:
        port = int(port_text)
    except ValueError:
        raise EndpointError(f"{spec!r}: port {port_text!r} is not a number") from None
    if not 1 <= port <= 65535:
        raise EndpointError(f"{spec!r}: port {port} is outside 1..65535")
    return Endpoint(kind, host=host, port=port)


def _serial(rest: str, spec: str) -> Endpoint:
    m = re.fullmatch(r"(/[^:,]+|COM\d+)(?:[:,](\d+))?", rest, re.IGNORECASE)
    if m is None:
        raise EndpointError(f"{spec!r}: expected a serial device like /dev/ttyAMA0:921600")
    baud = int(m.group(2)) if m.group(2) else _DEFAULT_BAUD
    if baud <= 0:
        raise EndpointError(f"{spec!r}: baud rate must be positive")
    return Endpoint("serial", device=m.group(1), baud=baud)
