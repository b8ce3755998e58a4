"""Speed of the EKF bank vs a loop over filterpy EKFs doing the same maths; prints one JSON object.

Microseconds per filter-step (predict + update with all 9 measurements: 8 own-state rows and
RSSI) for N filters; filterpy only up to N = 128 (its cost per filter does not depend on N, so
past 128 the ratio is taken against its N = 128 figure). Each figure is the best of several
repeats of CPU time of this process (`time.process_time`, BLAS pinned to one thread), so other
work on a shared machine inflates it less than wall-clock time; the wall-clock figures are in
the `wall_*` keys. Also reported: the health check per filter (`health_check_us`), which the
Brain runs after every update, and `floor_us_per_filter_at_4096`: what the unavoidable pieces of
the bank's large-N update cost alone (the rank-9 matmul, P in and out of the batch-last layout,
the sequential row corrections), the floor under the numpy bank at N = 4096.
`swarmlink_us` is the bank as the core runs it (the compiled kernels when numba is there, see
`backend`); `numpy_us` the numpy reference in the same run, `compiled_vs_numpy` their ratio.
Run: `.venv/bin/python benchmarks/ekf_bank.py`.
"""

from __future__ import annotations

import os

os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")  # before numpy: one core, honest CPU time

import argparse  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402

from companion.core import compiled, ekf  # noqa: E402
from companion.core.frames import wrap_angle  # noqa: E402
from companion.core.models import OwnStateModel, ProcessModel, RssiModel  # noqa: E402
from companion.core.state import N_STATE  # noqa: E402

OWN, RSSI, PROC = OwnStateModel(), RssiModel(), ProcessModel()
N_FILTERS = (1, 8, 32, 128, 1024, 4096)
FILTERPY_MAX_N = 128
#: keep repeating short timing runs until this much time went into them (best of them counts)
MIN_TIMING_S = 1.0


def _inputs(rng: np.random.Generator, n: int, steps: int):
    """A sane random scenario: states, and per step dt and noisy measurements."""
    truth = np.zeros((n, N_STATE))
    truth[:, :2] = rng.uniform(-5, 5, size=(n, 2))
    truth[:, 2:6] = rng.normal(scale=0.7, size=(n, 4))
    truth[:, 6:8] = rng.uniform(-np.pi, np.pi, size=(n, 2))
    truth[:, 8:] = rng.uniform(0.5, 2.5, size=(n, 2))
    per_step = []
    for _ in range(steps):
        dt = rng.uniform(0.15, 0.25, size=n)
        truth = PROC.function(truth, dt)
        z_own = OWN.function(truth) + rng.normal(scale=0.2, size=(n, 8))
        z_rssi = RSSI.function(truth) + rng.normal(scale=5.0, size=(n, 1))
        per_step.append((dt, z_own, z_rssi))
    x0, p0 = ekf.initial_state(per_step[0][1])
    return x0, p0, per_step


def _time_bank(x0, p0, per_step, repeats: int) -> tuple[float, float, float]:
    """Best (CPU, wall) seconds for the steps, and best CPU seconds of the health checks."""
    best_cpu = best_wall = best_health = float("inf")
    spent = 0.0
    for i in range(repeats * 10):  # at least `repeats` runs, more while they are short
        if i >= repeats and spent > MIN_TIMING_S:
            break
        x, p = x0, p0
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        for dt, z_own, z_rssi in per_step:
            obs = [ekf.Observation(OWN, z_own), ekf.Observation(RSSI, z_rssi)]
            x, p, _ = ekf.step(x, p, dt, obs, PROC)  # predict + update, fused
        best_cpu = min(best_cpu, time.process_time() - t_cpu)
        best_wall = min(best_wall, time.perf_counter() - t_wall)
        spent += time.perf_counter() - t_wall
        t_cpu = time.process_time()
        for _ in per_step:
            ekf.health_check(x, p, x0, p0)
        best_health = min(best_health, time.process_time() - t_cpu)
    return best_cpu, best_wall, best_health


def _residual(a, b):
    y = np.subtract(a, b)
    y[5:7, 0] = wrap_angle(y[5:7, 0])
    return y


def _time_filterpy(x0, p0, per_step, repeats: int) -> tuple[float, float]:
    from filterpy.kalman import ExtendedKalmanFilter

    def hjac(xc):
        return np.vstack([OWN.jacobian(xc[:, 0]), RSSI.jacobian(xc[:, 0])])

    def hx(xc):
        return np.concatenate([OWN.function(xc[:, 0]), RSSI.function(xc[:, 0])])[:, None]

    r = np.diag(np.concatenate([OWN.noise_var, RSSI.noise_var]))
    q = np.diag(PROC.noise_var)
    best_cpu = best_wall = float("inf")
    for _ in range(repeats):
        filters = []
        for i in range(x0.shape[0]):
            f = ExtendedKalmanFilter(dim_x=N_STATE, dim_z=9)
            f.x, f.P, f.Q, f.R = x0[i][:, None].copy(), p0[i].copy(), q, r
            filters.append(f)
        t_cpu, t_wall = time.process_time(), time.perf_counter()
        for dt, z_own, z_rssi in per_step:
            z_all = np.concatenate([z_own, z_rssi], axis=-1)[..., None]
            for i, f in enumerate(filters):
                f.F = PROC.jacobian(f.x[:, 0], dt[i])
                f.predict()
                f.update(z_all[i], hjac, hx, residual=_residual)
        best_cpu = min(best_cpu, time.process_time() - t_cpu)
        best_wall = min(best_wall, time.perf_counter() - t_wall)
    return best_cpu, best_wall


def _floor_us(n: int = 4096, chunk: int = 512, repeats: int = 20) -> dict[str, float]:
    """CPU us per filter of the pieces any numpy bank of this design pays at large N.

    On random work arrays shaped as the bank's (9 rows, batch-last, `chunk` filters at a time):
    the rank-9 correction of [P x] as one small batched matmul, reading P into the batch-last
    layout, writing it back out with the correction, and the 8 sequential row corrections.
    """
    from numpy._core.multiarray import c_einsum

    rng = np.random.default_rng(1)
    rows, width = 9, 14
    v, gain = rng.normal(size=(2, rows, width, chunk))
    b = rng.normal(size=(N_STATE, width + 6, chunk))
    p_in = rng.normal(size=(chunk, N_STATE, N_STATE))
    p_out, x_out = np.empty((chunk, N_STATE, N_STATE)), np.empty((chunk, N_STATE))
    corr = np.empty((chunk, N_STATE, N_STATE + 1))
    u = np.empty((width, chunk))

    def matmul():
        ub = v[:, :N_STATE].transpose(2, 1, 0)
        np.matmul(ub, gain[:, : N_STATE + 1].transpose(2, 0, 1), out=corr)

    def transpose_in():
        b[:, :N_STATE] = p_in.transpose(1, 2, 0)

    def write_out():
        np.subtract(b[:, :N_STATE].transpose(2, 0, 1), corr[..., :N_STATE], out=p_out)
        np.subtract(b[:, N_STATE].T, corr[..., N_STATE], out=x_out)

    def row_corrections():
        for k in range(1, rows):
            c_einsum("kab,kb->ab", gain[:k], v[:k, 3], out=u)

    out = {}
    for name, fun in (("rank9_matmul", matmul), ("transpose_in", transpose_in)) + (
        ("write_out", write_out),
        ("row_corrections", row_corrections),
    ):
        best = float("inf")
        for _ in range(repeats):
            t = time.process_time()
            for _ in range(n // chunk):
                fun()
            best = min(best, time.process_time() - t)
        out[name] = round(best / n * 1e6, 3)
    out["sum"] = round(sum(out.values()), 3)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=50, help="filter steps per timing run")
    parser.add_argument("--repeats", type=int, default=5, help="timing runs; the best is kept")
    args = parser.parse_args(argv)
    rng = np.random.default_rng(0)
    keys = ("n_filters", "swarmlink_us", "numpy_us", "compiled_vs_numpy", "filterpy_us", "ratio")
    keys += ("health_check_us", "numpy_health_check_us")
    out: dict[str, object] = {k: [] for k in keys + ("wall_swarmlink_us", "wall_filterpy_us")}
    fp_ref = None
    for n in N_FILTERS:
        x0, p0, per_step = _inputs(rng, n, args.steps)
        steps = len(per_step) * n
        _time_bank(x0, p0, per_step[:2], 1)  # compile (or load) the kernels outside the timing
        cpu, wall, health = _time_bank(x0, p0, per_step, args.repeats)
        with compiled.use_numpy():
            np_cpu, _, np_health = _time_bank(x0, p0, per_step, args.repeats)
        bank_us, bank_wall_us = cpu / steps * 1e6, wall / steps * 1e6
        fp_us = fp_wall_us = None
        if n <= FILTERPY_MAX_N:
            fp_steps = per_step[: max(5, 400 // n)]
            fp_cpu, fp_wall = _time_filterpy(x0, p0, fp_steps, args.repeats)
            fp_us = fp_cpu / (len(fp_steps) * n) * 1e6
            fp_wall_us = fp_wall / (len(fp_steps) * n) * 1e6
            fp_ref = fp_us
        out["n_filters"].append(n)
        out["swarmlink_us"].append(round(bank_us, 3))
        out["numpy_us"].append(round(np_cpu / steps * 1e6, 3))
        out["compiled_vs_numpy"].append(round(np_cpu / cpu, 1))
        out["numpy_health_check_us"].append(round(np_health / steps * 1e6, 3))
        out["filterpy_us"].append(None if fp_us is None else round(fp_us, 2))
        out["ratio"].append(round((fp_us or fp_ref) / bank_us, 1))
        out["health_check_us"].append(round(health / steps * 1e6, 3))
        out["wall_swarmlink_us"].append(round(bank_wall_us, 3))
        out["wall_filterpy_us"].append(None if fp_wall_us is None else round(fp_wall_us, 2))
        print(f"N={n}: {bank_us:.3f} us/filter-step (CPU), filterpy {fp_us}", file=sys.stderr)
    out["floor_us_per_filter_at_4096"] = _floor_us()
    out["backend"] = "compiled" if compiled.enabled() else "numpy"
    out["clock"] = "process_time (CPU of this process); wall_* are perf_counter"
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
