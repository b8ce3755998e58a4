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
