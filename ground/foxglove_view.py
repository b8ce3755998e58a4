"""`swarmlink ground --foxglove [HOST:PORT]`: a live Foxglove view of the swarm (foxglove-sdk).

A WebSocket server (Foxglove's SDK; it speaks the `foxglove.sdk.v1` subprotocol) with:

- `/scene` (foxglove.SceneUpdate): each drone as a sphere of its diameter with its id, its
  velocity as an arrow, each companion's estimated neighbour positions as translucent spheres
  sized by the estimate's uncertainty (range and bearing SD), the arena if known. Frame `world`:
  x east, y north, z up (the local north-east frame turned to Foxglove's right-handed one);
- `/drone/<sys>/state` (JSON): mode, armed, battery, companion state, position, yaw;
- `/drone/<sys>/estimate/<neighbour>` (JSON): estimated and (where known) true range and
  bearing, and their SDs, for the Plot panel.

Open it in Foxglove (app or https://app.foxglove.dev) with "Open connection", Foxglove
WebSocket, `ws://HOST:PORT` (the ground tool prints the URL). The server has its own
`foxglove.Context`, so several can run in one process (tests).
"""

from __future__ import annotations

import math
from typing import Any

from ground.view import SwarmView

DEFAULT_HOST, DEFAULT_PORT = "127.0.0.1", 8765


def parse_host_port(text: str | None) -> tuple[str, int]:
    """`HOST:PORT`, `:PORT`, `HOST` or None (the defaults) -> (host, port); ValueError if bad."""
    if not text:
        return DEFAULT_HOST, DEFAULT_PORT
    host, sep, port = text.rpartition(":")
    if not sep:
        return text, DEFAULT_PORT
    try:
        number = int(port)
    except ValueError:
        raise ValueError(f"--foxglove {text!r}: the port must be a number") from None
    if not 0 <= number < 65536:
        raise ValueError(f"--foxglove {text!r}: port {number} is not in 0..65535")
    return host or DEFAULT_HOST, number


class FoxgloveView:
    """The server and its channels; `publish(view, now_s)` sends the current picture."""

    def __init__(
        self,
        host: str = DEFAULT_HOST,
        port: int = DEFAULT_PORT,
        *,
        diameter_m: float = 0.5,
        arena_m: float | None = None,
    ) -> None:
        import foxglove
        from foxglove.channels import SceneUpdateChannel

        self._fg = foxglove
        self.context = foxglove.Context()
        self.server = foxglove.start_server(
            name="swarmlink ground", host=host, port=port, context=self.context
        )
        self.port = self.server.port
        self.host = host
        self.diameter_m = diameter_m
        self.arena_m = arena_m
        self.scene = SceneUpdateChannel("/scene", context=self.context)
        self._json: dict[str, Any] = {}
        self.published = 0

    @property
    def url(self) -> str:
        return f"ws://{self.host}:{self.port}"

    def app_url(self) -> str:
        return str(self.server.app_url())

    def _channel(self, topic: str) -> Any:
        ch = self._json.get(topic)
        if ch is None:
            ch = self._json[topic] = self._fg.Channel(topic, context=self.context)
        return ch

    def publish(self, view: SwarmView, now_s: float) -> None:
        """Log the scene and the JSON topics for everything the view knows now."""
        from foxglove.messages import SceneUpdate

        entities = []
        truths = view.true_relatives()
        for sysid, v in sorted(view.vehicles.items()):
            state = {
                "t_s": now_s,
                "mode": v.mode,
                "armed": v.armed,
                "battery_pct": v.battery_pct,
                "companion": None if v.companion is None else v.companion.state,
                "north_m": _num(v.north_m),
                "east_m": _num(v.east_m),
                "alt_m": _num(-v.down_m),
                "yaw_deg": _num(math.degrees(v.yaw_rad)),
                "lost": v.lost,
            }
            self._channel(f"/drone/{sysid}/state").log(state)
            if v.has_position:
                entities.append(self._drone_entity(v))
            if v.companion is None:
                continue
            for nid, e in sorted(v.companion.estimates.items()):
                if not e.complete:
                    continue
                truth = truths.get((sysid, nid))
                self._channel(f"/drone/{sysid}/estimate/{nid}").log(
                    {
                        "t_s": now_s,
                        "age_s": now_s - e.t_s,
                        "range_m": e.range_m,
                        "bearing_deg": math.degrees(e.bearing_rad),
                        "range_sd_m": _num(e.range_sd_m),
                        "bearing_sd_deg": _num(math.degrees(e.bearing_sd_rad)),
                        "true_range_m": None if truth is None else truth[0],
                        "true_bearing_deg": None if truth is None else math.degrees(truth[1]),
                    }
                )
                if v.has_position and math.isfinite(v.yaw_rad):
                    entities.append(self._estimate_entity(v, nid, e))
        if self.arena_m:
            entities.append(self._arena_entity())
        self.scene.log(SceneUpdate(entities=entities))
        self.published += 1

    # -- scene entities (x east, y north, z up) -----------------------------------------------

    def _drone_entity(self, v: Any) -> Any:
        from foxglove.messages import (
            ArrowPrimitive,
            Color,
            Pose,
            Quaternion,
            SceneEntity,
            SpherePrimitive,
            TextPrimitive,
            Vector3,
        )

        d = self.diameter_m
        alt = -v.down_m if math.isfinite(v.down_m) else 0.0
        centre = Vector3(x=v.east_m, y=v.north_m, z=alt)
        colour = Color(r=0.9, g=0.2, b=0.2, a=1.0) if v.lost else Color(r=0.1, g=0.5, b=0.9, a=1)
        arrows = []
        if math.isfinite(v.vn_mps) and math.hypot(v.vn_mps, v.ve_mps) > 0.05:
            heading = math.atan2(v.vn_mps, v.ve_mps)  # angle from +x (east) towards +y (north)
            arrows.append(
                ArrowPrimitive(
                    pose=Pose(position=centre, orientation=_yaw_quat(heading)),
                    shaft_length=math.hypot(v.vn_mps, v.ve_mps),
                    shaft_diameter=0.03,
                    head_length=0.1,
                    head_diameter=0.08,
                    color=Color(r=0.1, g=0.7, b=0.2, a=1.0),
                )
            )
        return SceneEntity(
            frame_id="world",
            id=f"drone/{v.system_id}",
            spheres=[
                SpherePrimitive(
                    pose=Pose(position=centre, orientation=Quaternion(x=0, y=0, z=0, w=1)),
                    size=Vector3(x=d, y=d, z=d / 3),
                    color=colour,
                )
            ],
            arrows=arrows,
            texts=[
                TextPrimitive(
                    pose=Pose(position=Vector3(x=v.east_m, y=v.north_m, z=alt + d)),
                    billboard=True,
                    font_size=14,
                    scale_invariant=True,
                    color=Color(r=1, g=1, b=1, a=1),
                    text=f"{v.system_id} {v.mode}",
                )
            ],
        )

    def _estimate_entity(self, v: Any, nid: int, e: Any) -> Any:
        from foxglove.messages import Color, Pose, Quaternion, SceneEntity, SpherePrimitive, Vector3

        # neighbour in the companion's body frame -> north-east -> (east, north)
        b = v.yaw_rad + e.bearing_rad
        north = v.north_m + e.range_m * math.cos(b)
        east = v.east_m + e.range_m * math.sin(b)
        sd_r = e.range_sd_m if math.isfinite(e.range_sd_m) else 0.3
        sd_t = e.range_m * e.bearing_sd_rad if math.isfinite(e.bearing_sd_rad) else 0.3
        size = 2 * max(sd_r, sd_t, 0.05)
        alt = -v.down_m if math.isfinite(v.down_m) else 0.0
        return SceneEntity(
            frame_id="world",
            id=f"estimate/{v.system_id}/{nid}",
            spheres=[
                SpherePrimitive(
                    pose=Pose(
                        position=Vector3(x=east, y=north, z=alt),
                        orientation=Quaternion(x=0, y=0, z=0, w=1),
                    ),
                    size=Vector3(x=size, y=size, z=0.05),
                    color=Color(r=1.0, g=0.7, b=0.0, a=0.35),
                )
            ],
        )

    def _arena_entity(self) -> Any:
        from foxglove.messages import (
            Color,
            LinePrimitive,
            LinePrimitiveLineType,
            Point3,
            SceneEntity,
        )

        s = float(self.arena_m or 0.0)
        corners = [(0, 0), (s, 0), (s, s), (0, s), (0, 0)]
        return SceneEntity(
            frame_id="world",
            id="arena",
            lines=[
                LinePrimitive(
                    type=LinePrimitiveLineType.LineStrip,
                    thickness=0.03,
                    points=[Point3(x=x, y=y, z=0.0) for x, y in corners],
                    color=Color(r=0.7, g=0.7, b=0.7, a=1.0),
                )
            ],
        )

    def close(self) -> None:
        self.server.stop()


def _yaw_quat(angle_rad: float) -> Any:
    from foxglove.messages import Quaternion

    return Quaternion(x=0.0, y=0.0, z=math.sin(angle_rad / 2), w=math.cos(angle_rad / 2))


def _num(value: float) -> float | None:
    return value if math.isfinite(value) else None
