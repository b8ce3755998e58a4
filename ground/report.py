"""`swarmlink ground report FILE --out DIR`: the paper's real-flight evaluation of a recording.

From a `--record` MCAP (ground/record.py) it rebuilds, on one time grid (`rate_hz`) over the span
in which every vehicle reports a position and flies (every one at least `airborne_m` up, as the
sim's metrics start once all took off; 0: the whole span):

- truth: each vehicle's position (GLOBAL_POSITION_INT about `origin` or the first fix: the frame
  independent autopilots share; LOCAL_POSITION_NED for a vehicle without a fix) and yaw
  (ATTITUDE), linearly interpolated (yaw unwrapped);
- estimates: each companion's newest complete estimate (range and bearing, NAMED_VALUE_FLOAT,
  ground.companion_link) of each neighbour, held until a newer one, valid while younger than
  `max_age_s`, as the position in the companion's body frame that the metrics take;

and feeds them to `ground.metrics.run_metrics`, the simulator's own code: DIR/report.json has the
keys of the sim's metrics.json (`flight_time_s`, `collided`, `collisions`, `coverage`,
`range_rmse_m`, `bearing_rmse_rad`, `convergence_time_s`, `pairs`, ...) plus what the report was
made of (`nodes`, `rate_hz`, `arena_m`, `diameter_m`, `samples`), and DIR/tracks.png and
DIR/errors.png. Fed samples on the grid itself, its numbers equal `run_metrics` on those samples.

Near misses: `near_misses` lists pairs that came closer than `near_miss_m` (default 2 diameters)
without colliding, with their closest distance.
"""

from __future__ import annotations

import json
import math
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from companion.core.task import Arena
from companion.flightlog import FlightLogError, read_flightlog
from companion.jsonsafe import json_safe
from ground import companion_link as cl
from ground.errors import ReportError
from ground.geo import lat_lon_to_ne
from ground.metrics import run_metrics, square_arena
from ground.record import TOPIC_PREFIX

DEFAULT_RATE_HZ = 10.0
DEFAULT_MAX_AGE_S = 3.0  #: an estimate older than this no longer counts (companions send ~1 Hz)
DEFAULT_DIAMETER_M = 0.5  #: as `swarmlink sim`'s default MAV diameter
DEFAULT_AIRBORNE_M = 0.5  #: a vehicle this high flies (the span evaluated: all of them fly)


@dataclass
class _Track:
    t_s: list[float] = field(default_factory=list)
    north_m: list[float] = field(default_factory=list)
    east_m: list[float] = field(default_factory=list)
    height_m: list[float] = field(default_factory=list)


@dataclass
class FlightData:
    """What a recording holds, per system id."""

    local: dict[int, _Track] = field(default_factory=lambda: defaultdict(_Track))
    global_: dict[int, _Track] = field(default_factory=lambda: defaultdict(_Track))
    yaw: dict[int, tuple[list[float], list[float]]] = field(
        default_factory=lambda: defaultdict(lambda: ([], []))
    )
    #: (rx, tx) -> list of (t_s, range_m, bearing_rad)
    estimates: dict[tuple[int, int], list[tuple[float, float, float]]] = field(
        default_factory=lambda: defaultdict(list)
    )
    messages: int = 0


def load_flight(path: str | Path, origin: tuple[float, float] | None = None) -> FlightData:
    """Read a ground recording (GPS positions about `origin`, default the first fix);
    ReportError if it cannot be read."""
    data = FlightData()
    pending: dict[tuple[int, int], dict[str, Any]] = {}
    topics = {TOPIC_PREFIX + t for t in ("LOCAL_POSITION_NED", "GLOBAL_POSITION_INT")}
    topics |= {TOPIC_PREFIX + "ATTITUDE", TOPIC_PREFIX + "NAMED_VALUE_FLOAT"}
    try:
        for rec in read_flightlog(path, topics):
            d, kind = rec.data, rec.topic[len(TOPIC_PREFIX) :]
            data.messages += 1
            sysid, t = int(d["sysid"]), float(d["t_s"])
            if kind == "NAMED_VALUE_FLOAT":
                if d["compid"] == cl.COMPANION_COMPONENT:
                    _estimate(data, pending, sysid, t, d)
            elif d["compid"] == cl.COMPANION_COMPONENT:
                continue
            elif kind == "LOCAL_POSITION_NED":
                _append(data.local[sysid], t, d["x"], d["y"], -d["z"])
            elif kind == "GLOBAL_POSITION_INT":
                lat, lon = d["lat"] / 1e7, d["lon"] / 1e7
                if lat == 0.0 and lon == 0.0:
                    continue
                origin = origin or (lat, lon)
                n, e = lat_lon_to_ne(lat, lon, origin)
                _append(data.global_[sysid], t, n, e, d["relative_alt"] / 1000.0)
            elif kind == "ATTITUDE":
                data.yaw[sysid][0].append(t)
                data.yaw[sysid][1].append(d["yaw"])
    except FlightLogError as exc:
        raise ReportError(str(exc)) from exc
    return data


def _append(track: _Track, t_s: float, north_m: float, east_m: float, height_m: float) -> None:
    track.t_s.append(t_s)
    track.north_m.append(north_m)
    track.east_m.append(east_m)
    track.height_m.append(height_m)


def _estimate(
    data: FlightData, pending: dict[tuple[int, int], dict[str, Any]], rx: int, t: float, d: dict
) -> None:
    if d.get("value") is None:
        return
    value = cl.decode_estimate(d["name"], d["value"], d["time_boot_ms"])
    if value is None:
        return
    key = (rx, value.neighbour_id)
    slot = pending.get(key)
    if slot is None or slot["time_boot_ms"] != value.time_boot_ms:
        slot = pending[key] = {"time_boot_ms": value.time_boot_ms}
    slot[value.field] = value.value
    if "range_m" in slot and "bearing_rad" in slot and not slot.get("done"):
        slot["done"] = True
        data.estimates[key].append((t, slot["range_m"], slot["bearing_rad"]))


@dataclass(frozen=True)
class FlightArrays:
    """The metrics' arrays on one grid (see ground.metrics)."""

    nodes: list[int]
    t_s: NDArray[np.float64]
    pos_ne_m: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]
    est_rel_body_m: NDArray[np.float64]
    est_valid: NDArray[np.bool_]


def flight_arrays(
    data: FlightData,
    rate_hz: float = DEFAULT_RATE_HZ,
    max_age_s: float = DEFAULT_MAX_AGE_S,
    airborne_m: float = DEFAULT_AIRBORNE_M,
) -> FlightArrays:
    """Truth and estimates on one grid while every vehicle flies (`airborne_m`, 0: always);
    ReportError when fewer than two vehicles have both a position and a yaw over a common span."""
    tracks = _tracks(data)
    nodes = sorted(tracks)
    if len(nodes) < 2:
        raise ReportError(
            f"the record has positions and yaw of {len(nodes)} vehicle(s); two or more are needed "
            "(LOCAL_POSITION_NED or GLOBAL_POSITION_INT, and ATTITUDE)"
        )
    t0 = max(max(tracks[s].t_s[0], data.yaw[s][0][0]) for s in nodes)
    t1 = min(min(tracks[s].t_s[-1], data.yaw[s][0][-1]) for s in nodes)
    if not t1 > t0:
        raise ReportError("the vehicles' positions do not overlap in time")
    t = t0 + np.arange(int(math.floor((t1 - t0) * rate_hz + 1e-9)) + 1) / rate_hz
    if airborne_m > 0:
        heights = np.array([np.interp(t, tracks[s].t_s, tracks[s].height_m) for s in nodes])
        flying = np.flatnonzero(np.all(heights >= airborne_m, axis=0))
        if flying.size == 0:
            raise ReportError(
                f"the vehicles were never all airborne (at least {airborne_m:g} m up) at once; "
                "pass airborne_m=0 (--airborne-m 0) to evaluate the whole record"
            )
        t = t[flying[0] : flying[-1] + 1]
    n = len(nodes)
    pos = np.empty((t.size, n, 2))
    yaw = np.empty((t.size, n))
    for i, s in enumerate(nodes):
        tr = tracks[s]
        pos[:, i, 0] = np.interp(t, tr.t_s, tr.north_m)
        pos[:, i, 1] = np.interp(t, tr.t_s, tr.east_m)
        yt, yv = data.yaw[s]
        yaw[:, i] = np.angle(np.exp(1j * np.interp(t, yt, np.unwrap(yv))))
    est = np.zeros((t.size, n, n, 2))
    valid = np.zeros((t.size, n, n), dtype=bool)
    index = {s: i for i, s in enumerate(nodes)}
    for (rx, tx), rows in data.estimates.items():
        if rx not in index or tx not in index or rx == tx:
            continue
        et = np.array([r[0] for r in rows])
        k = np.searchsorted(et, t + 1e-9, side="right") - 1  # newest at or before each t
        ok = k >= 0
        kk = np.where(ok, k, 0)
        ok &= t - et[kk] <= max_age_s + 1e-9  # (float steps: 4.9 - 3.9 > 1.0)
        rng = np.array([r[1] for r in rows])[kk]
        brg = np.array([r[2] for r in rows])[kk]
        i, j = index[rx], index[tx]
        est[:, i, j, 0] = rng * np.cos(brg)
        est[:, i, j, 1] = rng * np.sin(brg)
        valid[:, i, j] = ok
    return FlightArrays(nodes, t, pos, yaw, est, valid)


def _tracks(data: FlightData) -> dict[int, _Track]:
    """Each vehicle's positions, in one frame where the vehicles allow it: GLOBAL_POSITION_INT
    when every vehicle reports it (the one frame independent autopilots share: each one's
    LOCAL_POSITION_NED has its own origin), else LOCAL_POSITION_NED when every vehicle reports
    it (a shared local frame: mocap, a simulated swarm), else each its own, GPS first (a swarm
    that mixes autopilots: local frames taken to sit at the first global fix)."""

    def usable(s: int, tr: _Track) -> bool:
        return len(tr.t_s) >= 2 and len(data.yaw[s][0]) >= 2

    local = {s: tr for s, tr in data.local.items() if usable(s, tr)}
    global_ = {s: tr for s, tr in data.global_.items() if usable(s, tr)}
    every = set(local) | set(global_)
    if set(global_) == every:
        return global_
    if set(local) == every:
        return local
    return {**local, **global_}


def default_arena(pos_ne_m: NDArray[np.float64]) -> Arena:
    """The smallest square (whole metres, south-west corner at the lowest north/east seen)."""
    lo = pos_ne_m.reshape(-1, 2).min(axis=0)
    hi = pos_ne_m.reshape(-1, 2).max(axis=0)
    side = max(1.0, float(math.ceil(max(hi - lo))))
    return square_arena(side, (float(lo[0]), float(lo[1])))


def near_misses(
    arrays: FlightArrays, diameter_m: float, near_miss_m: float
) -> list[dict[str, Any]]:
    """Pairs that came within `near_miss_m` but never within one diameter: closest approach."""
    out = []
    p = arrays.pos_ne_m
    for i in range(len(arrays.nodes)):
        for j in range(i + 1, len(arrays.nodes)):
            d = np.linalg.norm(p[:, i] - p[:, j], axis=-1)
            k = int(np.argmin(d))
            if diameter_m <= d[k] < near_miss_m:
                out.append(
                    {
                        "pair": [i, j],
                        "nodes": [arrays.nodes[i], arrays.nodes[j]],
                        "t_s": float(arrays.t_s[k] - arrays.t_s[0]),
                        "distance_m": float(d[k]),
                    }
                )
    return out


def evaluate(
    arrays: FlightArrays,
    diameter_m: float = DEFAULT_DIAMETER_M,
    arena: Arena | None = None,
    near_miss_m: float | None = None,
) -> dict[str, Any]:
    """The report's numbers: `run_metrics` on the arrays, plus what they were made of."""
    arena = arena or default_arena(arrays.pos_ne_m)
    m = run_metrics(
        arrays.t_s,
        arrays.pos_ne_m,
        arrays.yaw_rad,
        diameter_m,
        arena,
        arrays.est_rel_body_m,
        arrays.est_valid,
    )
    for q in m["pairs"]:
        q["rx_node"], q["tx_node"] = arrays.nodes[q["rx"]], arrays.nodes[q["tx"]]
    for c in m["collisions"]:
        c["nodes"] = [arrays.nodes[k] for k in c["pair"]]
    m["near_misses"] = near_misses(arrays, diameter_m, near_miss_m or 2 * diameter_m)
    m["nodes"] = arrays.nodes
    m["samples"] = int(arrays.t_s.size)
    m["rate_hz"] = float(1.0 / np.median(np.diff(arrays.t_s))) if arrays.t_s.size > 1 else None
    m["arena_m"] = arena.side_m
    m["arena_south_west_ne_m"] = list(arena.south_west_ne_m)
    m["diameter_m"] = diameter_m
    n_coll = len(m["collisions"])
    m["flight_time_per_collision_s"] = (
        float(arrays.t_s[-1] - arrays.t_s[0]) / n_coll if n_coll else None
    )
    return m


def plot(arrays: FlightArrays, metrics: dict[str, Any], out_dir: Path) -> list[Path]:
    """tracks.png (the flight from above) and errors.png (range and bearing error per pair)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ground.metrics import estimate_errors

    paths = []
    fig, ax = plt.subplots(figsize=(6, 6))
    for i, node in enumerate(arrays.nodes):
        ax.plot(arrays.pos_ne_m[:, i, 1], arrays.pos_ne_m[:, i, 0], label=f"system {node}")
    for c in metrics["collisions"]:
        ax.plot(c["east_m"], c["north_m"], "rx", markersize=10)
    ax.set(xlabel="east [m]", ylabel="north [m]", title="tracks (x: collision)", aspect="equal")
    ax.legend()
    fig.tight_layout()
    paths.append(out_dir / "tracks.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    r_err, b_err = estimate_errors(arrays.pos_ne_m, arrays.yaw_rad, arrays.est_rel_body_m)
    t = arrays.t_s - arrays.t_s[0]
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for q in metrics["pairs"]:
        i, j = q["rx"], q["tx"]
        m = arrays.est_valid[:, i, j]
        label = f"{arrays.nodes[i]} sees {arrays.nodes[j]}"
        axes[0].plot(t, np.where(m, r_err[:, i, j], np.nan), label=label)
        axes[1].plot(t, np.degrees(np.where(m, b_err[:, i, j], np.nan)), label=label)
    axes[0].set(ylabel="range error [m]")
    axes[1].set(ylabel="bearing error [deg]", xlabel="time [s]")
    axes[0].legend(fontsize="small")
    fig.tight_layout()
    paths.append(out_dir / "errors.png")
    fig.savefig(paths[-1], dpi=100)
    plt.close(fig)
    return paths


def write_report(
    record: str | Path,
    out_dir: str | Path,
    *,
    rate_hz: float = DEFAULT_RATE_HZ,
    max_age_s: float = DEFAULT_MAX_AGE_S,
    diameter_m: float = DEFAULT_DIAMETER_M,
    arena_m: float | None = None,
    with_plots: bool = True,
    airborne_m: float = DEFAULT_AIRBORNE_M,
    origin: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Evaluate `record` and write DIR/report.json (and the PNGs); returns the report."""
    if not Path(record).exists():
        raise ReportError(f"no recording at {record} (make one with `swarmlink ground --record`)")
    arrays = flight_arrays(load_flight(record, origin), rate_hz, max_age_s, airborne_m)
    arena = square_arena(arena_m) if arena_m is not None else None
    metrics = evaluate(arrays, diameter_m, arena)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    metrics["record"] = str(record)
    text = json.dumps(json_safe(metrics), indent=1, allow_nan=False)
    (out / "report.json").write_text(text + "\n")
    if with_plots:
        metrics["plots"] = [str(p) for p in plot(arrays, metrics, out)]
    return metrics
