"""The compiled EKF kernels equal the numpy reference; the fallback to numpy works and warns once.

The inputs are those of the equality tests in test_ekf.py (random truths, 8 own-state rows,
RSSI and UWB with masks, per-filter dt, gated outliers, garbage where a filter carries nothing),
recorded step by step on the numpy path and replayed on the compiled one: every step's x and P
must agree to 1e-9, gate counts and health verdicts exactly.
"""

from __future__ import annotations

import importlib.util
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from companion.core import compiled, ekf
from companion.core.models import OwnStateModel, ProcessModel, RssiModel, UwbRangeModel
from companion.warmup import select_cache_dir
from tests.companion.core.test_ekf import _random_step_inputs, _random_truth

OWN, RSSI, UWB, PROC = OwnStateModel(), RssiModel(), UwbRangeModel(), ProcessModel()
needs_numba = pytest.mark.skipif(
    not compiled.available(),
    reason=f"compiled kernels unavailable: {compiled.unavailable_reason()}",
)
REPO = Path(__file__).resolve().parents[3]


def _recorded_run(seed: int, n: int, steps: int):
    """A run on the numpy path: per step the inputs and the outputs (x, P, n_gated)."""
    rng = np.random.default_rng(seed)
    truth = _random_truth(rng, n)
    zs, _ = _random_step_inputs(rng, truth, n)
    x, P = ekf.initial_state(zs[0], distance_m=2.0)
    record = []
    with compiled.use_numpy():
        for k in range(steps):
            dt = rng.uniform(0.1, 0.35, size=n)
            truth = PROC.function(truth, dt)
            truth[:, 2:8] += rng.normal(scale=0.05, size=(n, 6))
            zs, valid = _random_step_inputs(rng, truth, n)
            z_rssi = zs[1].copy()
            z_rssi[k % 3 :: 3] += 30.0  # outliers for the gate
            z_rssi[~valid[1]] = np.nan  # garbage where the filter carries no RSSI
            obs = [
                ekf.Observation(OWN, zs[0], valid[0]),
                ekf.Observation(RSSI, z_rssi, valid[1], gate_chi2=ekf.CHI2_1DOF_99),
                ekf.Observation(UWB, zs[2], valid[2] if k % 2 else None),
            ]
            out = ekf.step(x, P, dt, obs, PROC)
            record.append((x, P, dt, obs, out))
            x, P = out.x, out.P
    return record


@needs_numba
@pytest.mark.parametrize("n", [1, 16, 2 * ekf.CHUNK + 9])
def test_compiled_step_equals_numpy_on_recorded_inputs(n):
    record = _recorded_run(seed=42 + n, n=n, steps=200 if n < 100 else 20)
    gated = 0
    for x, P, dt, obs, ref in record:
        got = ekf.step(x, P, dt, obs, PROC)
        np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(got.P, ref.P, rtol=0, atol=1e-9)
        np.testing.assert_array_equal(got.n_gated, ref.n_gated)
        upd = ekf.update(x, P, obs)
        with compiled.use_numpy():
            upd_ref = ekf.update(x, P, obs)
        np.testing.assert_allclose(upd.x, upd_ref.x, rtol=0, atol=1e-9)
        np.testing.assert_allclose(upd.P, upd_ref.P, rtol=0, atol=1e-9)
        gated += int(ref.n_gated.sum())
    assert gated > 0  # the gate did drop rows: that path was compared too
    assert np.abs(record[-1][4].x[:, :2] - 2.0).max() > 0.5  # and the filters moved


@needs_numba
def test_compiled_likelihood_and_health_check_equal_numpy():
    record = _recorded_run(seed=5, n=64, steps=30)
    for x, P, _, obs, _ in record:
        for o in obs[1:]:
            got = ekf.log_likelihood(x, P, o)
            with compiled.use_numpy():
                ref = ekf.log_likelihood(x, P, o)
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-9)
    x, P = record[-1][4].x.copy(), record[-1][4].P.copy()
    x[3, 2] = np.nan
    P[5, 4, 4] = -1.0
    P[7, 1, 2] += 1e-3  # not symmetric
    P[9, 0, 0] = 2e4  # exploded
    P[11, 0, 1] = P[11, 1, 0] = 10.0 * np.sqrt(P[11, 0, 0] * P[11, 1, 1])  # not positive
    P[13, 6, 6] = np.inf
    got = ekf.health_check(x, P, x[0], P[0])
    with compiled.use_numpy():
        ref = ekf.health_check(x, P, x[0], P[0])
    np.testing.assert_array_equal(got.reset, ref.reset)
    assert set(np.flatnonzero(got.reset)) == {3, 5, 7, 9, 11, 13}
    np.testing.assert_array_equal(got.x, ref.x)
    np.testing.assert_array_equal(got.P, ref.P)


def test_unknown_model_kinds_take_the_numpy_path():
    """A model the kernels do not know (here a subclass) must not be run as its parent."""

    class Shifted(RssiModel):
        def linearise(self, x):
            lin = super().linearise(x)
            return lin._replace(h=lin.h + 3.0)

    rng = np.random.default_rng(3)
    truth = _random_truth(rng, 4)
    zs, _ = _random_step_inputs(rng, truth, 4)
    x, P = ekf.initial_state(zs[0], distance_m=2.0)
    obs = [ekf.Observation(OWN, zs[0]), ekf.Observation(Shifted(), zs[1])]
    got = ekf.step(x, P, 0.2, obs, PROC)
    with compiled.use_numpy():
        ref = ekf.step(x, P, 0.2, obs, PROC)
    np.testing.assert_allclose(got.x, ref.x, rtol=0, atol=1e-12)


def _child(
    code: str, extra_env: dict[str, str], pythonpath: list[str]
) -> subprocess.CompletedProcess:
    env = {k: v for k, v in os.environ.items() if k != compiled.NO_NUMBA_ENV}
    env.update(extra_env)
    env["PYTHONPATH"] = os.pathsep.join([*pythonpath, str(REPO)])
    return subprocess.run(
        [sys.executable, "-W", "always", "-c", code],
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


_FALLBACK_CHILD = """
import numpy as np
from companion.core import compiled, ekf
from companion.core.models import Models
m = Models()
x, P = ekf.initial_state(np.zeros((3, 8)), m.own)
r = ekf.step(x, P, 0.2, [ekf.Observation(m.own, np.ones((3, 8)))], m.process)
assert np.isfinite(r.x).all()
from companion.warmup import warm_up
print("enabled", compiled.enabled(), "warmed", warm_up().backend == "compiled")
"""


def test_env_var_forces_numpy_without_a_warning():
    out = _child(_FALLBACK_CHILD, {compiled.NO_NUMBA_ENV: "1"}, [])
    assert out.returncode == 0, out.stderr
    assert "enabled False warmed False" in out.stdout
    assert "CompiledUnavailableWarning" not in out.stderr


def test_numba_that_cannot_import_falls_back_with_one_warning(tmp_path):
    broken = tmp_path / "numba"
    broken.mkdir()
    (broken / "__init__.py").write_text("raise ImportError('this numba is broken on purpose')\n")
    out = _child(_FALLBACK_CHILD, {}, [str(tmp_path)])
    assert out.returncode == 0, out.stderr
    assert "enabled False warmed False" in out.stdout
    assert out.stderr.count("CompiledUnavailableWarning") == 1, out.stderr
    assert "broken on purpose" in out.stderr


def test_cache_dir_falls_back_to_the_user_cache_when_the_package_dir_is_not_writable(tmp_path):
    writable = tmp_path / "pkg"
    writable.mkdir()
    assert select_cache_dir(writable, {}) is None
    assert select_cache_dir(writable, {"NUMBA_CACHE_DIR": "/x"}) is None
    a_file = tmp_path / "not_a_dir"
    a_file.write_text("")  # nothing can be created below a file, not even by root
    env = {"XDG_CACHE_HOME": str(tmp_path / "cache")}
    assert select_cache_dir(a_file, env) == str(tmp_path / "cache" / "swarmlink" / "numba")
    assert select_cache_dir(a_file, {"NUMBA_CACHE_DIR": "/given"}) is None


def test_fly_warm_up_fills_the_cache_and_says_how_long_it_took():
    out = subprocess.run(
        [sys.executable, "-m", "swarmlink", "fly", "--warm-up"],
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr
    backend = "compiled" if compiled.available() else "numpy"
    assert out.stdout.startswith(f"warm-up: {backend} core ready in "), out.stdout


def test_the_warm_core_does_not_put_scipy_on_the_daemon_import_path():
    code = (
        "import sys\n"
        "from companion.core import compiled\n"
        "from companion.warmup import warm_up\n"
        "warm_up()\n"
        "print('scipy' in sys.modules, 'matplotlib' in sys.modules, compiled.enabled())\n"
    )
    out = _child(code, {}, [])
    assert out.returncode == 0, out.stderr
    numba_here = importlib.util.find_spec("numba") is not None  # the child unsets NO_NUMBA
    assert out.stdout.split() == ["False", "False", str(numba_here)]
