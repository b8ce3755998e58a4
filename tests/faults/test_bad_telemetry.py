"""Bad telemetry never reaches the filters: own states and neighbour messages are sanity-checked.

The pure check (`companion.core.sanity`) on batches; a flying daemon whose vehicle reports NaN,
infinite or absurd values, or whose samples go back in time (refused, counted, commanding stops
and resumes, nothing absurd logged as own state); absurd numbers from a keyed insider (refused,
counted, no filter for them); and a filter that goes bad anyway, reset by the health check.
"""

from __future__ import annotations

import math
import secrets
import socket
import time
from pathlib import Path

import numpy as np
import pytest

from companion import protocol
from companion.autopilot.mavlink import MavlinkAutopilot
from companion.config import drone_config
from companion.core.brain import Brain
from companion.core.sanity import (
    REASONS,
    SanityLimits,
    measurement_codes,
    measurement_problem,
    message_codes,
    message_problem,
    own_state_codes,
    own_state_problem,
)
from companion.core.types import NeighbourMessage, OwnState, Reception
from companion.daemon import Daemon
from companion.flightlog import read_flightlog, reject_counts
from companion.keys import load_swarm_keys
from radio_drivers.memory import MemoryMedium
from tests.faults.mavlink_faults import flying, flying_config, free_port, mavlink2, running_vehicle

NAN, INF = math.nan, math.inf
LPN, ATT = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink2.MAVLINK_MSG_ID_ATTITUDE

# -- the pure check ----------------------------------------------------------------------------

GOOD = {"vx": 0.5, "vy": -0.2, "yaw": 3.0, "h": 1.5, "n": 10.0, "e": -3.0, "t": 5.0}
CASES = [
    ({}, "ok"),
    ({"vx": NAN}, "not_finite"),
    ({"h": INF}, "not_finite"),
    ({"t": NAN}, "not_finite"),
    ({"vx": 25.0, "vy": 25.0}, "speed"),  # 35 m/s
    ({"h": -11.0}, "height"),
    ({"h": 501.0}, "height"),
    ({"yaw": 7.0}, "yaw"),
    ({"e": -2e5}, "position"),
    ({"t": 3.9}, "time_backwards"),  # the last accepted sample was at 4.0
    ({"t": 4.0}, "ok"),  # a repeat is not backwards
    ({"vx": NAN, "h": 1e4, "t": 0.0}, "not_finite"),  # the first failed check names it
]


def test_own_state_checks_are_batched_and_match_the_scalar_helper() -> None:
    fields = {k: np.array([GOOD[k] if k not in c else c[k] for c, _ in CASES]) for k in GOOD}
    batch = {k: v.reshape(3, 4) for k, v in fields.items()}
    codes = own_state_codes(batch["vx"], batch["vy"], batch["yaw"], batch["h"], batch["n"],
                            batch["e"], batch["t"], last_t_s=4.0)  # fmt: skip
    assert codes.shape == (3, 4)
    assert [REASONS[c] for c in codes.ravel()] == [want for _, want in CASES]
    for (case, want), code in zip(CASES, codes.ravel(), strict=True):
        g = {**GOOD, **case}
        own = OwnState(g["t"], g["vx"], g["vy"], g["yaw"], g["h"], g["n"], g["e"])
        assert (
            own_state_problem(own, 4.0)
            == (None if want == "ok" else want)
            == (None if code == 0 else REASONS[code])
        )
    assert own_state_problem(OwnState(0.0, 0, 0, 0, 1.0)) is None  # no sample before it
    tight = SanityLimits(max_speed_mps=2.0, max_height_m=3.0)
    assert own_state_problem(OwnState(0.0, 2.5, 0, 0, 1.0), None, tight) == "speed"
    with pytest.raises(ValueError, match="ordered"):
        SanityLimits(min_height_m=5.0, max_height_m=1.0)


def test_message_checks_refuse_what_a_keyed_insider_can_still_send() -> None:
    vx = np.array([0.3, 200.0, 0.0, 0.0, NAN])
    h = np.array([1.0, 1.0, -50.0, 1.0, 1.0])
    yaw = np.array([0.0, 0.0, 0.0, 20.0, 0.0])
    assert [REASONS[c] for c in message_codes(vx, 0.0, yaw, h)] == [
        "ok", "speed", "height", "yaw", "not_finite",
    ]  # fmt: skip
    assert message_problem(NeighbourMessage(2, 1, 0.0, -150.0, 0.0, 1.0)) == "speed"
    assert message_problem(NeighbourMessage(2, 1, 1.0, 1.0, 3.1, 327.0)) is None
    rssi = np.array([[-60.0, NAN, 45.0, -200.0, NAN, INF]])
    rng = np.array([[NAN, 3.0, NAN, NAN, -0.5, NAN]])
    assert [REASONS[c] for c in measurement_codes(rssi, rng)[0]] == [
        "ok", "ok", "rssi", "rssi", "range", "not_finite",
    ]  # fmt: skip
    assert measurement_problem(None, None) is None and measurement_problem(None, 2e3) == "range"


# -- own state at a flying daemon ----------------------------------------------------------------


async def test_a_flying_daemon_refuses_bad_own_states_and_resumes_after(tmp_path: Path) -> None:
    port = free_port(socket.SOCK_DGRAM)
    shift_s = [0.0]  # the autopilot link's clock: set back to make samples go back in time

    def autopilot(cfg):
        return MavlinkAutopilot(
            cfg.autopilot.connection, setpoint_rate_hz=cfg.rates.control_hz,
            max_speed_mps=cfg.safety.max_speed_mps + 1e-6,
            clock=lambda: time.monotonic() + shift_s[0],
        )  # fmt: skip

    faults = [
        ({(LPN, "vx"): NAN}, "not_finite"),
        ({(LPN, "vy"): INF}, "not_finite"),
        ({(LPN, "vx"): 80.0}, "speed"),
        ({(LPN, "z"): -1000.0}, "height"),  # 1 km up
        ({(LPN, "x"): 1e6}, "position"),
        ({(ATT, "yaw"): 100.0}, "yaw"),
        ("clock", "time_backwards"),
    ]
    async with running_vehicle(port, "ardupilot") as server:
        cfg = flying_config(tmp_path, port, f"telemetry{port}")
        daemon = Daemon(cfg, autopilot_factory=autopilot)
        async with flying(daemon) as until:
            st = daemon.stats
            for fault, reason in faults:
                withheld = st.setpoints_withheld["state_stale"]
                rejected = st.own_state_rejected[reason]
                if fault == "clock":
                    shift_s[0] = -1.0
                else:
                    server.corrupt = dict(fault)
                await until(lambda: st.own_state_rejected[reason] >= rejected + 3, reason)  # noqa: B023
                await until(
                    lambda: st.setpoints_withheld["state_stale"] > withheld,  # noqa: B023
                    f"commanding to stop on {reason}",
                )
                shift_s[0] = 0.0
                server.corrupt = {}
                sent = st.setpoints
                await until(lambda: st.setpoints >= sent + 5, f"commanding after {reason}")  # noqa: B023
        assert server.vehicle.armed and server.vehicle.airborne
    assert set(st.own_state_rejected) == {r for _, r in faults}
    log = tmp_path / "flight.mcap"
    own = [r.data for r in read_flightlog(log, {"/own_state"})]
    assert len(own) > 50
    for s in own:  # what reached the Brain: plausible, every sample
        values = [s[k] for k in ("vx_body_mps", "vy_body_mps", "yaw_rad", "height_m", "north_m")]
        assert all(math.isfinite(v) for v in values), s
        assert math.hypot(s["vx_body_mps"], s["vy_body_mps"]) < 5 and s["height_m"] < 3, s
        assert abs(s["yaw_rad"]) < 7 and abs(s["north_m"]) < 100, s
    logged = {why: n for (reason, why), n in reject_counts(log).items() if reason == "own_state"}
    assert logged == dict(st.own_state_rejected)  # each one logged (or counted in a summary)
    events = [r.data["kind"] for r in read_flightlog(log, {"/event"})]
    assert events.count("own_state_rejected") == 1  # one event, then counts


# -- neighbour messages ------------------------------------------------------------------------


async def test_absurd_messages_from_a_keyed_insider_never_reach_the_brain(tmp_path: Path) -> None:
    key_path = tmp_path / "swarm.key"
    key_path.write_text(secrets.token_hex(32) + "\n")
    key_path.chmod(0o600)
    codec = load_swarm_keys(key_path).codec()
    port = free_port(socket.SOCK_DGRAM)
    medium_name = f"insider{port}"
    seq = {2: protocol.sequence_start(time.time()), 3: protocol.sequence_start(time.time())}

    def message(sender: int, vx: float = 0.2, vy: float = 0.0, height: float = 1.0) -> bytes:
        seq[sender] += 1
        return codec.encode(NeighbourMessage(sender, seq[sender], vx, vy, 0.5, height))

    absurd = [dict(vx=200.0), dict(vy=-150.0), dict(height=-50.0), dict(vx=25.0, vy=25.0)]
    async with running_vehicle(port, "ardupilot") as server:
        cfg = flying_config(tmp_path, port, medium_name, key_file=str(key_path))
        daemon = Daemon(cfg)
        async with flying(daemon) as until, MemoryMedium.named(medium_name).radio("air") as air:
            for k in range(12):
                await air.send(message(2))  # a genuine neighbour
                await air.send(message(3, **absurd[k % len(absurd)]))  # the insider
            st = daemon.stats
            await until(lambda: st.received + st.rejected["implausible"] >= 24, "all 24 handled")
            await until(lambda: 2 in daemon.brain.neighbour_ids, "a filter for neighbour 2")
            assert st.received == 12 and st.rejected["implausible"] == 12
            assert 3 not in daemon.brain.neighbour_ids and st.brain_ignored == 0
            # a broken receiver: genuine messages heard with a range or an RSSI no radio gives
            medium = MemoryMedium.named(medium_name)
            for link in ({"range_m": -2.0}, {"rssi_dbm": 60.0}):
                medium.set_link("air", "1", **link)
                await air.send(message(2))
            await until(lambda: st.rejected["implausible"] == 14, "the two measurements refused")
            assert st.received == 12
        assert server.vehicle.armed
    rejects = [r.data for r in read_flightlog(tmp_path / "flight.mcap", {"/reject"})]
    why = {r["why"]: r.get("message", "") for r in rejects if r["reason"] == "implausible"}
    assert why.keys() == {"speed", "height", "range", "rssi"}
    assert "sender 3" in why["speed"] and "sender 3" in why["height"]
    assert "sender 2" in why["range"] and "range=-2.0" in why["range"]


# -- a filter that goes bad anyway --------------------------------------------------------------


def _corrupt_nan_state(x, P):
    x[0, 0] = NAN


def _corrupt_asymmetric(x, P):
    P[0, 0, 1] += 5.0


def _corrupt_not_positive(x, P):
    P[0, 0, 1] = P[0, 1, 0] = 1e3  # a correlation no covariance has (|P01| > sd0 sd1)


def _corrupt_infinite_variance(x, P):
    P[0, 4, 4] = INF


# (a corruption the next update repairs by itself, e.g. a huge variance of a measured state,
# needs no reset: these are the ones it cannot repair)
@pytest.mark.parametrize(
    "corrupt",
    [_corrupt_nan_state, _corrupt_asymmetric, _corrupt_not_positive, _corrupt_infinite_variance],
)
def test_a_filter_gone_bad_is_reset_by_the_health_check(corrupt) -> None:
    # the paper's one filter per neighbour (the corruptions index its state)
    brain = Brain(drone_config(1, task={"method": "paper"}).brain_params(), 1)

    def own(t: float) -> OwnState:
        return OwnState(t, 0.5, 0.0, 0.0, 1.0, 2.0, 2.0)

    def rx(t: float, seq: int) -> Reception:
        return Reception(NeighbourMessage(2, seq, 0.0, 0.3, 1.0, 1.0), t, -62.0)

    for k in range(5):
        _, diag = brain.step(0.2 * k, own(0.2 * k), [rx(0.2 * k, k + 1)])
    assert brain.neighbour_ids == (2,) and diag.n_reset == 0
    x, P = brain.state.x.copy(), brain.state.P.copy()
    corrupt(x, P)
    brain.state = brain.state._replace(x=x, P=P)
    cmd, diag = brain.step(1.1, own(1.1), [])  # no reception: no update, no check yet
    assert math.isfinite(cmd.vx_body_mps) and math.isfinite(cmd.vy_body_mps)
    cmd, diag = brain.step(1.2, own(1.2), [rx(1.2, 7)])
    assert diag.n_reset == 1 and brain.neighbour_ids == (2,)
    slot_x, slot_P = brain.state.x[0], brain.state.P[0]
    assert np.all(np.isfinite(slot_x)) and np.all(np.isfinite(slot_P))
    assert np.allclose(slot_P, slot_P.T) and np.all(np.diag(slot_P) < 1e4)
    assert math.isfinite(cmd.vx_body_mps) and math.isfinite(cmd.vy_body_mps)
    _, diag = brain.step(1.4, own(1.4), [rx(1.4, 8)])
    assert diag.n_reset == 0  # healthy again: filtering goes on from the reset state
