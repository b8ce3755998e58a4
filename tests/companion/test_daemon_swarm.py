"""Two daemons, two built-in vehicles and the air node on loopback: the estimates converge.

Vehicles and the air node are processes; both daemons run in this process on one event loop
(same monotonic clock, so their flight logs line up for the truth comparison). The truth is
what each daemon logged of its own position and heading.
"""

from __future__ import annotations

import asyncio
import bisect
import math
import socket
from pathlib import Path

import numpy as np
from mcap.reader import make_reader

from companion.config import drone_config
from companion.daemon import Daemon
from companion.flightlog import TOPICS, read_flightlog
from tests.companion.test_daemon import Procs, procs  # noqa: F401 - the fixture
from tests.conftest import free_port

FLY_S = 10.0
HOMES = {1: (1.0, 1.0), 2: (3.0, 3.0)}


def _interp(track: list[dict], t: float) -> tuple[float, float, float] | None:
    times = [s["t_s"] for s in track]
    i = bisect.bisect_left(times, t)
    if i == 0 or i >= len(track):
        return None
    a, b = track[i - 1], track[i]
    w = (t - a["t_s"]) / (b["t_s"] - a["t_s"])
    yaw = a["yaw_rad"] + w * math.remainder(b["yaw_rad"] - a["yaw_rad"], 2 * math.pi)
    return (a["north_m"] + w * (b["north_m"] - a["north_m"]),
            a["east_m"] + w * (b["east_m"] - a["east_m"]), yaw)  # fmt: skip


def _errors(own: list[dict], other: list[dict], estimates: list[dict]) -> list[tuple[float, float]]:
    """(t, |estimated - true| relative position in the own body frame) per estimate."""
    out = []
    for e in estimates:
        a, b = _interp(own, e["t_s"]), _interp(other, e["t_s"])
        if a is None or b is None:
            continue
        dn, de = b[0] - a[0], b[1] - a[1]
        c, s = math.cos(a[2]), math.sin(a[2])
        x_true, y_true = c * dn + s * de, -s * dn + c * de
        out.append((e["t_s"], math.hypot(e["x_m"] - x_true, e["y_m"] - y_true)))
    return out


async def test_two_daemons_estimate_each_other(tmp_path: Path, procs: Procs):  # noqa: F811
    swarm = "t6"
    router = f"tcp/127.0.0.1:{free_port()}"
    procs.start(
        ["-m", "swarmlink", "air", "--swarm", swarm, "--listen", router, "--seed", "6",
         "--measure", "both"],
        ready="air node listening",
    )  # fmt: skip
    daemons = []
    for node, (n, e) in HOMES.items():
        port = free_port(socket.SOCK_DGRAM)
        procs.vehicle(port, node, f"{n},{e}", "--swarm", swarm, "--zenoh", router)
        cfg = drone_config(
            node,
            swarm=swarm,
            autopilot={"connection": f"udpout:127.0.0.1:{port}", "connect_timeout_s": 20.0},
            radio={"spec": f"zenoh:{{swarm}}/{{node}}?connect={router}"},
            flight={"arm_and_takeoff": True, "takeoff_height_m": 1.0},
            log={"path": str(tmp_path / "d{node}.mcap"), "flush_interval_s": 0.5},
            safety={"shutdown_action": "land" if node == 1 else "handback"},
            # drone 2 runs 8 position hypotheses per neighbour (the paper's one filter on 1)
            ekf={"hypotheses": 1 if node == 1 else 8},
        )
        daemons.append(Daemon(cfg))
    runs = [asyncio.create_task(d.run(FLY_S)) for d in daemons]
    try:
        await asyncio.wait_for(asyncio.gather(*runs), FLY_S + 60.0)
    finally:
        for d, r in zip(daemons, runs, strict=True):
            if not r.done():
                d.stop("test teardown")
        await asyncio.gather(*runs, return_exceptions=True)

    logs = {node: tmp_path / f"d{node}.mcap" for node in HOMES}
    tracks = {n: [r.data for r in read_flightlog(p, {"/own_state"})] for n, p in logs.items()}
    for me, other in ((1, 2), (2, 1)):
        d = daemons[me - 1]
        assert d.stats.received > 0.5 * 5 * (FLY_S - 5), d.stats  # ~5 Hz from the other
        assert not d.stats.rejected
        est = [r.data for r in read_flightlog(logs[me], {"/estimate"})]
        assert est and {e["sender_id"] for e in est} == {other}
        assert all(len(e["state"]) == len(e["variance"]) == 10 for e in est)
        # a covariance: positive variances, a position block with |corr| <= 1
        assert all(min(e["variance"]) > 0 for e in est)
        assert all(e["cov_xy"] ** 2 <= e["variance"][0] * e["variance"][1] for e in est)
        errs = _errors(tracks[me], tracks[other], est)
        t_end = errs[-1][0]
        late = [err for t, err in errs if t > t_end - 5.0]
        assert len(late) > 12
        # UWB range (0.1 m noise) + RSSI: ~0.2 m on a quiet machine, 0.13-1.31 m over 7 runs
        # on a loaded one (delay; 0.85 in one CI-like run): a sanity bound on the estimate; what
        # catches a filter that ignores its ranges is the variance check below
        assert float(np.median(late)) < 1.5, (me, late)
        # what its measurements taught it: from the prior's 25 m^2 to well under 1 m^2 (a
        # filter that ignored them only predicts: its variance grows)
        var_xy = [e["variance"][0] + e["variance"][1] for e in est]
        assert var_xy[0] > 20.0 and float(np.median(var_xy[-25:])) < 1.0, (me, var_xy[-25:])
        rec = [r.data for r in read_flightlog(logs[me], {"/reception"})]
        assert all(r["rssi_dbm"] is not None and r["range_m"] is not None for r in rec)
        # the shutdown: drone 1 lands, drone 2 is handed back in ArduPilot's position hold
        last = [r.data for r in read_flightlog(logs[me], {"/event"})][-1]
        assert last["kind"] == "shutdown_action", last
        assert last["message"] == ("land" if me == 1 else "handback"), last
        if me == 2:  # hold() waits until the vehicle reports the mode
            assert last["detail"]["mode"] == "LOITER", last

    # the MCAP files carry every topic of the flight log and read back with `mcap` itself
    for path in logs.values():
        with open(path, "rb") as f:
            summary = make_reader(f).get_summary()
        topics = {c.topic for c in summary.channels.values()}
        assert {"/own_state", "/reception", "/estimate", "/command", "/event"} <= topics
        assert topics <= set(TOPICS)
        assert summary.statistics.message_count > 200
