"""The Foxglove live view: a WebSocket client speaking `foxglove.sdk.v1` subscribes to the scene
and to an estimate topic while the ground watches a (fake) swarm over real MAVLink."""

from __future__ import annotations

import asyncio
import json
import socket
import struct
import threading

import pytest

websockets = pytest.importorskip("websockets")
pytest.importorskip("foxglove")

from ground.app import Ground  # noqa: E402
from ground.endpoints import parse_endpoint  # noqa: E402
from ground.foxglove_view import FoxgloveView, parse_host_port  # noqa: E402
from tests.conftest import free_port  # noqa: E402
from tests.ground.test_ground import fake_swarm  # noqa: E402

MESSAGE_DATA = 0x01  #: binary opcode of the foxglove.sdk.v1 protocol


def test_host_port_spellings():
    assert parse_host_port(None) == ("127.0.0.1", 8765)
    assert parse_host_port("0.0.0.0:9000") == ("0.0.0.0", 9000)
    assert parse_host_port(":9001") == ("127.0.0.1", 9001)
    with pytest.raises(ValueError, match="port"):
        parse_host_port("host:http")


RESUBSCRIBE_S = 2.0  #: a subscription silent this long is sent again


async def _subscribe_and_receive(url: str, topics: list[str], timeout_s: float) -> dict:
    """Connect, wait until `topics` are advertised, subscribe, return one message of each.

    A subscription that brings nothing within RESUBSCRIBE_S is sent again under a new id: the
    server can answer a subscription that follows its advertisement at once with "unknown
    channel" (seen in its log), as if the channel were not yet known to that client's session.
    """
    got: dict[str, bytes] = {}
    async with websockets.connect(url, subprotocols=["foxglove.sdk.v1"]) as ws:
        assert ws.subprotocol == "foxglove.sdk.v1"
        channels: dict[str, dict] = {}
        subscribed: dict[int, str] = {}  #: subscription id -> topic (every id ever sent)
        asked_at: dict[str, float] = {}  #: topic -> when its latest subscription went out
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s

        async def subscribe(wanted: list[str]) -> None:
            subs = []
            for t in wanted:
                sub_id = len(subscribed) + 1
                subscribed[sub_id] = t
                asked_at[t] = loop.time()
                subs.append({"id": sub_id, "channelId": channels[t]["id"]})
            await ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

        while len(got) < len(topics):
            try:
                frame = await asyncio.wait_for(ws.recv(), max(0.1, deadline - loop.time()))
            except TimeoutError:
                raise AssertionError(
                    f"in {timeout_s:g} s: advertised {sorted(channels)}, subscribed "
                    f"{sorted(set(subscribed.values()))}, received {sorted(got)}"
                ) from None
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg["op"] == "advertise":
                    for ch in msg["channels"]:
                        channels[ch["topic"]] = ch
            elif frame[0] == MESSAGE_DATA:
                sub_id, _log_time = struct.unpack_from("<IQ", frame, 1)
                got.setdefault(subscribed[sub_id], frame[13:])
            now = loop.time()
            wanted = [
                t for t in topics
                if t in channels and t not in got
                and (t not in asked_at or now - asked_at[t] > RESUBSCRIBE_S)
            ]  # fmt: skip
            if wanted:
                await subscribe(wanted)
    return {"messages": got, "channels": channels}


def test_a_websocket_client_receives_the_scene_and_the_estimates():
    port = free_port(socket.SOCK_DGRAM)
    fox = FoxgloveView("127.0.0.1", 0, arena_m=4.0)
    stop = threading.Event()
    try:
        endpoint = parse_endpoint(f"udpin:127.0.0.1:{port}")
        with fake_swarm(port), Ground([endpoint], foxglove=fox) as g:

            def loop() -> None:
                while not stop.is_set():
                    g.run(duration_s=0.5, refresh_s=0, publish_s=0.1)

            runner = threading.Thread(target=loop, daemon=True)
            runner.start()
            try:
                topics = ["/scene", "/drone/1/state", "/drone/1/estimate/2"]
                result = asyncio.run(_subscribe_and_receive(fox.url, topics, 30.0))
            finally:
                stop.set()
                runner.join(10)
    finally:
        fox.close()
    channels, messages = result["channels"], result["messages"]
    assert channels["/scene"]["schemaName"] == "foxglove.SceneUpdate"
    assert len(messages["/scene"]) > 50  # protobuf: three drones, estimates, the arena
    state = json.loads(messages["/drone/1/state"])
    assert state["mode"] == "GUIDED" and state["companion"] == "active"
    estimate = json.loads(messages["/drone/1/estimate/2"])
    assert estimate["range_m"] > 0 and estimate["true_range_m"] is not None
