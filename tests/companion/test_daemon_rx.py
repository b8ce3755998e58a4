"""`swarmlink fly` as a process: what a keyed daemon does with good and bad messages, SIGTERM.

This test hosts the zenoh router and plays the air node: it publishes frames straight to the
daemon's rx key (genuine, forged, untagged, replayed, truncated, wrong version, own echo).
"""

from __future__ import annotations

import os
import secrets
import signal
import socket
import subprocess
import sys
import time
from collections import Counter

import zenoh

from companion import protocol
from companion.config import drone_config, write_config
from companion.core.types import NeighbourMessage
from companion.flightlog import read_flightlog, reject_counts
from radio_drivers.zenoh import RxMeta, rx_key, session_config
from tests.companion.test_daemon import REPO, Procs, procs  # noqa: F401 - the fixture
from tests.conftest import free_port

FLOOD = 600  # below the driver queue (1024): none dropped even if the daemon stalls


def _msg(sender: int, seq: int) -> NeighbourMessage:
    return NeighbourMessage(sender, seq, 0.2, 0.0, 0.5, 1.0)


def test_keyed_daemon_rejects_bad_frames_and_stops_on_sigterm(tmp_path, procs: Procs):  # noqa: F811
    key, wrong = secrets.token_bytes(32), secrets.token_bytes(32)
    key_path = tmp_path / "swarm.key"
    key_path.write_text(key.hex())
    key_path.chmod(0o600)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    router = zenoh.open(session_config("router", listen=[endpoint]))
    try:
        port = free_port(socket.SOCK_DGRAM)
        procs.vehicle(port)
        cfg = drone_config(
            1,
            swarm="rx",
            key_file=str(key_path),
            autopilot={"connection": f"udpout:127.0.0.1:{port}", "connect_timeout_s": 20.0},
            radio={"spec": f"zenoh:{{swarm}}/{{node}}?connect={endpoint}"},
            safety={"shutdown_action": "handback"},
            log={
                "path": str(tmp_path / "rx.mcap"),
                "flush_interval_s": 0.25,
                "max_rejects_per_s": 5,
            },  # fmt: skip
        )
        daemon = procs.start(
            ["-m", "swarmlink", "fly", "--config", str(write_config(cfg, tmp_path / "d.toml"))],
            ready="started: node 1 flying",
        )
        good, bad = protocol.SwarmCodec(key), protocol.SwarmCodec(wrong)
        pub = router.declare_publisher(rx_key("rx", "1"))
        log_path = tmp_path / "rx.mcap"
        # until zenoh has routed the daemon's subscription, frames may go nowhere: prime with
        # neighbour 7 until the daemon's own (in-progress) flight log shows one received
        deadline = time.monotonic() + 30.0
        seq7 = protocol.sequence_start(time.time())
        while not any(r.data["sender_id"] == 7 for r in read_flightlog(log_path, {"/reception"})):
            assert time.monotonic() < deadline, "the daemon never heard the primer"
            pub.put(good.encode(_msg(7, seq7)), attachment=RxMeta("7", -60.0, None).encode())
            seq7 += 1
            time.sleep(0.1)
        meta = RxMeta("5", -65.0, None).encode()
        sent: list[bytes] = []
        expected = Counter()
        seq0 = protocol.sequence_start(time.time())
        for i in range(20):
            frame = good.encode(_msg(5, seq0 + i))
            sent.append(frame)
            pub.put(frame, attachment=meta)
            bogus = {
                0: (bad.encode(_msg(5, seq0 + 100 + i)), "auth"),  # forged: wrong key
                1: (protocol.encode(_msg(5, seq0 + 200 + i)), "auth"),  # untagged
                2: (sent[i // 2], "replay"),  # a genuine frame again
                3: (frame[:-3], "length"),
                4: (bytes([9]) + frame[1:], "version"),
            }[i % 5]
            pub.put(bogus[0], attachment=meta)
            expected[bogus[1]] += 1
            pub.put(good.encode(_msg(1, seq0 + i)), attachment=meta)  # our own echo
            time.sleep(0.02)
        for i in range(FLOOD):  # a flood of forgeries: counted, not one record each
            pub.put(bad.encode(_msg(5, seq0 + 1000 + i)), attachment=meta)
        expected["auth"] += FLOOD

        def taken() -> bool:  # the daemon's own (flushed) log shows it took all that was sent
            heard = read_flightlog(log_path, {"/reception"})
            fives = sum(r.data["sender_id"] == 5 for r in heard)
            return fives == 20 and reject_counts(log_path, "reason") == expected

        deadline = time.monotonic() + 60.0  # a loaded machine takes longer, never less
        while not taken():
            assert time.monotonic() < deadline, (reject_counts(log_path, "reason"), expected)
            time.sleep(0.1)
        daemon.send_signal(signal.SIGTERM)
        assert daemon.wait(timeout=30) == 0, procs.output[daemon.pid].lines[-20:]
    finally:
        router.close()

    path = log_path
    rejects = [r.data for r in read_flightlog(path, {"/reject"})]
    assert reject_counts(path, "reason") == expected  # summaries included: exact
    assert len(rejects) < 100  # 5 per second and kind in full, one summary a second for the rest
    assert sum(r.get("suppressed", 0) for r in rejects) > FLOOD // 2
    assert all(r["link_address"] == "5" for r in rejects)
    receptions = [r.data for r in read_flightlog(path, {"/reception"}) if r.data["sender_id"] == 5]
    assert [r["seq"] for r in receptions] == [seq0 + i for i in range(20)]  # none lost
    assert all(r["rssi_dbm"] == -65.0 for r in receptions)
    estimates = [r.data for r in read_flightlog(path, {"/estimate"})]
    assert {e["sender_id"] for e in estimates} == {5, 7}
    events = [r.data for r in read_flightlog(path, {"/event"})]
    kinds = [e["kind"] for e in events]
    assert "neighbour_new" in kinds
    assert kinds[-2:] == ["stopping", "shutdown_action"]
    stats = events[-2]["detail"]["stats"]
    assert stats["rejected"] == dict(expected) and stats["own_echoes"] == 20
    assert events[-2]["message"] == "signal SIGTERM"
    assert stats["setpoints"] == 0  # never armed in a guided mode: never commanded


def test_daemon_import_path_stays_light():
    code = (
        "import sys, companion.daemon, companion.cli, companion.config, companion.flightlog\n"
        "heavy = sorted({m.split('.')[0] for m in sys.modules} & "
        "{'matplotlib', 'scipy', 'filterpy', 'sitl_harness', 'mavsdk', 'pandas'})\n"
        "print(heavy)\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True
    )
    assert out.stdout.strip() == "[]", out.stdout
