"""Test helper, run as a process: MAVLink systems playing vehicle (component 1) and companion
(component 191) as swarmlink's daemon does (ground/companion_link.py), over real UDP.

    python -m tests.support.fake_swarm --port P [--systems 1,2,3] [--rate-hz 10]
        [--estimate-hz 1] [--silent-after-s SYS:T] [--duration-s T]

Each system flies a circle of radius 1 m about its own centre in one shared local frame
(LOCAL_POSITION_NED, ATTITUDE yaw = direction of travel), reports a battery, heartbeats as an
ArduPilot copter in GUIDED, armed; its companion heartbeats (ACTIVE; STANDBY when paused) and
sends, `--estimate-hz` times a second per neighbour (on a fixed schedule), the true range and
bearing at the middle of the interval until its next estimate plus a bias (0.2 m, 5 deg) as
NAMED_VALUE_FLOAT R/B/RSD/BSD, stamped (`time_boot_ms`) with CLOCK_MONOTONIC
in ms, so a process on the same host can tell an estimate's age. It answers COMMAND_LONG to 191
(pause/resume ACCEPTED, others UNSUPPORTED) and PARAM_SET/PARAM_REQUEST_LIST for SWL_SPEED
(0..2 m/s; outside: refused, the current value echoed) and SWL_AVOID; an unknown name gets a
STATUSTEXT. `--silent-after-s 3:4` makes system 3 fall silent after 4 s (a vehicle that
disappears). Prints `ready` when it sends.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink import mavutil  # noqa: E402

RANGE_BIAS_M = 0.2
BEARING_BIAS_DEG = 5.0


def truth(sysid: int, t: float) -> tuple[float, float, float, float, float]:
    """north, east, yaw, vn, ve of system `sysid` at time t (a 1 m circle, 0.5 rad/s)."""
    cn, ce = 2.0 * sysid, 1.0 + (sysid % 2)
    w = 0.5
    a = w * t + sysid
    north, east = cn + math.cos(a), ce + math.sin(a)
    vn, ve = -w * math.sin(a), w * math.cos(a)
    return north, east, math.atan2(ve, vn), vn, ve


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--port", type=int, required=True)
    ap.add_argument("--systems", default="1,2,3")
    ap.add_argument("--rate-hz", type=float, default=10.0)
    ap.add_argument("--estimate-hz", type=float, default=1.0, help="estimates per neighbour")
    ap.add_argument("--silent-after-s", action="append", default=[])
    ap.add_argument("--duration-s", type=float, default=600.0)
    args = ap.parse_args()
    systems = [int(s) for s in args.systems.split(",")]
    silent = {int(k): float(v) for k, v in (s.split(":") for s in args.silent_after_s)}
    conn = mavutil.mavlink_connection(f"udpout:127.0.0.1:{args.port}", source_system=systems[0])
    mav = conn.mav
    params = {s: {"SWL_SPEED": 0.5, "SWL_AVOID": 1.0} for s in systems}
    paused = dict.fromkeys(systems, False)
    t0 = time.monotonic()
    next_est = dict.fromkeys(systems, 0.0)

    def as_(sysid: int, compid: int) -> None:
        mav.srcSystem, mav.srcComponent = sysid, compid

    def param_value(sysid: int, name: str) -> None:
        names = list(params[sysid])
        as_(sysid, 191)
        mav.param_value_send(name.encode(), params[sysid][name], 9, len(names), names.index(name))

    print("ready", flush=True)
    period = 1.0 / args.rate_hz
    next_t = t0
    while True:
        now = time.monotonic()
        t = now - t0
        if t > args.duration_s:
            return 0
        live = [s for s in systems if t < silent.get(s, math.inf)]
        for s in live:
            north, east, yaw, vn, ve = truth(s, t)
            as_(s, 1)
            mav.heartbeat_send(2, 3, 128 | 1 | 8, 4, 4)  # quadrotor, ArduPilot, armed, GUIDED
            mav.sys_status_send(0, 0, 0, 500, 11800, -1, 87, 0, 0, 0, 0, 0, 0)
            mav.local_position_ned_send(int(t * 1000), north, east, -1.0, vn, ve, 0.0)
            mav.attitude_send(int(t * 1000), 0.0, 0.0, yaw, 0.0, 0.0, 0.0)
            as_(s, 191)
            mav.heartbeat_send(18, 8, 0, 0, 3 if paused[s] else 4)
            if t >= next_est[s] - 0.5 * period:  # on schedule, whatever the wake-up jitter
                next_est[s] += 1.0 / args.estimate_hz
                stamp = int(time.monotonic() * 1000) % 2**32
                # the truth at the middle of the time this estimate stands for (until the next):
                # what a receiver that holds it sees is then the bias, not the bias plus a lag
                mid_t = t + 0.5 / args.estimate_hz
                sn, se, syaw, _, _ = truth(s, mid_t)
                for n in live:
                    if n == s:
                        continue
                    nn, ne, _, _, _ = truth(n, mid_t)
                    dn, de = nn - sn, ne - se
                    x = math.cos(syaw) * dn + math.sin(syaw) * de
                    y = -math.sin(syaw) * dn + math.cos(syaw) * de
                    r = math.hypot(x, y) + RANGE_BIAS_M
                    b = math.degrees(math.atan2(y, x)) + BEARING_BIAS_DEG
                    for name, value in ((f"R{n}", r), (f"B{n}", b), (f"RSD{n}", 0.3),
                                        (f"BSD{n}", 8.0)):  # fmt: skip
                        mav.named_value_float_send(stamp, name.encode(), value)
        while True:  # answer the ground
            msg = conn.recv_match(blocking=False)
            if msg is None:
                break
            kind = msg.get_type()
            target = getattr(msg, "target_system", None)
            if target not in live or getattr(msg, "target_component", 191) != 191:
                continue
            if kind == "COMMAND_LONG":
                ok = msg.command in (31010, 31011)
                if msg.command == 31010:
                    paused[target] = True
                elif msg.command == 31011:
                    paused[target] = False
                as_(target, 191)
                mav.command_ack_send(msg.command, 0 if ok else 3)
            elif kind == "PARAM_SET":
                name = msg.param_id.rstrip("\x00")
                if name not in params[target]:
                    as_(target, 191)
                    mav.statustext_send(4, f"SWL: no parameter {name}".encode())
                    continue
                if name == "SWL_SPEED" and 0.0 <= msg.param_value <= 2.0:
                    params[target][name] = msg.param_value
                elif name == "SWL_AVOID" and msg.param_value in (0.0, 1.0):
                    params[target][name] = msg.param_value
                else:
                    as_(target, 191)
                    mav.statustext_send(4, f"SWL: {name} {msg.param_value:g} refused".encode())
                param_value(target, name)
            elif kind == "PARAM_REQUEST_LIST":
                for name in params[target]:
                    param_value(target, name)
        next_t += period
        time.sleep(max(0.0, next_t - time.monotonic()))


if __name__ == "__main__":
    sys.exit(main())
