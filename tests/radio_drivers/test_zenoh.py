"""The zenoh driver against a real zenoh router on loopback (the air node is tested elsewhere)."""

from __future__ import annotations

import math

import pytest
import zenoh

from radio_drivers import open_radio
from radio_drivers.errors import RadioLinkError, RadioSpecError
from radio_drivers.zenoh import RxMeta, ZenohDriver, alive_key, rx_key, session_config, tx_key
from tests.conftest import until


@pytest.fixture
def router(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    session = zenoh.open(session_config("router", listen=[endpoint]))
    try:
        yield session, endpoint
    finally:
        session.close()


def test_spec_grammar():
    d = open_radio("zenoh:demo/3?connect=tcp/127.0.0.1:7500,tcp/10.0.0.2:7447&timeout_s=2")
    assert isinstance(d, ZenohDriver)
    assert (d.swarm, d.node, d.mode, d.timeout_s) == ("demo", "3", "client", 2.0)
    assert d.connect == ["tcp/127.0.0.1:7500", "tcp/10.0.0.2:7447"]
    assert open_radio("zenoh:demo/1").connect == ["tcp/127.0.0.1:7447"]
    assert open_radio("zenoh:s/1?mode=peer&listen=tcp/127.0.0.1:7600").listen == [
        "tcp/127.0.0.1:7600"
    ]


@pytest.mark.parametrize(
    "spec, message",
    [
        ("zenoh:demo", "expected zenoh:<swarm>/<node>"),
        ("zenoh:demo/1/2", "expected zenoh:<swarm>/<node>"),
        ("zenoh:de mo/1", "swarm name"),
        ("zenoh:demo/*", "node name"),
        ("zenoh:demo/1?conect=tcp/127.0.0.1:1", "unknown zenoh spec option 'conect'"),
        ("zenoh:demo/1?connect=127.0.0.1:7447", "should look like tcp/HOST:PORT"),
        ("zenoh:demo/1?mode=router", "must be 'client' or 'peer'"),
        ("zenoh:demo/1?timeout_s=soon", "not a number"),
        ("zenoh:demo/1?garbage", "malformed zenoh spec options"),
    ],
)
def test_bad_specs(spec, message):
    with pytest.raises(RadioSpecError, match=message):
        open_radio(spec)


def test_rx_attachment_round_trip():
    meta = RxMeta("12", -71.25, None, 0.01)
    assert RxMeta.decode(meta.encode()) == meta
    assert RxMeta.decode(RxMeta("1", None, 3.5).encode()).rssi_dbm is None
    with pytest.raises(ValueError):
        RxMeta.decode(b"\x02" + bytes(30))


async def test_unreachable_router_is_a_clear_link_error(tcp_port):
    radio = open_radio(f"zenoh:demo/1?connect=tcp/127.0.0.1:{tcp_port}&timeout_s=0.3")
    with pytest.raises(RadioLinkError, match="cannot reach .* air node"):
        await radio.open()


async def test_publishes_on_tx_yields_rx_and_tracks_liveliness(router):
    session, endpoint = router
    transmitted: list[tuple[str, bytes]] = []
    sub = session.declare_subscriber(
        tx_key("t", "*"), lambda s: transmitted.append((str(s.key_expr), s.payload.to_bytes()))
    )
    alive: list[tuple[str, str]] = []
    live = session.liveliness().declare_subscriber(
        alive_key("t"), lambda s: alive.append((str(s.key_expr), str(s.kind))), history=True
    )
    async with open_radio(f"zenoh:t/1?connect={endpoint}") as radio:
        assert radio.capabilities.measures_rssi
        await radio.send(b"\x01payload")
        await until(lambda: transmitted and alive, 15.0, "the transmission and the token")
        assert transmitted == [("swarmlink/t/air/tx/1", b"\x01payload")]
        assert alive[0][0] == "swarmlink/t/alive/1"

        session.put(rx_key("t", "1"), b"heard", attachment=RxMeta("2", -60.5, 1.5).encode())
        session.put(rx_key("t", "1"), b"junk", attachment=b"nope")  # counted, not delivered
        session.put(rx_key("t", "1"), b"heard2", attachment=RxMeta("3", None, None).encode())
        frame = await radio.recv(timeout_s=10.0)
        assert (frame.payload, frame.source, frame.rssi_dbm, frame.range_m) == (
            b"heard",
            "2",
            -60.5,
            1.5,
        )
        frame2 = await radio.recv(timeout_s=10.0)
        assert frame2.source == "3" and frame2.rssi_dbm is None and frame2.range_m is None
        assert radio.stats.extra["bad_attachment"] == 1

        token = session.liveliness().declare_token(alive_key("t", "9"))
        await radio.wait_peers(lambda p: "9" in p, 10.0)
        token.undeclare()
        await radio.wait_peers(lambda p: "9" not in p, 10.0)
        assert "1" not in radio.peers  # not its own token
    # the closed radio's token goes (seconds on a loaded machine: the suite runs two workers)
    await until(
        lambda: any("DELETE" in kind for key, kind in alive if key.endswith("/1")), 15.0,
        "the closed radio's liveliness token to be deleted",
    )  # fmt: skip
    sub.undeclare()
    live.undeclare()
    assert math.isfinite(frame.rx_time_s)
