"""A pymavlink process that streams what ArduPilot SITL does for truth (test helper).

`python -m tests.sitl_harness.fullstack.simstate_sitl PORT HOME_N,HOME_E [--simstate]` listens
on TCP PORT as system 7, component 1 and, at 25 Hz, sends HEARTBEAT (1 Hz), ATTITUDE,
LOCAL_POSITION_NED (the EKF: the true position plus a known error) and, with --simstate,
SIMSTATE (the true position as lat/lng degE7 around the default origin, and the true yaw).
The true pose is fixed: `TRUE_NE_M` from home, `TRUE_YAW_RAD`.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import time
from collections.abc import Iterator

os.environ.setdefault("MAVLINK20", "1")
from pymavlink import mavutil  # noqa: E402 - MAVLINK20 first

from sitl_harness.fullstack.launchers import ne_to_lat_lon  # noqa: E402


@contextlib.contextmanager
def truth_router(zenoh_port: int, swarm: str, node: str) -> Iterator[tuple[str, list]]:
    """A zenoh router on loopback collecting `node`'s TruthPoses: (its endpoint, the poses)."""
    import zenoh

    from sitl_harness.truth import TruthPose, truth_key

    endpoint = f"tcp/127.0.0.1:{zenoh_port}"
    conf = zenoh.Config()
    conf.insert_json5("mode", '"router"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("listen/endpoints", f'["{endpoint}"]')
    router = zenoh.open(conf)
    poses: list[TruthPose] = []
    sub = router.declare_subscriber(
        truth_key(swarm, node), lambda s: poses.append(TruthPose.decode(s.payload.to_bytes()))
    )
    try:
        yield endpoint, poses
    finally:
        sub.undeclare()
        router.close()


TRUE_NE_M = (1.5, 2.5)  #: from home
TRUE_YAW_RAD = 0.6
EKF_ERROR_NE_M = (0.4, -0.3)  #: LOCAL_POSITION_NED's error, large enough to tell apart
EKF_YAW_RAD = 0.5
HEIGHT_M, VN_MPS, VE_MPS = 1.2, 0.1, 0.2
ORIGIN = (47.0, 8.0)  #: not the default: the bridge must be told it


def main() -> None:
    parser = argparse.ArgumentParser()
    parser.add_argument("port", type=int)
    parser.add_argument("home")
    parser.add_argument("--simstate", action="store_true")
    args = parser.parse_args()
    home_n, home_e = (float(v) for v in args.home.split(","))
    lat, lon = ne_to_lat_lon(home_n + TRUE_NE_M[0], home_e + TRUE_NE_M[1], ORIGIN)
    link = mavutil.mavlink_connection(
        f"tcpin:127.0.0.1:{args.port}", source_system=7, source_component=1
    )
    print("listening", flush=True)
    t0 = time.monotonic()
    last_hb = -1.0
    while True:
        while link.recv_msg() is not None:  # accept the client, drain its requests
            pass
        now = time.monotonic()
        boot_ms = int((now - t0) * 1000)
        if now - last_hb >= 1.0:
            link.mav.heartbeat_send(2, 3, 128 if args.simstate else 0, 4, 4)  # quad, ArduPilot
            last_hb = now
        link.mav.attitude_send(boot_ms, 0.0, 0.0, EKF_YAW_RAD, 0.0, 0.0, 0.0)
        n, e = TRUE_NE_M[0] + EKF_ERROR_NE_M[0], TRUE_NE_M[1] + EKF_ERROR_NE_M[1]
        link.mav.local_position_ned_send(boot_ms, n, e, -HEIGHT_M, VN_MPS, VE_MPS, 0.0)
        if args.simstate:
            link.mav.simstate_send(
                0.0, 0.0, TRUE_YAW_RAD, 0.0, 0.0, -9.81, 0.0, 0.0, 0.0,
                round(lat * 1e7), round(lon * 1e7),
            )  # fmt: skip
        time.sleep(0.04)


if __name__ == "__main__":
    main()
