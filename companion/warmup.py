"""Set up and warm the core's compiled kernels for this process, and say how long it took.

`prepare()` decides where numba caches its machine code and imports numba without dragging
scipy in; it runs before anything asks `companion.core.compiled` whether the kernels can be
used (the daemon, the CLI and the batch simulator call it at start; it is idempotent).
`warm_up()` prepares, then calls every kernel once on tiny inputs through the public core
functions, so that the daemon compiles (or loads) them before it arms; `swarmlink fly
--warm-up` does the same once at install time to fill the cache (a cold compile is slow, a
warm cache fast). File probes, environment variables and timing live here, not in
`companion.core`, which does no I/O and reads no clock.
"""

from __future__ import annotations

import contextlib
import functools
import os
import sys
import tempfile
import time
from collections.abc import Iterator, Mapping
from pathlib import Path
from typing import NamedTuple

import numpy as np


class WarmUp(NamedTuple):
    """What the warm-up did: the backend in use and the wall time it took."""

    backend: str  #: "compiled" (numba kernels) or "numpy" (the reference; nothing to compile)
    seconds: float
    reason: str = ""  #: why numpy, when it is


def select_cache_dir(package_dir: Path, environ: Mapping[str, str]) -> str | None:
    """The NUMBA_CACHE_DIR to set, or None to leave numba's default (next to the sources).

    None when the environment already sets one or `package_dir/__pycache__` is writable;
    otherwise the user cache directory (`$XDG_CACHE_HOME` or `~/.cache`) + `swarmlink/numba`.
    """
    if environ.get("NUMBA_CACHE_DIR"):
        return None
    if _writable(package_dir / "__pycache__"):
        return None
    base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "swarmlink", "numba")


def _writable(directory: Path) -> bool:
    """Can files be created in `directory` (made if missing)? Tried for real, not os.access
    (which says yes to root on a read-only mount)."""
    try:
        directory.mkdir(parents=True, exist_ok=True)
        with tempfile.NamedTemporaryFile(dir=directory, prefix=".swarmlink-probe-"):
            pass
    except OSError:
        return False
    return True


@contextlib.contextmanager
def _scipy_hidden() -> Iterator[None]:
    """`import scipy` fails inside this block unless scipy is loaded already.

    numba imports scipy (and scipy.linalg) only to check its version and to offer BLAS-backed
    `np.linalg`, which no kernel here uses; on a dev machine with the `sim` extra that would put
    scipy on the daemon's import path. A process that has scipy already
    (simulator, reports) is left as it is. Compiling or loading a kernel looks for scipy too.
    """
    if "scipy" in sys.modules:
        yield
        return
    sys.modules["scipy"] = None  # type: ignore[assignment]  # import scipy -> ImportError
    try:
        yield
    finally:
        if sys.modules.get("scipy", 0) is None:
            del sys.modules["scipy"]


@functools.cache
def prepare() -> tuple[bool, str]:
    """Point numba's cache somewhere writable and load the kernels (scipy hidden meanwhile);
    returns whether the compiled kernels can be used, and why not. Once per process."""
    from companion.core import compiled

    if os.environ.get(compiled.NO_NUMBA_ENV, "") in ("", "0"):
        cache_dir = select_cache_dir(Path(compiled.__file__).resolve().parent, os.environ)
        if cache_dir is not None:
            os.environ["NUMBA_CACHE_DIR"] = cache_dir
    with _scipy_hidden():
        return compiled.availability()


def warm_up() -> WarmUp:
    """Prepare, then call each kernel once (compiling or loading it); timed."""
    t0 = time.perf_counter()
    available, reason = prepare()
    if available:
        with _scipy_hidden():
            _run()
    seconds = time.perf_counter() - t0
    return WarmUp("compiled" if available else "numpy", seconds, reason)


def _run() -> None:
    """One call of each kernel (the EKF bank with every observation kind, health check,
    likelihood; the Brain's steps)."""
    from companion.core import ekf
    from companion.core.models import Models

    m = Models()
    z_own = np.zeros((1, 8))
    x, P = ekf.initial_state(z_own, m.own)
    valid = np.ones(1, dtype=bool)
    obs = [
        ekf.Observation(m.own, z_own),
        ekf.Observation(m.rssi, np.full((1, 1), -63.0), valid, ekf.CHI2_1DOF_99),
        ekf.Observation(m.uwb, np.ones((1, 1)), valid),
    ]
    x, P, _ = ekf.step(x, P, np.full(1, 0.2), obs, m.process)
    ekf.update(x, P, obs)
    ekf.health_check(x, P, x, P)
    ekf.log_likelihood(x, P, obs[1])
    ekf.log_likelihood(x, P, obs[2])
    _run_brain()
    _run_batch()


def _kinds():
    """The parameter kinds whose kernels differ: the paper's method with K = 1 and K > 1 (the
    fused single-Brain step) and the default method (turning prediction, cone margins, weave)."""
    from companion.core.brain import BrainParams
    from companion.core.methods import with_method

    return [BrainParams(hypotheses=1), BrainParams(hypotheses=2), with_method(BrainParams())]


def _run_brain() -> None:
    """One Brain step of each kind the daemon and simulator use (K = 1 and K > 1, the paper's
    method and the default, RSSI and UWB, a new and a known neighbour)."""
    from companion.core.brain import Brain
    from companion.core.types import NeighbourMessage, OwnState, Reception

    for params in _kinds():
        brain = Brain(params, own_id=0)
        own = OwnState(0.0, 0.1, 0.0, 0.0, 1.0, 1.0, 1.0, 0.05)
        for t in (0.0, 0.2):
            msg = NeighbourMessage(1, int(t * 10) + 1, 0.0, 0.1, 0.5, 1.0)
            brain.step(t, own, [Reception(msg, t, rssi_dbm=-65.0, range_m=1.5)])


def _run_batch() -> None:
    """One `BatchBrain` step (the simulator's batched ingest and decision kernels)."""
    from companion.core.brain import BatchBrain, OwnArrays, ReceptionArrays

    for params in _kinds():
        brain = BatchBrain(params, (1, 2), 1)
        own = OwnArrays(*(np.full((1, 2), v) for v in (0.0, 0.1, 0.0, 1.0, 1.0, 1.0, 0.05)))
        rx = ReceptionArrays.empty((1, 2), 1)._replace(
            received=np.ones((1, 2, 1), bool), rssi_dbm=np.full((1, 2, 1), -65.0)
        )
        brain.step(0.0, own, rx)
