"""How often each room-task rule fires in the three-drone run; prints one JSON object.

Three drones start at corners of a 4 m arena (MAV radius 0.1 m) and fly through the centre
(sec. 5.1 / 6.1). Two kinds of run, each for both policies ("paper", "combined"):

- "perfect": every drone knows the others' true relative position and velocity (the test
  `test_three_drones_converging_on_the_centre_never_collide`), the cones + task alone;
- "brain_uwb" / "brain_rssi": each drone runs the full `BatchBrain` (EKF per neighbour) on
  messages at 5 Hz with 10 % loss and UWB ranges (0.1 m noise) or RSSI (log-distance, 5 dB).

Counts are control steps (10 Hz) per drone summed over drones and seeds, with their shares, the
number of M2 episodes (entries into M2), collisions (centres closer than one diameter), the
smallest centre distance and how far any drone got outside the arena.

Usage: `.venv/bin/python scripts/rule_counts.py [--duration 120] [--seeds 3] [--out FILE]
[--plot FILE.png]` (the plot shows the first seed of each run kind).
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path

import numpy as np

from companion.core.brain import BatchBrain, BatchOutput, BrainParams, OwnArrays, ReceptionArrays
from companion.core.cones import ConeParams, build_cones
from companion.core.frames import body_to_ne, ne_to_body
from companion.core.task import Arena, TaskOutput, TaskParams, decide
from companion.core.types import Rule
from sitl_harness.dynamics import step

DT_S = 0.05  #: world step; control every 2 steps (10 Hz), each drone transmits at 5 Hz
SIDE_M, RADIUS_M, N = 4.0, 0.1, 3


def _start() -> tuple[np.ndarray, np.ndarray]:
    start = np.array([[0.3, 0.3], [0.3, SIDE_M - 0.3], [SIDE_M - 0.3, SIDE_M - 0.3]])
    return start, np.zeros_like(start)


def run(kind: str, policy: str, duration_s: float, seed: int) -> dict:
    """One run; returns rule counts per control step, M2 episodes and the closest approach."""
    rng = np.random.default_rng(seed)
    task = TaskParams(arena=Arena.square(SIDE_M), policy=policy)
    cp = ConeParams(radius_m=RADIUS_M)
    params = BrainParams(task=task, cones=cp)
    brain = BatchBrain(params, (N,), N)
    pos, vel = _start()
    yaw = np.zeros(N) if kind == "perfect" else rng.uniform(-math.pi, math.pi, N)
    direction = task.arena.centre_ne_m - pos
    others = ~np.eye(N, dtype=bool)
    seq = np.zeros(N, dtype=np.int64)
    counts = np.zeros(len(Rule), dtype=np.int64)
    prev_rule = np.zeros(N, dtype=np.int8)
    episodes, collisions, min_dist, in_contact, outside = 0, 0, math.inf, False, 0.0
    cmd_ne = np.zeros((N, 2))
    track, marks = [], []  # positions per world step; (position, rule) per control step
    for k in range(int(round(duration_s / DT_S))):
        if k % 2 == 0:
            if kind == "perfect":
                out = _perfect_decision(task, cp, params, pos, vel, yaw, direction)
                direction, cmd_b, rule = out.direction_ne, out.command_body_mps, out.rule
            else:
                res = _brain_step(brain, kind, rng, k, pos, vel, yaw, seq)
                cmd_b, rule = res.command_body_mps, res.rule
            cmd_ne = body_to_ne(cmd_b, yaw)
            np.add.at(counts, rule, 1)
            episodes += int(((rule == Rule.M2) & (prev_rule != Rule.M2)).sum())
            prev_rule = rule
            marks.append((pos.copy(), rule.copy()))
        pos, vel = step(pos, vel, cmd_ne, DT_S)
        track.append(pos)
        outside = max(outside, float(-task.arena.edge_distances_m(pos).min()))
        dmin = float(np.linalg.norm(pos[None] - pos[:, None], axis=-1)[others].min())
        min_dist = min(min_dist, dmin)
        touching = dmin < 2 * RADIUS_M
        collisions += int(touching and not in_contact)
        in_contact = touching
    return {
        "counts": counts,
        "m2_episodes": episodes,
        "collisions": collisions,
        "min": min_dist,
        "outside": outside,
        "track": np.array(track),
        "marks": marks,
    }


def _perfect_decision(
    task: TaskParams,
    cp: ConeParams,
    params: BrainParams,
    pos: np.ndarray,
    vel: np.ndarray,
    yaw: np.ndarray,
    direction: np.ndarray,
) -> TaskOutput:
    """Every drone's decision from the others' true relative positions and velocities."""
    others = ~np.eye(N, dtype=bool)
    rel = ne_to_body(pos[None] - pos[:, None], yaw[:, None])
    rel_vel = ne_to_body(np.broadcast_to(vel[None], (N, N, 2)), yaw[:, None])
    cones = build_cones(
        rel,
        rel_vel,
        np.hypot(rel[..., 0], rel[..., 1]),
        others,
        RADIUS_M,
        params.epsilon_alpha_m,
    )
    return decide(task, cp, cones, ne_to_body(vel, yaw), pos, yaw, direction)


def _brain_step(
    brain: BatchBrain,
    kind: str,
    rng: np.random.Generator,
    k: int,
    pos: np.ndarray,
    vel: np.ndarray,
    yaw: np.ndarray,
    seq: np.ndarray,
) -> BatchOutput:
    """One `BatchBrain` step at world step `k` on lossy messages and noisy ranges or RSSI
    (`seq`, the message counters, advance in place)."""
    t = k * DT_S
    others = ~np.eye(N, dtype=bool)
    vb = ne_to_body(vel, yaw) + 0.05 * rng.normal(size=(N, 2))
    sending = np.arange(N) % 2 == (k // 2) % 2
    seq += sending
    delivered = others & sending[None, :] & (rng.random((N, N)) > 0.1)
    dist = np.linalg.norm(pos[None] - pos[:, None], axis=-1)
    nan = np.full((N, N), np.nan)
    if kind == "brain_uwb":
        rssi, rng_m = nan, dist + 0.1 * rng.normal(size=(N, N))
    else:
        d = np.maximum(dist, 0.05)
        rssi, rng_m = -63.0 - 20 * np.log10(d) + 5 * rng.normal(size=(N, N)), nan

    def link(a: np.ndarray) -> np.ndarray:
        return np.broadcast_to(np.asarray(a)[None, :], (N, N))

    rx = ReceptionArrays(
        delivered,
        link(seq),
        link(vb[:, 0]),
        link(vb[:, 1]),
        link(yaw),
        link(np.ones(N)),
        np.full((N, N), t),
        rssi,
        rng_m,
    )
    own = OwnArrays(vb[:, 0], vb[:, 1], yaw, np.ones(N), pos[:, 0], pos[:, 1])
    return brain.step(t, own, rx)


def plot(runs: dict[str, dict], path: Path) -> None:
    """Trajectories of one run per kind and policy, with where M1 and M2 fired."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    kinds = sorted(
        {k.split("/")[0] for k in runs}, key=["perfect", "brain_uwb", "brain_rssi"].index
    )
    fig, axes = plt.subplots(len(kinds), 2, figsize=(9, 4.3 * len(kinds)), squeeze=False)
    for r, kind in enumerate(kinds):
        for c, policy in enumerate(("paper", "combined")):
            ax, res = axes[r, c], runs[f"{kind}/{policy}"]
            for i in range(N):
                ax.plot(res["track"][:, i, 1], res["track"][:, i, 0], lw=0.6, label=f"drone {i}")
            pos = np.array([m[0] for m in res["marks"]])
            rule = np.array([m[1] for m in res["marks"]])
            for code, style in ((Rule.M1, "k+"), (Rule.M2, "r."), (Rule.FALLBACK, "bx")):
                sel = rule == code
                ax.plot(pos[sel][:, 1], pos[sel][:, 0], style, ms=3, label=code.name)
            ax.add_patch(plt.Rectangle((0, 0), SIDE_M, SIDE_M, fill=False, lw=1.5))
            ax.set_aspect("equal")
            ax.set_title(f"{kind} / {policy}: {res['collisions']} collisions")
            ax.set_xlabel("east (m)")
            ax.set_ylabel("north (m)")
    axes[0, 0].legend(loc="upper right", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=120.0, help="seconds of flight per run")
    ap.add_argument("--seeds", type=int, default=3, help="runs per kind and policy")
    ap.add_argument("--out", type=Path, help="also write the JSON here")
    ap.add_argument("--plot", type=Path, help="write trajectories with rule marks to this PNG")
    args = ap.parse_args(argv)
    if not (args.duration > 0 and args.seeds >= 1):
        ap.error("--duration must be > 0 and --seeds >= 1")
    result: dict = {
        "scenario": f"{N} drones, {SIDE_M:g} m arena, radius {RADIUS_M} m, "
        f"{args.duration:g} s x {args.seeds} seeds, counts in 10 Hz control steps x drones",
    }
    jobs = [(k, p) for k in ("perfect", "brain_uwb", "brain_rssi") for p in ("paper", "combined")]
    t0 = time.monotonic()
    first_runs: dict[str, dict] = {}
    for i, (kind, policy) in enumerate(jobs):
        seeds = [0] if kind == "perfect" else range(args.seeds)  # perfect runs are deterministic
        runs = [run(kind, policy, args.duration, s) for s in seeds]
        first_runs[f"{kind}/{policy}"] = runs[0]
        counts = sum(r["counts"] for r in runs)
        total = int(counts.sum())
        result[f"{kind}/{policy}"] = {
            "steps": total,
            **{rule.name: int(counts[rule]) for rule in Rule},
            **{f"{rule.name}_share": round(float(counts[rule]) / total, 4) for rule in Rule},
            "m2_episodes": sum(r["m2_episodes"] for r in runs),
            "collisions": sum(r["collisions"] for r in runs),
            "min_distance_m": round(min(r["min"] for r in runs), 3),
            "max_outside_arena_m": round(max(0.0, max(r["outside"] for r in runs)), 3),
        }
        print(
            f"[{i + 1}/{len(jobs)}] {kind}/{policy} done ({time.monotonic() - t0:.0f} s)",
            file=sys.stderr,
        )
    if args.plot:
        plot(first_runs, args.plot)
        print(f"plot: {args.plot}", file=sys.stderr)
    text = json.dumps(result)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
