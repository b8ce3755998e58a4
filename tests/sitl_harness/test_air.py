"""The air node in-process: who receives what, with which measurements, delays and refusals."""

from __future__ import annotations

import asyncio
import math
import threading

import pytest
import zenoh

from radio_drivers import open_radio
from radio_drivers.zenoh import session_config
from sitl_harness import air as air_mod
from sitl_harness.air import AirConfig, AirNode, AirNodeError
from sitl_harness.channel import ChannelParams
from sitl_harness.errors import ParameterError
from sitl_harness.truth import TruthPose, truth_key
from tests.conftest import until


class TruthPublisher:
    """Publishes fixed truth poses every 50 ms from a thread, as a vehicle simulator would."""

    def __init__(self, swarm: str, endpoint: str, poses: dict[str, tuple[float, float, float]]):
        self.swarm, self.poses = swarm, dict(poses)
        self.session = zenoh.open(session_config("client", connect=[endpoint]))
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)

    def _run(self) -> None:
        while not self._stop.is_set():
            for node, (north, east, yaw) in list(self.poses.items()):
                pose = TruthPose(node, 0.0, north, east, 1.0, yaw)
                self.session.put(truth_key(self.swarm, node), pose.encode())
            self._stop.wait(0.05)

    def __enter__(self) -> TruthPublisher:
        self._thread.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self._stop.set()
        self._thread.join()
        self.session.close()


def quiet_channel(**kw) -> ChannelParams:
    base = dict(rssi_noise_db=0.0, lobes=False, uwb_noise_m=0.0, measure="both")
    base.update(kw)
    return ChannelParams(**base)


async def test_delivers_with_model_measurements_and_skips_nodes_without_pose(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    config = AirConfig("a", listen=(endpoint,), seed=1, channel=quiet_channel(max_range_m=5.0))
    poses = {"1": (0.0, 0.0, 0.0), "2": (0.0, 2.0, 0.0), "3": (10.0, 0.0, 0.0)}
    with AirNode(config) as air, TruthPublisher("a", endpoint, poses):
        await until(lambda: len(air.poses()) == 3)
        spec = f"zenoh:a/{{}}?connect={endpoint}"
        async with (
            open_radio(spec.format(1)) as r1,
            open_radio(spec.format(2)) as r2,
            open_radio(spec.format(3)) as r3,
            open_radio(spec.format(4)) as r4,  # has no truth pose
        ):
            await r1.wait_peers(lambda p: {"2", "3", "4"} <= p, 10.0)
            await r1.send(b"from-1")
            frame = await r2.recv(timeout_s=10.0)
            assert (frame.payload, frame.source) == (b"from-1", "1")
            assert frame.rssi_dbm == pytest.approx(-63.0 - 20.0 * math.log10(2.0))
            assert frame.range_m == pytest.approx(2.0)
            await r4.send(b"ghost")
            await r2.send(b"from-2")
            assert (await r1.recv(timeout_s=10.0)).payload == b"from-2"
            await until(lambda: air.stats.transmissions == 3)
            await asyncio.sleep(0.2)
            assert r3.pending() == 0  # 10 m away: beyond max_range_m
            assert r4.pending() == 0  # no truth pose: hears nothing
            s = air.stats
            assert (s.delivered, s.out_of_range, s.no_pose, s.lost) == (2, 2, 1, 0)


async def test_delayed_links_arrive_in_order_and_uwb_only_has_no_rssi(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    channel = quiet_channel(measure="uwb", delay_s=0.05)
    with (
        AirNode(AirConfig("d", listen=(endpoint,), channel=channel)) as air,
        TruthPublisher("d", endpoint, {"1": (0.0, 0.0, 0.0), "2": (3.0, 4.0, 0.0)}),
    ):
        await until(lambda: len(air.poses()) == 2)
        async with (
            open_radio(f"zenoh:d/1?connect={endpoint}") as r1,
            open_radio(f"zenoh:d/2?connect={endpoint}") as r2,
        ):
            await r1.wait_peers(lambda p: "2" in p, 10.0)
            for i in range(5):
                await r1.send(bytes([i]))
            frames = [await r2.recv(timeout_s=10.0) for _ in range(5)]
            assert [f.payload[0] for f in frames] == list(range(5))
            assert all(f.rssi_dbm is None and f.range_m == pytest.approx(5.0) for f in frames)
            assert all(f.raw.delay_s == pytest.approx(0.05) for f in frames)


async def test_stale_and_bad_truth_poses_are_refused(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    config = AirConfig("s", listen=(endpoint,), channel=quiet_channel(), pose_timeout_s=0.2)
    with AirNode(config) as air:
        session = zenoh.open(session_config("client", connect=[endpoint]))
        try:
            session.put(truth_key("s", "1"), TruthPose("1", 0, 0, 0, 1, 0).encode())
            session.put(truth_key("s", "2"), b"{not json")
            await until(lambda: air.stats.poses == 1 and air.stats.bad_pose == 1)
            await asyncio.sleep(0.3)  # pose of node 1 is now stale
            async with open_radio(f"zenoh:s/1?connect={endpoint}") as r1:
                await r1.send(b"x")
                await until(lambda: air.stats.no_pose == 1)
        finally:
            session.close()


async def test_client_mode_air_node_waits_for_and_joins_an_existing_router(tcp_port):
    endpoint = f"tcp/127.0.0.1:{tcp_port}"
    config = AirConfig("c", listen=(), connect=(endpoint,), channel=quiet_channel())
    air = AirNode(config)
    starter = threading.Thread(target=air.start)
    starter.start()  # the router is not there yet: the air node keeps trying
    await asyncio.sleep(0.3)
    router = zenoh.open(session_config("router", listen=[endpoint]))
    try:
        await asyncio.to_thread(starter.join, 30)
        assert air.endpoints == (endpoint,)
        with TruthPublisher("c", endpoint, {"1": (0.0, 0.0, 0.0), "2": (1.0, 0.0, 0.0)}):
            await until(lambda: len(air.poses()) == 2)
            async with (
                open_radio(f"zenoh:c/1?connect={endpoint}") as r1,
                open_radio(f"zenoh:c/2?connect={endpoint}") as r2,
            ):
                await r1.wait_peers(lambda p: "2" in p, 10.0)
                await r2.send(b"via-router")
                frame = await r1.recv(timeout_s=10.0)
                assert frame.payload == b"via-router" and frame.range_m == pytest.approx(1.0)
    finally:
        air.stop()
        router.close()


def test_config_and_cli_arguments_are_validated(tcp_port):
    with pytest.raises(ParameterError, match="swarm name"):
        AirConfig("bad/name")
    with pytest.raises(ParameterError, match="listen endpoint or a router"):
        AirConfig("a", listen=())
    parser = __import__("argparse").ArgumentParser()
    air_mod.configure(parser)
    args = parser.parse_args(["--swarm", "x", "--loss-prob", "0.2", "--no-lobes", "--seed", "4"])
    config = air_mod.config_from_args(args)
    assert config.listen == (air_mod.DEFAULT_ENDPOINT,) and config.seed == 4
    assert config.channel.loss_prob == 0.2 and not config.channel.lobes
    assert air_mod.run(parser.parse_args(["--swarm", "x", "--loss-prob", "2"])) == 2
    # argv round trip: the process command line encodes the same configuration
    argv = air_mod.air_argv(config)
    assert air_mod.config_from_args(parser.parse_args(argv[4:])) == config
    other = AirConfig("y", listen=(), connect=("tcp/127.0.0.1:1",), connect_timeout_s=2.5)
    assert air_mod.config_from_args(parser.parse_args(air_mod.air_argv(other)[4:])) == other
    blocker = AirNode(AirConfig("a", listen=(f"tcp/127.0.0.1:{tcp_port}",))).start()
    try:
        with pytest.raises(AirNodeError, match="cannot open zenoh"):
            AirNode(AirConfig("b", listen=(f"tcp/127.0.0.1:{tcp_port}",))).start()
    finally:
        blocker.stop()
