"""The ground's per-message fast paths give what the plain ones gave (issue 13's speed-up).

`message_record` reads fields straight from the message instead of `to_dict()`; the table and
the Foxglove view take every true range/bearing from `SwarmView.true_relatives` (one array
operation) instead of `true_relative` pair by pair; estimate names are parsed once (cached).
"""

from __future__ import annotations

import math
import os

import numpy as np
import pytest

os.environ.setdefault("MAVLINK20", "1")
from pymavlink.dialects.v20 import ardupilotmega as apm  # noqa: E402

from ground import companion_link as cl  # noqa: E402
from ground.record import message_record  # noqa: E402
from ground.view import SwarmView  # noqa: E402


class _Sink:
    def write(self, data: bytes) -> None:  # pymavlink wants a file-like object to encode with
        pass


def _wire(sysid: int, compid: int, build) -> list:
    """Messages as the ground gets them: packed by one MAVLink, parsed by another."""
    tx = apm.MAVLink(_Sink(), srcSystem=sysid, srcComponent=compid)
    rx = apm.MAVLink(_Sink())
    return rx.parse_buffer(build(tx).pack(tx)) or []


def _plain_record(msg, endpoint: str, t_s: float) -> dict:
    fields = msg.to_dict()
    fields.pop("mavpackettype", None)
    sysid, compid = msg.get_srcSystem(), msg.get_srcComponent()
    return {"t_s": t_s, "endpoint": endpoint, "sysid": sysid, "compid": compid, **fields}


@pytest.mark.parametrize(
    "build",
    [
        lambda m: m.heartbeat_encode(2, 3, 137, 4, 4),
        lambda m: m.statustext_encode(4, b"SWL: radio down"),
        lambda m: m.named_value_float_encode(1234, b"BSD12", 8.5),
        lambda m: m.param_value_encode(b"SWL_SPEED", 0.5, 9, 6, 1),
        lambda m: m.local_position_ned_encode(10, 1.5, -2.0, -1.0, 0.1, 0.2, 0.0),
        lambda m: m.gps_rtcm_data_encode(0, 3, [1, 2, 3] + [0] * 177),
        lambda m: m.simstate_encode(0.1, 0.0, 0.6, 0, 0, -9.8, 0, 0, 0, 520000000, 43700000),
    ],
)
def test_message_record_is_what_to_dict_gave(build):
    (msg,) = _wire(7, 191, build)
    assert message_record(msg, "udpin:0.0.0.0:14550", 12.5) == _plain_record(
        msg, "udpin:0.0.0.0:14550", 12.5
    )


def test_true_relatives_equal_true_relative_pair_by_pair():
    rng = np.random.default_rng(3)
    view = SwarmView()
    for sysid in range(1, 9):
        hb = _wire(sysid, 1, lambda m: m.heartbeat_encode(2, 3, 137, 4, 4))[0]
        view.handle(hb, "e", 0.0)
        if sysid <= 5:  # a local frame
            n, e = rng.uniform(-5, 5, 2).tolist()
            (pos,) = _wire(sysid, 1, lambda m, n=n, e=e: m.local_position_ned_encode(
                1, n, e, -1.0, 0.0, 0.0, 0.0))  # fmt: skip
            view.handle(pos, "e", 0.1)
        elif sysid <= 7:  # a global one (projected), never mixed with the local one
            lat, lon = 52.0 + 1e-5 * sysid, 4.37 + 1e-5 * sysid
            (pos,) = _wire(sysid, 1, lambda m, lat=lat, lon=lon: m.global_position_int_encode(
                1, int(lat * 1e7), int(lon * 1e7), 0, 1000, 0, 0, 0, 65535))  # fmt: skip
            view.handle(pos, "e", 0.1)
        if sysid not in (2, 6):  # 2 and 6 report no yaw: nothing seen from them
            yaw = float(rng.uniform(-3, 3))
            (att,) = _wire(sysid, 1, lambda m, y=yaw: m.attitude_encode(1, 0, 0, y, 0, 0, 0))
            view.handle(att, "e", 0.2)
    batch = view.true_relatives()
    pairs = {
        (rx, tx): view.true_relative(rx, tx) for rx in range(1, 9) for tx in range(1, 9)
        if rx != tx
    }  # fmt: skip
    defined = {k: v for k, v in pairs.items() if v is not None}
    assert set(batch) == set(defined) and len(defined) == 4 * 4 + 1 * 1
    for key, (range_m, bearing_rad) in defined.items():
        assert batch[key] == pytest.approx((range_m, bearing_rad), abs=1e-12)


def test_estimate_names_parse_the_same_from_text_or_padded_bytes():
    cl._estimate_name.cache_clear()
    for raw in ("R12", b"R12\x00\x00\x00\x00", "R12 "):
        v = cl.decode_estimate(raw, 3.5, 99)
        assert v == cl.EstimateValue(12, "range_m", 3.5, 99)
    assert cl.decode_estimate(b"BSD3", 90.0, 1) == cl.EstimateValue(
        3, "bearing_sd_rad", math.pi / 2, 1
    )
    assert cl.decode_estimate("ALT", 1.0, 1) is None
    assert cl.decode_estimate("R2", math.nan, 1) is None
    assert cl.decode_estimate("R12", 4.0, 100) == cl.EstimateValue(12, "range_m", 4.0, 100)
    assert cl._estimate_name.cache_info().hits == 1  # a name heard again is not parsed again


def test_the_endpoint_counts_sequence_gaps_per_source_without_pymavlink_bookkeeping():
    from pymavlink import mavutil

    from ground.endpoints import _counting_post

    conn = mavutil.mavlink_connection("udpin:127.0.0.1:0")  # never read: only its counters
    try:
        post = _counting_post(conn)
        tx = {s: apm.MAVLink(_Sink(), srcSystem=s, srcComponent=191) for s in (1, 2)}
        rx = apm.MAVLink(_Sink())
        for k in range(300):  # source 2 loses every tenth message (and its seq wraps at 256)
            for s, mav in tx.items():
                packet = mav.named_value_float_encode(k, b"R3", 1.0).pack(mav)
                mav.seq = (mav.seq + 1) % 256
                if s == 2 and k % 10 == 9:
                    continue
                for msg in rx.parse_buffer(packet) or []:
                    post(msg)
        assert conn.mav_count == 300 + 270
        assert conn.mav_loss == 29  # the 30th gap is at the end: not yet seen
        assert not conn.messages.get("NAMED_VALUE_FLOAT")  # nothing filed away per message
    finally:
        conn.close()


def test_an_endpoint_link_still_receives_every_message_through_recv_match():
    """The stand-in keeps what pymavlink's `recv_match` needs (it skips unknown systems)."""
    import socket
    import time

    from ground.endpoints import EndpointLink, parse_endpoint
    from tests.conftest import free_port, wait_until

    port = free_port(socket.SOCK_DGRAM)
    got: list = []
    link = EndpointLink(parse_endpoint(f"udpin:127.0.0.1:{port}"), lambda _l, m, _t: got.append(m))
    tx = apm.MAVLink(_Sink(), srcSystem=5, srcComponent=191)
    link.start()
    try:
        with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as out:
            wait_until(lambda: link.up, 10.0, "the endpoint open")
            for k in range(50):
                packet = tx.named_value_float_encode(k, b"R2", 1.0).pack(tx)
                out.sendto(packet, ("127.0.0.1", port))
                tx.seq = (tx.seq + 1) % 256
                time.sleep(0.002)
            wait_until(lambda: len(got) == 50, 10.0, "50 messages through the link")
            counts = (link._conn.mav_count, link._conn.mav_loss)
    finally:
        link.close()
    assert [m.time_boot_ms for m in got] == list(range(50))
    assert counts == (50, 0)
