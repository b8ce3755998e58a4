"""Benchmark of the zenoh radio through the air node; prints one JSON object on stdout.

- `latency_p50_ms`, `latency_p99_ms`: one-way latency, driver send -> air node -> driver frame,
  and the same through a direct publish to the receiver's rx key (the baseline, same run), with
  their ratio (`latency_p50_ratio_vs_direct`).
- `max_nodes_10hz_lossless`: the most nodes, each sending at 10 Hz, whose every frame reaches every
  other node (no channel loss configured); `fps_20_nodes_10hz` is what it carried at 20 nodes.
- `liveliness_loss_ms`: time from SIGKILL of a radio's process to its peers seeing it leave.

The air node runs as its own process (`swarmlink air`); the radios share this process.
Usage: `.venv/bin/python benchmarks/radio_zenoh.py [--quick]`. Progress goes to stderr.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import signal
import socket
import struct
import subprocess
import sys
import threading
import time

import numpy as np
import zenoh

from radio_drivers.zenoh import RxMeta, ZenohDriver, rx_key, session_config
from sitl_harness.air import AirConfig, spawn_air_process
from sitl_harness.channel import ChannelParams
from sitl_harness.fullstack.processes import sigterm_as_interrupt, supervised_popen
from sitl_harness.truth import TruthPose, truth_key

SWARM = "bench"


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def progress(text: str) -> None:
    print(f"[radio_zenoh] {text}", file=sys.stderr, flush=True)


class Truth:
    """Publishes a grid of fixed poses for nodes 1..n (2 m apart) from a thread."""

    def __init__(self, endpoint: str) -> None:
        self.session = zenoh.open(session_config("client", connect=[endpoint]))
        self.n = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            for i in range(1, self.n + 1):
                pose = TruthPose(str(i), 0.0, 2.0 * (i % 10), 2.0 * (i // 10), 1.0, 0.0)
                self.session.put(truth_key(SWARM, str(i)), pose.encode())
            self._stop.wait(0.2)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()
        self.session.close()


async def open_radios(endpoint: str, n: int) -> list[ZenohDriver]:
    radios = [
        ZenohDriver(SWARM, str(i), connect=[endpoint], queue_frames=100_000)
        for i in range(1, n + 1)
    ]
    for r in radios:
        await r.open()
    names = {r.node for r in radios}
    for r in radios:
        await r.wait_peers(lambda p, me=r.node: names - {me} <= p, 30.0)
    return radios


async def latency(endpoint: str, frames: int) -> dict[str, float]:
    """One-way latency through the air node and through a direct put to the rx key."""
    a, b = await open_radios(endpoint, 2)
    direct = zenoh.open(session_config("client", connect=[endpoint]))
    attachment = RxMeta("1", -60.0, None).encode()
    try:
        await asyncio.sleep(1.0)  # the air node has both poses by now (published every 0.2 s)
        results = {}
        for path in ("air", "direct"):
            lat = []
            for _ in range(frames):
                t_sent = time.monotonic()
                payload = struct.pack("<d", t_sent)
                if path == "air":
                    await a.send(payload)
                else:
                    direct.put(rx_key(SWARM, "2"), payload, attachment=attachment)
                frame = await b.recv(timeout_s=5.0)
                lat.append(frame.rx_time_s - struct.unpack("<d", frame.payload)[0])
                await asyncio.sleep(0.005)
            results[path] = np.array(lat) * 1e3
        return {
            "latency_p50_ms": float(np.percentile(results["air"], 50)),
            "latency_p99_ms": float(np.percentile(results["air"], 99)),
            "direct_latency_p50_ms": float(np.percentile(results["direct"], 50)),
            "direct_latency_p99_ms": float(np.percentile(results["direct"], 99)),
            "latency_p50_ratio_vs_direct": float(
                np.percentile(results["air"], 50) / np.percentile(results["direct"], 50)
            ),
        }
    finally:
        direct.close()
        for r in (a, b):
            await r.close()


async def carry(endpoint: str, truth: Truth, n: int, duration_s: float) -> tuple[bool, float]:
    """n nodes at 10 Hz for duration_s: (lossless?, delivered frames per second)."""
    truth.n = n
    radios = await open_radios(endpoint, n)
    try:
        await asyncio.sleep(1.0)
        rounds = int(duration_s * 10)
        loop = asyncio.get_running_loop()
        start = loop.time()
        for k in range(rounds):
            for i, r in enumerate(radios):  # staggered like independent radios
                due = start + k * 0.1 + i * 0.1 / n
                delay = due - loop.time()
                if delay > 0:
                    await asyncio.sleep(delay)
                await r.send(k.to_bytes(4, "little"))
        await asyncio.sleep(1.5)  # drain
        received = sum(r.stats.received for r in radios)
        dropped = sum(r.stats.dropped for r in radios)
        expected = rounds * n * (n - 1)
        elapsed = loop.time() - start - 1.5
        return received == expected and dropped == 0, received / elapsed
    finally:
        for r in radios:
            await r.close()


async def liveliness_loss_ms(endpoint: str) -> float:
    code = (
        "import sys, time, zenoh\n"
        "from radio_drivers.zenoh import session_config, alive_key\n"
        f"s = zenoh.open(session_config('client', connect=['{endpoint}']))\n"
        f"t = s.liveliness().declare_token(alive_key('{SWARM}', '99'))\n"
        "print('ready', flush=True)\n"
        "time.sleep(600)\n"
    )
    proc = supervised_popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None and proc.stdout.readline().strip() == "ready"
        async with ZenohDriver(SWARM, "98", connect=[endpoint]) as watcher:
            await watcher.wait_peers(lambda p: "99" in p, 30.0)
            t_kill = time.monotonic()
            proc.send_signal(signal.SIGKILL)
            await watcher.wait_peers(lambda p: "99" not in p, 30.0)
            return (time.monotonic() - t_kill) * 1e3
    finally:
        proc.kill()
        proc.wait()
        proc.stdout.close()


async def main(quick: bool) -> dict[str, object]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    channel = ChannelParams(loss_prob=0.0)
    progress(f"starting air node on {endpoint}")
    air = spawn_air_process(AirConfig(SWARM, listen=(endpoint,), seed=1, channel=channel))
    truth = Truth(endpoint)
    out: dict[str, object] = {}
    try:
        truth.n = 2
        progress("latency")
        out.update(await latency(endpoint, 200 if quick else 1000))
        progress(f"latency p50 {out['latency_p50_ms']:.2f} ms")
        max_ok = 0
        for n in [5, 10, 20] if quick else [5, 10, 20, 30, 40, 50, 60, 80]:
            ok, fps = await carry(endpoint, truth, n, 2.0 if quick else 4.0)
            progress(f"{n} nodes at 10 Hz: lossless={ok}, {fps:.0f} frames/s delivered")
            if n == 20:
                out["fps_20_nodes_10hz"] = round(fps, 1)
                out["lossless_20_nodes_10hz"] = ok
            if not ok:
                break
            max_ok = n
        out["max_nodes_10hz_lossless"] = max_ok
        progress("liveliness")
        out["liveliness_loss_ms"] = round(await liveliness_loss_ms(endpoint), 1)
    finally:
        truth.close()
        air.send_signal(signal.SIGINT)
        try:
            air.wait(timeout=20)
        except subprocess.TimeoutExpired:
            air.kill()
            air.wait()
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in out.items()}


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="fewer frames, up to 20 nodes")
    with sigterm_as_interrupt():  # SIGTERM (e.g. `timeout`) runs the clean-up
        print(json.dumps(asyncio.run(main(parser.parse_args().quick))))
