"""The estimate a ground station sees: range/bearing SDs are the linearised J P J^T."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.core.brain import NeighbourDiagnostics
from companion.core.state import X, Y
from companion.operator import estimate_of


def _diag(x: np.ndarray, P: np.ndarray) -> NeighbourDiagnostics:
    return NeighbourDiagnostics(
        sender_id=7, slot=0, x=x, P=P, rel_pos_body_m=(float(x[X]), float(x[Y])),
        rel_vel_body_mps=(0.0, 0.0), range_m=math.hypot(x[X], x[Y]),
        bearing_rad=math.atan2(x[Y], x[X]), cone_alpha_rad=0.1, last_rx_s=0.0,
    )  # fmt: skip


def test_estimate_sds_equal_the_matrix_form_on_random_filters() -> None:
    rng = np.random.default_rng(5)
    for _ in range(200):
        x = rng.normal(0.0, 3.0, 10)
        a = rng.normal(0.0, 1.0, (10, 10))
        P = a @ a.T + 1e-3 * np.eye(10)
        e = estimate_of(_diag(x, P))
        r2 = x[X] ** 2 + x[Y] ** 2
        j_r = np.array([x[X], x[Y]]) / math.sqrt(r2)
        j_b = np.array([-x[Y], x[X]]) / r2
        cov = P[np.ix_((X, Y), (X, Y))]
        assert e.range_sd_m == pytest.approx(math.sqrt(j_r @ cov @ j_r), rel=1e-9)
        assert e.bearing_sd_rad == pytest.approx(math.sqrt(j_b @ cov @ j_b), rel=1e-9)
        assert e.sender_id == 7 and e.range_m == pytest.approx(math.sqrt(r2))


def test_a_neighbour_at_the_origin_gives_finite_sds() -> None:
    e = estimate_of(_diag(np.zeros(10), np.eye(10)))
    assert math.isfinite(e.range_sd_m) and math.isfinite(e.bearing_sd_rad)
