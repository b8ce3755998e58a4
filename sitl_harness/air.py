"""The air node: the emulated radio channel between zenoh radios, applied per receiver.

It listens to every transmission (`swarmlink/<swarm>/air/tx/<node>`) and to every ground-truth pose
(`swarmlink/<swarm>/truth/<node>`). For each transmission it samples the channel model once over
the current poses (`sitl_harness.channel.sample_links`, the function the batch simulator uses) and
delivers the payload to each receiver whose link delivered it, after the link's delay, on
`swarmlink/<swarm>/air/rx/<receiver>` with the source and measured RSSI/range in the attachment.
A node without a fresh truth pose neither transmits nor receives (counted in `stats`).

It can host the zenoh router in-process (`listen` endpoints: mode router), so a swarm on one machine
needs no zenohd, or join an existing router (`connect` only: mode client). In-process use:

    with AirNode(AirConfig("demo", listen=("tcp/127.0.0.1:7447",), seed=1)) as air:
        ...                       # vehicles publish truth, drivers connect to the endpoint
    print(air.stats)

As a process: `swarmlink air --swarm demo --listen tcp/127.0.0.1:7447 --seed 1 [channel options]`
(see `configure`); `spawn_air_process` starts that and waits until it listens. Across hosts:
`--listen tls/HOST:PORT --zenoh-config FILE` with certificates and access control
(configs/zenoh-tls.example.json5).
"""

from __future__ import annotations

import argparse
import collections
import dataclasses
import heapq
import itertools
import logging
import math
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import zenoh

from radio_drivers.errors import RadioSpecError
from radio_drivers.zenoh import RxMeta, check_name, rx_key, session_config, tls_hint, tx_key
from sitl_harness.channel import ChannelParams, sample_links
from sitl_harness.errors import HarnessError, ParameterError
from sitl_harness.truth import TruthPose, truth_key

log = logging.getLogger(__name__)

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
READY_LINE = "air node listening"


class AirNodeError(HarnessError):
    """The air node could not start (bad endpoint, port in use, router unreachable)."""


@dataclass(frozen=True, slots=True)
class AirConfig:
    """What an air node needs: the swarm, where to listen/connect, the seed and the channel."""

    swarm: str
    listen: tuple[str, ...] = (DEFAULT_ENDPOINT,)  #: host a router here (empty: join `connect`)
    connect: tuple[str, ...] = ()  #: other routers to join
    seed: int = 0
    channel: ChannelParams = field(default_factory=ChannelParams)
    pose_timeout_s: float = 5.0  #: a node whose last truth pose is older does not take part
    connect_timeout_s: float = 10.0  #: how long a client-mode air node retries its router
    zenoh_config: str | None = None  #: JSON5 file: TLS, access control (zenoh-tls.example.json5)

    def __post_init__(self) -> None:
        try:
            check_name("swarm", self.swarm)
        except ValueError as exc:
            raise ParameterError(str(exc)) from None
        if not self.listen and not self.connect:
            raise ParameterError("an air node needs a listen endpoint or a router to connect to")
        if not self.pose_timeout_s > 0:
            raise ParameterError(f"pose_timeout_s={self.pose_timeout_s} must be > 0")


@dataclass(slots=True)
class AirStats:
    """Counters of an air node: transmissions heard, deliveries, and why frames did not arrive."""

    transmissions: int = 0
    delivered: int = 0
    lost: int = 0  #: dropped by the loss model
    out_of_range: int = 0
    no_pose: int = 0  #: transmissions from a node without a fresh truth pose
    bad_pose: int = 0  #: truth payloads that did not parse
    poses: int = 0


class _DelayLine:
    """Publishes deliveries at their due time from one thread (for links with a delay)."""

    def __init__(self) -> None:
        self._heap: list[tuple[float, int, Any, bytes, bytes]] = []
        self._counter = itertools.count()
        self._cond = threading.Condition()
        self._stopped = False
        self._thread = threading.Thread(target=self._run, name="air-delay-line", daemon=True)
        self._thread.start()

    def schedule(self, due_s: float, publisher: Any, payload: bytes, attachment: bytes) -> None:
        with self._cond:
            heapq.heappush(self._heap, (due_s, next(self._counter), publisher, payload, attachment))
            self._cond.notify()

    def _run(self) -> None:
        while True:
            with self._cond:
                while not self._stopped and (not self._heap or self._heap[0][0] > time.monotonic()):
                    timeout = self._heap[0][0] - time.monotonic() if self._heap else None
                    self._cond.wait(timeout)
                if self._stopped:
                    return
                _, _, publisher, payload, attachment = heapq.heappop(self._heap)
            try:
                publisher.put(payload, attachment=attachment)
            except Exception as exc:  # a closing session: nothing left to deliver to
                log.debug("delayed delivery failed: %s", exc)

    def stop(self) -> None:
        with self._cond:
            self._stopped = True
            self._cond.notify()
        self._thread.join(timeout=5.0)


class AirNode:
    """The channel emulator of one swarm: start(), stop() (or a with-block); thread-safe stats."""

    def __init__(self, config: AirConfig) -> None:
        self.config = config
        self.stats = AirStats()
        self._rng = np.random.default_rng(config.seed)
        self._lock = threading.Lock()
        self._poses: dict[str, tuple[TruthPose, float]] = {}  # node -> (pose, monotonic rx time)
        self._publishers: dict[str, Any] = {}
        self._session: Any = None
        self._entities: list[Any] = []
        self._delay: _DelayLine | None = None

    @property
    def endpoints(self) -> tuple[str, ...]:
        """Where radios connect: the listen endpoints, else the router this node joined."""
        return self.config.listen or self.config.connect

    def start(self) -> AirNode:
        """Open the zenoh session (hosting the router when listening) and start forwarding."""
        cfg = self.config
        mode = "router" if cfg.listen else "client"
        # a client keeps trying to reach its router for connect_timeout_s; a router fails at once
        deadline = time.monotonic() + (cfg.connect_timeout_s if mode == "client" else 0.0)
        while True:
            try:
                config = session_config(
                    mode, connect=cfg.connect, listen=cfg.listen, config_file=cfg.zenoh_config
                )
                self._session = zenoh.open(config)
                break
            except RadioSpecError as exc:
                raise AirNodeError(str(exc)) from exc
            except zenoh.ZError as exc:
                if time.monotonic() < deadline:
                    time.sleep(0.1)
                    continue
                where = ", ".join(cfg.listen) if cfg.listen else ", ".join(cfg.connect)
                raise AirNodeError(
                    f"air node for swarm {cfg.swarm!r} cannot open zenoh on {where}: {exc} "
                    "(port in use? router not running?)"
                    + tls_hint([*cfg.listen, *cfg.connect], cfg.zenoh_config)
                ) from exc
        self._delay = _DelayLine()
        s = self._session
        self._entities.append(s.declare_subscriber(truth_key(cfg.swarm), self._on_truth))
        self._entities.append(s.declare_subscriber(tx_key(cfg.swarm), self._on_tx))
        log.info("air node for swarm %s on %s (%s)", cfg.swarm, self.endpoints, mode)
        return self

    def stop(self) -> None:
        """Stop forwarding and close the session (idempotent)."""
        if self._delay is not None:
            self._delay.stop()
            self._delay = None
        session, self._session = self._session, None
        self._entities.clear()
        self._publishers.clear()
        if session is not None:
            session.close()

    def __enter__(self) -> AirNode:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def poses(self) -> dict[str, TruthPose]:
        """The latest truth pose of every node heard from (fresh or not)."""
        with self._lock:
            return {node: pose for node, (pose, _) in self._poses.items()}

    # zenoh threads -----------------------------------------------------------------------------

    def _on_truth(self, sample: Any) -> None:
        try:
            pose = TruthPose.decode(sample.payload.to_bytes())
        except ValueError:
            with self._lock:
                self.stats.bad_pose += 1
            return
        node = str(sample.key_expr).rsplit("/", 1)[-1]
        with self._lock:
            self._poses[node] = (pose, time.monotonic())
            self.stats.poses += 1

    def _on_tx(self, sample: Any) -> None:
        source = str(sample.key_expr).rsplit("/", 1)[-1]
        payload = sample.payload.to_bytes()
        deliveries = self._apply_channel(source)
        if not deliveries:
            return
        now = time.monotonic()
        for node, rssi, rng, delay in deliveries:
            publisher = self._publisher(node)
            if publisher is None:
                return
            attachment = RxMeta(source, rssi, rng, delay).encode()
            if delay > 0 and self._delay is not None:
                self._delay.schedule(now + delay, publisher, payload, attachment)
            else:
                publisher.put(payload, attachment=attachment)

    def _publisher(self, node: str) -> Any:
        with self._lock:
            publisher = self._publishers.get(node)
            if publisher is None and self._session is not None:
                # BLOCK: only the channel model loses frames, never a full zenoh queue
                publisher = self._publishers[node] = self._session.declare_publisher(
                    rx_key(self.config.swarm, node),
                    congestion_control=zenoh.CongestionControl.BLOCK,
                )
            return publisher

    def _apply_channel(self, source: str) -> list[tuple[str, float | None, float | None, float]]:
        """Sample the channel for one transmission: [(receiver, rssi, range, delay)]."""
        cfg, params = self.config, self.config.channel
        now = time.monotonic()
        with self._lock:
            self.stats.transmissions += 1
            fresh = sorted(
                (node, pose)
                for node, (pose, seen) in self._poses.items()
                if now - seen <= cfg.pose_timeout_s
            )
            nodes = [node for node, _ in fresh]
            if source not in nodes:
                self.stats.no_pose += 1
                return []
            pos = np.array([[p.north_m, p.east_m] for _, p in fresh])
            height = np.array([p.height_m for _, p in fresh])
            yaw = np.array([p.yaw_rad for _, p in fresh])
            links = sample_links(params, self._rng, pos, height, yaw)
            j = nodes.index(source)
            out = []
            for i, node in enumerate(nodes):
                if i == j:
                    continue
                if not links.delivered[i, j]:
                    if links.true_range_m[i, j] > params.max_range_m:
                        self.stats.out_of_range += 1
                    else:
                        self.stats.lost += 1
                    continue
                rssi = float(links.rssi_dbm[i, j]) if params.measures_rssi else None
                rng = float(links.range_m[i, j]) if params.measures_range else None
                out.append((node, rssi, rng, float(links.delay_s[i, j])))
            self.stats.delivered += len(out)
            return out


# ---- the `swarmlink air` command ----------------------------------------------------------------


def configure(parser: argparse.ArgumentParser) -> None:
    """Arguments of `swarmlink air`: the swarm, endpoints, seed and the channel model."""
    d = ChannelParams()
    parser.add_argument("--swarm", required=True, help="swarm name (zenoh:<swarm>/<node>)")
    parser.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"host the zenoh router here (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--connect", action="append", default=[], metavar="ENDPOINT", help="join this router"
    )
    parser.add_argument("--seed", type=int, default=0, help="seed of the channel's noise")
    parser.add_argument("--pose-timeout-s", type=float, default=5.0, help="truth pose lifetime")
    parser.add_argument(
        "--connect-timeout-s", type=float, default=10.0, help="how long to retry --connect"
    )
    parser.add_argument("--stats-every-s", type=float, default=10.0, help="progress line period")
    parser.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="zenoh JSON5 config to start from: TLS, access control "
        "(configs/zenoh-tls.example.json5); endpoints and mode come from the options",
    )
    g = parser.add_argument_group("channel model (sitl_harness/channel.py)")
    g.add_argument("--measure", choices=("rssi", "uwb", "both"), default=d.measure)
    g.add_argument("--pn-dbm", type=float, default=d.pn_dbm, help="RSSI at 1 m")
    g.add_argument("--gamma", type=float, default=d.gamma, help="space-loss exponent")
    g.add_argument("--rssi-noise-db", type=float, default=d.rssi_noise_db)
    g.add_argument("--no-lobes", action="store_true", help="switch the antenna lobes off")
    g.add_argument(
        "--lobe-weights",
        type=lambda s: tuple(float(v) for v in s.split(",")),
        default=d.lobe_weights,
        metavar="A1,B1,A2,B2,A3,B3",
    )
    g.add_argument("--loss-prob", type=float, default=d.loss_prob)
    g.add_argument("--delay-s", type=float, default=d.delay_s)
    g.add_argument("--delay-jitter-s", type=float, default=d.delay_jitter_s)
    g.add_argument("--max-range-m", type=float, default=d.max_range_m)
    g.add_argument("--uwb-noise-m", type=float, default=d.uwb_noise_m)


def config_from_args(args: argparse.Namespace) -> AirConfig:
    """The AirConfig of parsed `swarmlink air` arguments (ParameterError for bad values)."""
    channel = ChannelParams(
        pn_dbm=args.pn_dbm,
        gamma=args.gamma,
        rssi_noise_db=args.rssi_noise_db,
        lobes=not args.no_lobes,
        lobe_weights=args.lobe_weights,
        loss_prob=args.loss_prob,
        delay_s=args.delay_s,
        delay_jitter_s=args.delay_jitter_s,
        max_range_m=args.max_range_m,
        uwb_noise_m=args.uwb_noise_m,
        measure=args.measure,
    )
    listen = tuple(args.listen or (() if args.connect else (DEFAULT_ENDPOINT,)))
    return AirConfig(
        swarm=args.swarm,
        listen=listen,
        connect=tuple(args.connect),
        seed=args.seed,
        channel=channel,
        pose_timeout_s=args.pose_timeout_s,
        connect_timeout_s=args.connect_timeout_s,
        zenoh_config=args.zenoh_config,
    )


def run(args: argparse.Namespace) -> int:
    """Run an air node until interrupted (Ctrl-C / SIGTERM), printing a stats line now and then."""
    from sitl_harness.fullstack.processes import sigterm_as_interrupt

    try:
        config = config_from_args(args)
        air = AirNode(config).start()
    except (ParameterError, AirNodeError) as exc:
        print(f"swarmlink air: {exc}", file=sys.stderr)
        return 2
    channel = {k: v for k, v in dataclasses.asdict(config.channel).items()}
    print(
        f"{READY_LINE} on {', '.join(air.endpoints)} for swarm {config.swarm} "
        f"(seed {config.seed}; channel {channel})",
        flush=True,
    )
    period = args.stats_every_s if args.stats_every_s > 0 else math.inf
    try:
        with sigterm_as_interrupt():
            while True:
                time.sleep(min(period, 3600.0))
                print(f"air {config.swarm}: {air.stats}", flush=True)
    except KeyboardInterrupt:
        pass
    finally:
        air.stop()
        print(f"air {config.swarm} stopped: {air.stats}", flush=True)
    return 0


def air_argv(config: AirConfig, python: str = sys.executable) -> list[str]:
    """The command line that runs `config` as its own process (`swarmlink air ...`)."""
    c = config.channel
    argv = [python, "-m", "swarmlink", "air", "--swarm", config.swarm, "--seed", str(config.seed)]
    for endpoint in config.listen:
        argv += ["--listen", endpoint]
    for endpoint in config.connect:
        argv += ["--connect", endpoint]
    argv += ["--pose-timeout-s", repr(config.pose_timeout_s), "--measure", c.measure]
    argv += ["--connect-timeout-s", repr(config.connect_timeout_s)]
    if config.zenoh_config is not None:
        argv += ["--zenoh-config", config.zenoh_config]
    argv += ["--pn-dbm", repr(c.pn_dbm), "--gamma", repr(c.gamma)]
    argv += ["--rssi-noise-db", repr(c.rssi_noise_db), "--loss-prob", repr(c.loss_prob)]
    argv += ["--delay-s", repr(c.delay_s), "--delay-jitter-s", repr(c.delay_jitter_s)]
    argv += ["--max-range-m", repr(c.max_range_m), "--uwb-noise-m", repr(c.uwb_noise_m)]
    argv += ["--lobe-weights", ",".join(repr(w) for w in c.lobe_weights)]
    if not c.lobes:
        argv.append("--no-lobes")
    return argv


def spawn_air_process(
    config: AirConfig, timeout_s: float = 30.0, extra_args: Sequence[str] = ()
) -> subprocess.Popen[str]:
    """Start `swarmlink air` for `config` and return once it listens (AirNodeError if it fails).

    The caller owns the process: terminate() and wait() it. Its stdout is a pipe of text lines.
    It dies with the caller (`supervised_popen`), whatever kills the caller.
    """
    from sitl_harness.fullstack.processes import supervised_popen

    proc = supervised_popen(
        [*air_argv(config), *extra_args],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        bufsize=1,
    )
    lines: collections.deque[str] = collections.deque(maxlen=200)
    ready = threading.Event()

    def drain() -> None:  # keep reading so the pipe never fills; keep the last lines
        assert proc.stdout is not None
        for line in proc.stdout:
            lines.append(line.rstrip())
            if READY_LINE in line:
                ready.set()
        ready.set()

    threading.Thread(target=drain, name="air-stdout", daemon=True).start()
    ready.wait(timeout_s)
    if not any(READY_LINE in line for line in lines):
        proc.kill()
        proc.wait()
        tail = "\n".join(list(lines)[-20:]) or "(no output)"
        raise AirNodeError(f"air node did not start within {timeout_s} s:\n{tail}")
    return proc
