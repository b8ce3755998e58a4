"""Call every compiled kernel once on tiny inputs, through the public core functions, so that
numba compiles them (or loads them from its cache) before the caller needs them fast."""

from __future__ import annotations

import numpy as np

from companion.core import ekf
from companion.core.models import Models


def run() -> None:
    """One call of each kernel (the EKF bank with every observation kind, health check,
    likelihood)."""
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
    run_brain()


def _kinds():
    """The parameter kinds whose kernels differ: the paper's method with K = 1 and K > 1 (the
    fused single-Brain step) and the default method (turning prediction, cone margins, weave)."""
    from companion.core.brain import BrainParams
    from companion.core.methods import with_method

    return [BrainParams(hypotheses=1), BrainParams(hypotheses=2), with_method(BrainParams())]


def run_brain() -> None:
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
    run_batch()


def run_batch() -> None:
    """One `BatchBrain` step (the simulator's batched ingest and decision kernels)."""
    from companion.core.brain import BatchBrain, OwnArrays, ReceptionArrays

    for params in _kinds():
        brain = BatchBrain(params, (1, 2), 1)
        own = OwnArrays(*(np.full((1, 2), v) for v in (0.0, 0.1, 0.0, 1.0, 1.0, 1.0, 0.05)))
        rx = ReceptionArrays.empty((1, 2), 1)._replace(
            received=np.ones((1, 2, 1), bool), rssi_dbm=np.full((1, 2, 1), -65.0)
        )
        brain.step(0.0, own, rx)
