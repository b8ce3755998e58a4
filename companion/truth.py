"""Ground-truth poses on zenoh: the one wire format of a drone's true pose.

What a simulated vehicle (sitl_harness) publishes, what the air node and the truth log listen to,
and what `swarmlink radio record --truth` matches messages against (a motion-capture bridge in a
lab publishes the same). It lives in companion, beside the swarm message, because both the
bring-up tools (companion.bringup) and the simulator (sitl_harness, which imports it) use it and
companion must not import sitl_harness.

Key: `swarmlink/<swarm>/truth/<node>`; payload: one JSON object (`TruthPose`). The node name is the
drone's decimal swarm id, the same `<node>` as in its radio spec `zenoh:<swarm>/<node>`.
"""

from __future__ import annotations

import json
import math
from dataclasses import asdict, dataclass


@dataclass(frozen=True, slots=True)
class TruthPose:
    """A vehicle's true state in the shared local frame (north, east, height up, NED yaw)."""

    node: str
    t_s: float
    north_m: float
    east_m: float
    height_m: float
    yaw_rad: float
    vn_mps: float = 0.0
    ve_mps: float = 0.0
    armed: bool = False

    def encode(self) -> bytes:
        return json.dumps(asdict(self), separators=(",", ":")).encode()

    @classmethod
    def decode(cls, payload: bytes) -> TruthPose:
        """Parse a payload; raises ValueError on anything that is not a finite pose."""
        try:
            obj = json.loads(payload)
            pose = cls(**obj)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"not a truth pose: {exc}") from exc
        numbers = (pose.t_s, pose.north_m, pose.east_m, pose.height_m, pose.yaw_rad)
        if not all(isinstance(v, int | float) and math.isfinite(v) for v in numbers):
            raise ValueError(f"truth pose with non-finite field: {pose}")
        return pose


def truth_key(swarm: str, node: str = "*") -> str:
    """The zenoh key of a node's truth pose (`*` for all nodes of the swarm)."""
    return f"swarmlink/{swarm}/truth/{node}"
