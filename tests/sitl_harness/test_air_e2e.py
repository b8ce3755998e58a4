"""End to end on loopback: an air node and three zenoh radios, each in its own process.

Fixed truth poses; every node sends 2,500 frames through a channel with 5 dB RSSI noise, antenna
lobes, 0.1 m UWB noise and 20% loss. Per link, about 2,000 frames arrive: their mean RSSI must be
within 1 dB of the model at that distance and bearing, their spread the configured noise, their
loss about 20%. Then one node is killed and the others must see it leave (liveliness).
"""

from __future__ import annotations

import json
import queue
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import zenoh

from radio_drivers.zenoh import session_config
from sitl_harness.air import AirConfig, spawn_air_process
from sitl_harness.channel import (
    ChannelParams,
    lobe_gain_db,
    log_distance_rssi_dbm,
    relative_geometry,
)
from sitl_harness.fullstack.processes import supervised_popen
from sitl_harness.truth import TruthPose, truth_key

ROOT = Path(__file__).resolve().parents[2]
SWARM = "e2e"
POSES = {"1": (0.0, 0.0, 0.3), "2": (3.0, 0.0, -1.2), "3": (0.0, 6.0, 2.5)}  # north, east, yaw
HEIGHT_M = 1.5
COUNT = 2500
LOSS = 0.2


class NodeProcess:
    """A `tests.support.zenoh_node` child whose JSON lines are read by a thread."""

    def __init__(self, spec: str, peers: str) -> None:
        argv = [sys.executable, "-m", "tests.support.zenoh_node", "--spec", spec]
        argv += ["--peers", peers, "--count", str(COUNT), "--rate-hz", "500", "--idle-s", "4"]
        self.proc = supervised_popen(
            argv,
            cwd=ROOT,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.events: queue.Queue[dict] = queue.Queue()
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.events.put(json.loads(line))

    def next_event(self, kind: str, timeout_s: float) -> dict:
        deadline = time.monotonic() + timeout_s
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0 or self.proc.poll() not in (None, 0):
                err = self.proc.stderr.read() if self.proc.poll() is not None else ""
                raise AssertionError(f"no {kind!r} event from node (rc={self.proc.poll()}): {err}")
            try:
                event = self.events.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                continue
            if event["event"] == kind:
                return event

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=30)
        for pipe in (self.proc.stdin, self.proc.stdout, self.proc.stderr):
            if pipe is not None:
                pipe.close()


@pytest.fixture
def air_endpoint(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    channel = ChannelParams(loss_prob=LOSS, measure="both")
    proc = spawn_air_process(AirConfig(SWARM, listen=(endpoint,), seed=11, channel=channel))
    try:
        yield endpoint, channel
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if proc.stdout is not None:
            proc.stdout.close()


@pytest.fixture
def truth(air_endpoint):
    endpoint, _ = air_endpoint
    session = zenoh.open(session_config("client", connect=[endpoint]))
    stop = threading.Event()

    def publish() -> None:
        while not stop.is_set():
            for node, (north, east, yaw) in POSES.items():
                pose = TruthPose(node, 0.0, north, east, HEIGHT_M, yaw)
                session.put(truth_key(SWARM, node), pose.encode())
            stop.wait(0.05)

    thread = threading.Thread(target=publish, daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join()
        session.close()


def test_three_processes_statistics_loss_and_liveliness(air_endpoint, truth):
    endpoint, channel = air_endpoint
    nodes = sorted(POSES)
    procs = {
        n: NodeProcess(f"zenoh:{SWARM}/{n}?connect={endpoint}", ",".join(set(nodes) - {n}))
        for n in nodes
    }
    try:
        summaries = {n: p.next_event("summary", timeout_s=90) for n, p in procs.items()}

        pos = np.array([POSES[n][:2] for n in nodes])
        yaw = np.array([POSES[n][2] for n in nodes])
        true_range, bearing = relative_geometry(pos, np.full(3, HEIGHT_M), yaw)
        for i, rx in enumerate(nodes):
            assert summaries[rx]["dropped"] == 0
            for j, tx in enumerate(nodes):
                if i == j:
                    assert tx not in summaries[rx]["heard"]
                    continue
                heard = np.array(summaries[rx]["heard"][tx], dtype=float)
                delivered = len(heard) / COUNT
                assert abs(delivered - (1 - LOSS)) < 0.04, (rx, tx, delivered)
                model = log_distance_rssi_dbm(true_range[i, j], channel.pn_dbm, channel.gamma)
                model += lobe_gain_db(bearing[i, j], channel.lobe_weights)
                rssi, rng = heard[:, 0], heard[:, 1]
                assert abs(rssi.mean() - model) < 1.0, (rx, tx, rssi.mean(), model)
                assert abs(rssi.std() - channel.rssi_noise_db) < 0.5, (rx, tx, rssi.std())
                assert abs(rng.mean() - true_range[i, j]) < 0.02
                assert abs(rng.std() - channel.uwb_noise_m) < 0.02

        procs["3"].proc.send_signal(signal.SIGKILL)
        for n in ("1", "2"):
            while True:
                event = procs[n].next_event("peers", timeout_s=10)
                if "3" not in event["peers"]:
                    break
            assert event["peers"] == sorted({"1", "2"} - {n})
    finally:
        for p in procs.values():
            p.stop()
