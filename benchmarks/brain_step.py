"""Cost of one Brain step per drone: the batched kernel against single Brains, one JSON object.

The baseline, measured in the same run, is N single `Brain`s (the daemon's form) stepped one
after another on the same inputs; the batched `BatchBrain` steps R runs x N drones at once.
Inputs are a seeded, realistic mix: every neighbour heard each step with RSSI, estimates near
each other so that the escape search runs for many drones. Output keys: `single_us_per_drone`,
`batched_us_per_drone` (per batch size), `speedup` (single / batched, per batch size), `policy`,
and `hypotheses`: the same with K position hypotheses per neighbour, as ratios to one filter.
`daemon_form`: one `Brain` (the daemon's form) hearing `--neighbours` neighbours with RSSI,
K = 1 and K = `--hypotheses`, in CPU us per step, with every neighbour's message in each step
(`k*_us`, a 5 Hz control tick) and with one message per step (`k*_per_reception_us`, as the
daemon steps on each reception: the neighbours take turns), on the core's default path
(compiled kernels when numba is there: `backend`) and on the numpy reference in the same run
(`numpy_us`, `compiled_vs_numpy`). `calibration_loop_ms` is the CPU time of a fixed pure-Python
loop (10^6 additions; ~40-50 ms on an idle core of this class): divide by it to compare runs
on machines that are busy to different degrees; `load_average_1min` says how busy this one was.
`likely_default_daemon_form`: the daemon form with the likely new default method (K =
`--hypotheses`, the combined policy, the turning prediction with the own yaw rate).

Usage: `.venv/bin/python benchmarks/brain_step.py [--policy paper|combined] [--hypotheses K]`
"""

from __future__ import annotations

import argparse
import json
import os
import time
from dataclasses import replace

import numpy as np

from companion.core import compiled
from companion.core.brain import BatchBrain, Brain, BrainParams, OwnArrays, ReceptionArrays
from companion.core.task import Arena, TaskParams
from companion.core.types import NeighbourMessage, OwnState, Reception

N = 3  #: drones per run
STEPS = 20  #: steps per timing


def _inputs(r: int, k: int, rng: np.random.Generator) -> tuple[OwnArrays, ReceptionArrays]:
    """Own state and receptions for R runs x N drones at step k (every link heard)."""
    pos = rng.uniform(1.0, 3.0, (r, N, 2))
    own = OwnArrays(
        *(rng.normal(0.0, 0.3, (r, N)) for _ in range(2)),
        rng.uniform(-3, 3, (r, N)),
        np.ones((r, N)),
        pos[..., 0],
        pos[..., 1],
    )
    d = np.maximum(np.linalg.norm(pos[:, None] - pos[:, :, None], axis=-1), 0.1)
    rx = ReceptionArrays(
        ~np.eye(N, dtype=bool)[None].repeat(r, 0),
        np.full((r, N, N), k + 1),
        *(rng.normal(0.0, 0.3, (r, N, N)) for _ in range(2)),
        rng.uniform(-3, 3, (r, N, N)),
        np.ones((r, N, N)),
        np.full((r, N, N), 0.1 * k),
        -63.0 - 20 * np.log10(d) + rng.normal(0, 5, (r, N, N)),
        np.full((r, N, N), np.nan),
    )
    return own, rx


def _time_batched(params: BrainParams, r: int) -> float:
    rng = np.random.default_rng(1)
    inputs = [_inputs(r, k, rng) for k in range(STEPS)]
    best = float("inf")
    for _ in range(3):
        brain = BatchBrain(params, (r, N), N)
        t0 = time.perf_counter()
        for k, (own, rx) in enumerate(inputs):
            brain.step(0.1 * k, own, rx)
        best = min(best, time.perf_counter() - t0)
    return best / (STEPS * r * N)


def _time_single(params: BrainParams) -> float:
    rng = np.random.default_rng(1)
    inputs = [_inputs(1, k, rng) for k in range(STEPS)]
    best = float("inf")
    for _ in range(3):
        brains = [Brain(params, i) for i in range(N)]
        t0 = time.perf_counter()
        for k, (own, rx) in enumerate(inputs):
            for i, brain in enumerate(brains):
                o = OwnState(0.1 * k, *(float(np.asarray(a)[0, i]) for a in own[:6]))
                recs = [
                    Reception(
                        NeighbourMessage(
                            j, k + 1, *(float(np.asarray(a)[0, i, j]) for a in rx[2:6])
                        ),
                        0.1 * k,
                        float(rx.rssi_dbm[0, i, j]),
                    )
                    for j in range(N)
                    if j != i
                ]
                brain.step(0.1 * k, o, recs)
        best = min(best, time.perf_counter() - t0)
    return best / (STEPS * N)


def _daemon_inputs(n_nb: int, steps: int = 100, per_reception: bool = False):
    rng = np.random.default_rng(1)
    out = []
    for k in range(steps):
        t = 0.2 * k / (n_nb if per_reception else 1)
        own = OwnState(t, *rng.normal(0, 0.3, 2), rng.uniform(-3, 3), 1.0, *rng.uniform(1, 3, 2))
        recs = []
        for j in [k % n_nb + 1] if per_reception else range(1, n_nb + 1):
            d = rng.uniform(0.3, 3.0)
            msg = NeighbourMessage(j, k + 1, *rng.normal(0, 0.3, 2), rng.uniform(-3, 3), 1.0)
            recs.append(Reception(msg, t, float(-63 - 20 * np.log10(d) + rng.normal(0, 5))))
        out.append((own, recs))
    return out


def _time_daemon_form(params: BrainParams, inputs, yaw_rate_radps: float | None = None) -> float:
    """Best CPU seconds per `Brain.step` over a few passes of the inputs (with a yaw rate: the
    step from the own state's arrays, `Brain._step`, as `Brain.step` will pass the rate)."""
    best = float("inf")
    for _ in range(3):
        brain = Brain(params, 0)
        if yaw_rate_radps is None:
            t0 = time.process_time()
            for own, recs in inputs:
                brain.step(own.t_s, own, recs)
        else:
            own_a = [
                OwnArrays(
                    o.vx_body_mps, o.vy_body_mps, o.yaw_rad, o.height_m, o.north_m, o.east_m,
                    yaw_rate_radps,
                )
                for o, _ in inputs
            ]  # fmt: skip
            t0 = time.process_time()
            for (own, recs), o in zip(inputs, own_a, strict=True):
                brain._step(own.t_s, o, recs)
        best = min(best, time.process_time() - t0)
    return best / len(inputs)


def _calibration_ms() -> float:
    best = float("inf")
    for _ in range(3):
        t0 = time.process_time()
        s = 0
        for i in range(10**6):
            s += i
        best = min(best, time.process_time() - t0)
    return round(best * 1e3, 1)


def _daemon_form(args, params: BrainParams) -> dict:
    n_slots = max(params.n_slots, args.neighbours)
    out = {"neighbours": args.neighbours, "backend": "compiled" if compiled.enabled() else "numpy"}
    for mode, inputs in (
        ("", _daemon_inputs(args.neighbours)),
        ("_per_reception", _daemon_inputs(args.neighbours, 300, per_reception=True)),
    ):
        for k in (1, args.hypotheses):
            p = replace(params, hypotheses=k, n_slots=n_slots)
            _time_daemon_form(p, inputs[:3])  # compile or load the kernels outside the timing
            fast = _time_daemon_form(p, inputs)
            with compiled.use_numpy():
                ref = _time_daemon_form(p, inputs)
            out[f"k{k}{mode}_us"] = round(fast * 1e6, 1)
            out[f"k{k}{mode}_numpy_us"] = round(ref * 1e6, 1)
            out[f"k{k}{mode}_compiled_vs_numpy"] = round(ref / fast, 1)
    return out


def _likely_default(args) -> dict:
    """The daemon form with the likely new default method: K = `--hypotheses`, the combined
    policy, the turning prediction fed the own yaw rate (0.3 rad/s here)."""
    params = BrainParams(
        task=TaskParams(arena=Arena.square(4.0), policy="combined"),
        hypotheses=args.hypotheses,
        yaw_rate_model=True,
        n_slots=max(8, args.neighbours),
    )
    out = {"policy": "combined", "hypotheses": args.hypotheses, "yaw_rate_model": True}
    for mode, inputs in (
        ("", _daemon_inputs(args.neighbours)),
        ("_per_reception", _daemon_inputs(args.neighbours, 300, per_reception=True)),
    ):
        _time_daemon_form(params, inputs[:3], yaw_rate_radps=0.3)
        fast = _time_daemon_form(params, inputs, yaw_rate_radps=0.3)
        with compiled.use_numpy():
            ref = _time_daemon_form(params, inputs, yaw_rate_radps=0.3)
        out[f"step{mode}_us"] = round(fast * 1e6, 1)
        out[f"step{mode}_numpy_us"] = round(ref * 1e6, 1)
        out[f"step{mode}_compiled_vs_numpy"] = round(ref / fast, 1)
    return out


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--policy", choices=("paper", "combined"), default="paper")
    ap.add_argument(
        "--hypotheses", type=int, default=8, help="K of the extra hypotheses measurement"
    )
    ap.add_argument("--neighbours", type=int, default=10, help="neighbours of the daemon form")
    args = ap.parse_args()
    params = BrainParams(task=TaskParams(arena=Arena.square(4.0), policy=args.policy))
    daemon_form = _daemon_form(args, params)
    likely_default = _likely_default(args)
    single = _time_single(params)
    batched = {r: _time_batched(params, r) for r in (1, 10, 100, 1000)}
    # the same single Brains with K position hypotheses per neighbour, against the paper's one
    multi = replace(params, hypotheses=args.hypotheses)
    single_k = _time_single(multi)
    batched_k = _time_batched(multi, 100)
    print(
        json.dumps(
            {
                "policy": args.policy,
                "daemon_form": daemon_form,
                "likely_default_daemon_form": likely_default,
                "drones_per_run": N,
                "single_us_per_drone": round(single * 1e6, 1),
                "batched_us_per_drone": {str(r): round(b * 1e6, 1) for r, b in batched.items()},
                "speedup": {str(r): round(single / b, 1) for r, b in batched.items()},
                "hypotheses": {
                    "k": args.hypotheses,
                    "single_us_per_drone": round(single_k * 1e6, 1),
                    "single_ratio_vs_one_filter": round(single_k / single, 2),
                    "batched_100_us_per_drone": round(batched_k * 1e6, 1),
                    "batched_100_ratio_vs_one_filter": round(batched_k / batched[100], 2),
                },
                "calibration_loop_ms": _calibration_ms(),
                "load_average_1min": round(os.getloadavg()[0], 2),
            }
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
