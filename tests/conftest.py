"""Shared test helpers: free loopback ports, and waiting for a condition (async and blocking).

`until` / `wait_until` are the one polling helper of the suite: poll `condition()` until it is
true, fail with `what` (and `detail()`, e.g. a daemon's stats) after `timeout_s`, and call
`alive()` on every poll so a test waiting on a process or task learns at once that it died
(`alive` raises, or returns False) instead of waiting for the timeout. Both return the monotonic
time at which the condition held.

The hardware-in-the-loop options (tests/hil) are registered here, at the suite's root: pytest
reads options only from the conftest files it loads before parsing the command line.
"""

from __future__ import annotations

import asyncio
import socket
import time
from collections.abc import Callable
from typing import Any

import pytest

POLL_S = 0.02


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("hil", "hardware in the loop (swarmlink radios)")
    group.addoption(
        "--ble-transport",
        action="append",
        default=[],
        metavar="TRANSPORT",
        help="bumble transport of a BLE adapter (usb:0, hci-socket:0, ...); give two for exchange",
    )
    group.addoption(
        "--uwb-port",
        action="append",
        default=[],
        metavar="PORT[,BAUD]",
        help="serial port of a LinkTrack module in DR mode; give two for exchange",
    )


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port on 127.0.0.1 that nothing is bound to right now (TCP by default)."""
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def tcp_port() -> int:
    return free_port(socket.SOCK_STREAM)


@pytest.fixture
def udp_port() -> int:
    return free_port(socket.SOCK_DGRAM)


def _check(
    condition: Callable[[], Any],
    what: str,
    deadline: float,
    timeout_s: float,
    alive: Callable[[], Any] | None,
    detail: Callable[[], Any] | None,
) -> bool:
    if condition():
        return True
    if alive is not None and alive() is False:
        raise AssertionError(f"stopped while waiting for {what}{_detail(detail)}")
    if time.monotonic() > deadline:
        raise AssertionError(f"timed out after {timeout_s} s waiting for {what}{_detail(detail)}")
    return False


def _detail(detail: Callable[[], Any] | None) -> str:
    return "" if detail is None else f": {detail()}"


async def until(
    condition: Callable[[], Any],
    timeout_s: float = 30.0,
    what: str = "the condition",
    *,
    poll_s: float = POLL_S,
    alive: Callable[[], Any] | None = None,
    detail: Callable[[], Any] | None = None,
) -> float:
    """Await `condition()` becoming true, polling every `poll_s` without blocking the loop."""
    deadline = time.monotonic() + timeout_s
    while not _check(condition, what, deadline, timeout_s, alive, detail):
        await asyncio.sleep(poll_s)
    return time.monotonic()


def wait_until(
    condition: Callable[[], Any],
    timeout_s: float = 30.0,
    what: str = "the condition",
    *,
    poll_s: float = 0.05,
    alive: Callable[[], Any] | None = None,
    detail: Callable[[], Any] | None = None,
) -> float:
    """As `until`, blocking (for tests without an event loop)."""
    deadline = time.monotonic() + timeout_s
    while not _check(condition, what, deadline, timeout_s, alive, detail):
        time.sleep(poll_s)
    return time.monotonic()
