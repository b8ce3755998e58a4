"""`swarmlink radio listen` as a real process, listening through an in-process air node."""

from __future__ import annotations

import asyncio
import json
import subprocess
import sys
import threading

import zenoh

from companion import protocol
from companion.bringup.cli import SUBCOMMANDS
from companion.core.types import NeighbourMessage
from companion.truth import TruthPose, truth_key
from radio_drivers import open_radio
from radio_drivers.zenoh import session_config
from sitl_harness.air import AirConfig, AirNode
from sitl_harness.channel import ChannelParams
from sitl_harness.fullstack.processes import supervised_popen

KEY = bytes(range(100, 132))


def swarmlink(*args: str, **kw) -> subprocess.Popen[str]:
    return supervised_popen(
        [sys.executable, "-m", "swarmlink", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        **kw,
    )


def test_bad_spec_and_key_are_usage_errors():
    for args in (["nope:x"], ["mem:a/b", "--key", "00"], ["mem:a/b", "--key", "zz"]):
        proc = swarmlink("radio", "listen", *args)
        out, err = proc.communicate(timeout=60)
        assert proc.returncode == 2, err
        assert "swarmlink radio listen:" in err and "Traceback" not in err
    assert "listen" in SUBCOMMANDS


async def test_listen_prints_decoded_messages_and_why_others_do_not_decode(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    channel = ChannelParams(rssi_noise_db=0.0, lobes=False, measure="both", uwb_noise_m=0.0)
    with AirNode(AirConfig("cli", listen=(endpoint,), channel=channel)) as air:
        session = zenoh.open(session_config("client", connect=[endpoint]))
        stop = threading.Event()

        def truth() -> None:
            while not stop.is_set():
                for node, east in (("1", 0.0), ("2", 4.0)):
                    pose = TruthPose(node, 0.0, 0.0, east, 1.0, 0.0)
                    session.put(truth_key("cli", node), pose.encode())
                stop.wait(0.05)

        thread = threading.Thread(target=truth, daemon=True)
        thread.start()
        listener = swarmlink(
            "radio",
            "listen",
            f"zenoh:cli/2?connect={endpoint}",
            "--count",
            "3",
            "--json",
            "--key",
            KEY.hex(),
        )
        try:
            while len(air.poses()) < 2:
                await asyncio.sleep(0.01)
            async with open_radio(f"zenoh:cli/1?connect={endpoint}") as radio:
                await radio.wait_peers(lambda p: "2" in p, 60.0)
                msg = NeighbourMessage(1, 42, 0.5, -0.25, 1.0, 2.0, 3)
                await radio.send(protocol.encode(msg, KEY))
                await radio.send(b"garbage")
                await radio.send(protocol.encode(msg, bytes(32)))
                out, err = await asyncio.to_thread(listener.communicate, timeout=60)
        finally:
            if listener.poll() is None:
                listener.kill()
                listener.communicate()
            stop.set()
            thread.join()
            session.close()
    assert listener.returncode == 0, err
    lines = [json.loads(line) for line in out.splitlines()]
    assert [line["source"] for line in lines] == ["1", "1", "1"]
    assert lines[0]["message"]["seq"] == 42 and lines[0]["message"]["vx_body_mps"] == 0.5
    assert abs(lines[0]["rssi_dbm"] - (-63.0 - 20 * 0.60206)) < 1e-3
    assert abs(lines[0]["range_m"] - 4.0) < 1e-9
    assert lines[1]["error"].startswith("MessageLengthError")
    assert lines[2]["error"].startswith("MessageAuthError")


def test_human_readable_line():
    from companion.bringup.cli import _format
    from radio_drivers import Frame

    msg = protocol.decode(protocol.encode(NeighbourMessage(7, 3, 1.0, 0.0, 0.5, 2.0, 1)))
    line = _format(Frame(b"x" * 16, "7", 1.0, -71.04, None), 1.5, msg, None, False)
    assert "from 7" in line and "rssi   -71.0 dBm" in line and "seq 3" in line
    assert "range" not in line
    bad = _format(Frame(b"x", "7", 1.0, None, 2.5), 1.5, None, "MessageLengthError: x", False)
    assert "range   2.50 m" in bad and "not a swarm message (MessageLengthError" in bad


def test_only_the_chosen_subcommand_is_imported():
    code = (
        "import sys\n"
        "from swarmlink.cli import main\n"
        "assert main(['radio', 'listen', 'nope:x']) == 2\n"
        "print(sorted(m for m in sys.modules if m.startswith('companion.bringup.')))\n"
        "print('scipy' in sys.modules, 'matplotlib' in sys.modules)\n"
    )
    out = _printed_by(code)
    assert out == ["['companion.bringup.args', 'companion.bringup.cli']", "False False"]


def test_the_daemon_path_does_not_import_rich():
    """`swarmlink fly` stays light on a companion board: rich serves only the terminals' views."""
    code = (
        "import sys\n"
        "import swarmlink.cli, companion.cli, companion.daemon\n"
        "print('rich' in sys.modules)\n"
    )
    assert _printed_by(code) == ["False"]


def _printed_by(code: str) -> list[str]:
    """The lines a fresh interpreter prints running `code` (a clean sys.modules)."""
    return subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=60, check=True
    ).stdout.splitlines()
