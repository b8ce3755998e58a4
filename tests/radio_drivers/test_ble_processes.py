"""BLE drivers whose controllers live in another process (virtual controllers on TCP)."""

from __future__ import annotations

import asyncio
import contextlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("bumble")

from radio_drivers.ble import BleDriver  # noqa: E402
from radio_drivers.registry import open_radio  # noqa: E402
from sitl_harness.fullstack.processes import supervised_popen  # noqa: E402
from tests.conftest import free_port, wait_until  # noqa: E402
from tests.radio_drivers.test_ble import WAIT_S, heard  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]


def _listening_ports() -> set[int]:
    """TCP ports in LISTEN state on this host (from /proc, so without connecting to them:
    a probe connection would race with the real client for the single-client tcp-server)."""
    ports = set()
    for line in Path("/proc/net/tcp").read_text().splitlines()[1:]:
        fields = line.split()
        if fields[3] == "0A":
            ports.add(int(fields[1].rsplit(":", 1)[1], 16))
    return ports


def _wait_listening(proc: subprocess.Popen, ports: list[int], timeout_s: float = 30.0) -> None:
    wait_until(
        lambda: set(ports) <= _listening_ports(),
        timeout_s,
        f"controllers to listen on {ports}",
        alive=lambda: proc.poll() is None,
        detail=lambda: f"exit code {proc.poll()}",
    )


@contextlib.contextmanager
def controllers(argv_head: list[str], ports: list[int]):
    """Run a controllers process on tcp-server transports; always killed afterwards."""
    names = [f"tcp-server:127.0.0.1:{p}" for p in ports]
    proc = supervised_popen(
        [sys.executable, *argv_head, *names],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    try:
        _wait_listening(proc, ports)
        yield proc
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        proc.wait(timeout=30)


OURS = ["-m", "tests.radio_drivers.ble_controllers"]
BUMBLES = ["-m", "bumble.apps.controllers"]


async def test_three_radios_through_controllers_in_another_process():
    ports = [free_port() for _ in range(3)]
    with controllers(OURS, ports):
        radios = [open_radio(f"ble:tcp-client:127.0.0.1:{p}?interval_ms=20") for p in ports]
        try:
            for r in radios:
                await r.open()
            for i, r in enumerate(radios):
                await r.send(f"hello from {i}".encode())
            for i, r in enumerate(radios):
                want = {f"hello from {j}".encode() for j in range(3) if j != i}
                frames = await heard(r, want)
                assert all(f.source != r.address and len(f.raw) <= 31 for f in frames)
        finally:
            for r in radios:
                await r.close()


async def test_bumble_controllers_app_killed_and_restarted():
    ports = [free_port() for _ in range(2)]
    a = BleDriver(f"tcp-client:127.0.0.1:{ports[0]}", interval_ms=20, retry_min_s=0.1)
    b = BleDriver(f"tcp-client:127.0.0.1:{ports[1]}", interval_ms=20, retry_min_s=0.1)
    try:
        with controllers(BUMBLES, ports):
            await a.open()
            await b.open()
            await a.send(b"before")
            await heard(b, {b"before"})
        # the controllers process is gone: both radios notice, neither raises
        loop = asyncio.get_running_loop()
        deadline = loop.time() + WAIT_S
        while (a.controller_up or b.controller_up) and loop.time() < deadline:
            await asyncio.sleep(0.02)
        assert not a.controller_up and not b.controller_up
        await a.send(b"after")
        with controllers(BUMBLES, ports):
            await a.wait_controller(WAIT_S)
            await b.wait_controller(WAIT_S)
            await heard(b, {b"after"})
            await b.send(b"reply")
            await heard(a, {b"reply"})
        assert a.stats.extra["controller_lost"] == 1 and a.stats.extra["reconnects"] == 1
    finally:
        await a.close()
        await b.close()
