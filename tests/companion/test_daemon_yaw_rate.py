"""The autopilot's yaw rate reaches the daemon's Brain (BrainParams.yaw_rate_model).

A real built-in vehicle (in this event loop, real MAVLink over UDP) and a real daemon flying it
with the default method: a gust turns the vehicle off its held heading, its yaw controller turns
it back, ATTITUDE.yawspeed reports the turn, and the Brain steps with that rate in its own state;
the Brain passes it on to the filter only when `yaw_rate_model` is on.
"""

from __future__ import annotations

import math
import socket

import numpy as np

from companion.core.brain import Brain
from companion.core.methods import DEFAULT_METHOD, METHODS
from companion.core.types import NeighbourMessage, OwnState, Reception
from companion.daemon import Daemon
from tests.faults.mavlink_faults import flying, flying_config, free_port, running_vehicle


async def test_a_turning_vehicle_gives_the_daemons_brain_its_yaw_rate(tmp_path) -> None:
    assert METHODS[DEFAULT_METHOD].get("yaw_rate_model")  # the default method predicts with it
    port = free_port(socket.SOCK_DGRAM)
    async with running_vehicle(port, "ardupilot") as server:
        daemon = Daemon(flying_config(tmp_path, port, f"yawrate{port}"))
        async with flying(daemon) as until:
            assert daemon.brain.params.yaw_rate_model
            seen: list[OwnState] = []
            step = daemon.brain.step

            def recording_step(t_s, own, receptions):
                seen.append(own)
                return step(t_s, own, receptions)

            daemon.brain.step = recording_step
            await until(lambda: len(seen) >= 5, "Brain steps while holding the heading")
            assert all(abs(s.yaw_rate_radps) < 1e-3 for s in seen)
            n_held = len(seen)
            server.vehicle.yaw_rad += 1.0  # a gust: 1 rad off the heading the daemon holds
            await until(lambda: any(s.yaw_rate_radps < -0.5 for s in seen), "the turn back")
            await until(lambda: abs(seen[-1].yaw_rate_radps) < 0.01, "the heading regained")
    turning = [s for s in seen[n_held:] if abs(s.yaw_rate_radps) > 0.05]
    assert turning and all(s.yaw_rate_radps < 0 for s in turning)  # back, clockwise negative
    assert min(s.yaw_rate_radps for s in turning) >= -math.pi / 2 - 0.01  # its rate limit


def _step_twice(params, rate: float):
    brain = Brain(params, 1)
    # the same turning own states (0.8 rad/s); only the reported rate differs between calls
    own = [OwnState(t, 0.3, 0.0, 0.1 + 0.8 * t, 1.0, 2.0, 2.0, yaw_rate_radps=rate)
           for t in (0.0, 0.2, 0.4)]  # fmt: skip
    rx = Reception(NeighbourMessage(2, 1, 0.0, 0.2, 1.0, 1.0), 0.0, -65.0)
    brain.step(0.0, own[0], [rx])
    brain.step(0.4, own[2], [Reception(NeighbourMessage(2, 2, 0.0, 0.2, 1.0, 1.0), 0.4, -64.0)])
    return brain.state.x.copy()


def test_the_brain_uses_the_own_yaw_rate_only_with_the_yaw_rate_model() -> None:
    from companion.config import drone_config

    on = drone_config(1, task={"method": "paper"}, ekf={"yaw_rate_model": True}).brain_params()
    off = drone_config(1, task={"method": "paper"}).brain_params()
    assert not np.array_equal(_step_twice(on, 0.8), _step_twice(on, 0.0))
    assert np.array_equal(_step_twice(off, 0.8), _step_twice(off, 0.0))
