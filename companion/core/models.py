"""Process and measurement models of the relative-localization EKF (Coppola et al. 2018, sec. 3.3).

Models live apart from the filter (the Stone Soup way): each knows its function, its analytic
Jacobian and its noise. The filter (`companion.core.ekf`) takes whichever measurement models a
reception carries: the own-state rows, log-distance RSSI (eq. 3), a direct UWB range, or both.

Every function works on any leading batch shape: x is `(..., 10)` (see `companion.core.state`).
Besides `function` and the dense `jacobian`, measurement models give `linearise(x)`: h(x) and,
for each row, the state columns it touches and their coefficients (None for a unit row). The EKF
uses that structure so a scalar update touches only a few columns of P.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray

from companion.core.state import (
    N_OWN_MEAS,
    N_STATE,
    PSI_I,
    PSI_J,
    VX_I,
    VX_JRI,
    VY_I,
    VY_JRI,
    Z_I,
    Z_J,
    X,
    Y,
)

_LN10 = float(np.log(10.0))
_OWN_GATHER = [VX_I, VY_I, VX_JRI, VY_JRI, PSI_J, PSI_I, Z_J, Z_I]
#: a floor (m) inside the range's square root: keeps log10(range) and 1/range finite at contact
RANGE_EPS_M = 1e-3
_RANGE_COLS = (X, Y, Z_J, Z_I)


class SparseRow(NamedTuple):
    """One Jacobian row: the state columns it touches and their coefficients (each `(...,)`).

    `coefs is None` marks a unit row (one column, coefficient 1): the measurement is a state.
    """

    cols: tuple[int, ...]
    coefs: tuple[NDArray[np.float64], ...] | None


class Linearisation(NamedTuple):
    """A measurement model at a state: predicted measurement `(..., m)` and its Jacobian rows."""

    h: NDArray[np.float64]
    rows: tuple[SparseRow, ...]


class MeasurementModel(Protocol):
    """What the EKF needs from a measurement model."""

    @property
    def ndim_meas(self) -> int: ...

    @property
    def noise_var(self) -> NDArray[np.float64]: ...

    @property
    def angle_rows(self) -> tuple[int, ...]: ...

    def function(self, x: ArrayLike) -> NDArray[np.float64]: ...

    def jacobian(self, x: ArrayLike) -> NDArray[np.float64]: ...

    def linearise(self, x: NDArray[np.float64]) -> Linearisation: ...


def _dense(rows: tuple[SparseRow, ...], batch_shape: tuple[int, ...]) -> NDArray[np.float64]:
    """Dense Jacobian `(..., m, 10)` from sparse rows."""
    jac = np.zeros(batch_shape + (len(rows), N_STATE))
    for r, row in enumerate(rows):
        if row.coefs is None:
            jac[..., r, row.cols[0]] = 1.0
        else:
            for col, coef in zip(row.cols, row.coefs, strict=True):
                jac[..., r, col] = coef
    return jac


class _Linearised:
    """Mixin: `function` and `jacobian` from the model's `linearise`."""

    __slots__ = ()

    def function(self, x: ArrayLike) -> NDArray[np.float64]:
        """The predicted measurement h(x) `(..., m)`."""
        return self.linearise(np.asarray(x, dtype=float)).h  # type: ignore[attr-defined]

    def jacobian(self, x: ArrayLike) -> NDArray[np.float64]:
        """The analytic Jacobian dh/dx `(..., m, 10)`."""
        x = np.asarray(x, dtype=float)
        return _dense(self.linearise(x).rows, x.shape[:-1])  # type: ignore[attr-defined]


@dataclass(frozen=True, slots=True)
class ProcessNoise:
    """Eq. 7's diagonal Q, shared by the process models: SDs of position, velocities, yaws and
    heights, applied once per step (as in the paper). Defaults are the paper's tuning."""

    sigma_qp: float = 0.1
    sigma_qv: float = 0.5
    sigma_qpsi: float = 0.5
    sigma_qz: float = 0.5

    def __post_init__(self) -> None:
        if min(self.sigma_qp, self.sigma_qv, self.sigma_qpsi, self.sigma_qz) < 0:
            raise ValueError(f"process noise SDs must be >= 0: {self}")

    @property
    def noise_var(self) -> NDArray[np.float64]:
        """Diagonal of Q, shape (10,)."""
        sd = [self.sigma_qp] * 2 + [self.sigma_qv] * 4 + [self.sigma_qpsi] * 2 + [self.sigma_qz] * 2
        return np.square(np.asarray(sd, dtype=float))


@dataclass(frozen=True, slots=True)
class ProcessModel(ProcessNoise):
    """Eq. 4: relative position integrates (v_jRi - v_i) dt; everything else is constant.

    Q is eq. 7, diagonal, applied once per step (as in the paper). Defaults are the paper's tuning:
    sigma_Qp = 0.1 (high trust in the position update), the others 0.5. Like the paper, the model
    holds headings constant between messages: when the receiver turns, p_ji turns with its body
    frame and only Q absorbs that (fine for slow turns; at 0.1 rad/s the error roughly doubles).
    """

    def function(self, x: ArrayLike, dt_s: ArrayLike) -> NDArray[np.float64]:
        """x_{k+1} = f(x_k, dt) for per-filter `dt_s` of the batch shape (or a scalar)."""
        x = np.array(x, dtype=float)
        dt = np.asarray(dt_s, dtype=float)
        x[..., X] += (x[..., VX_JRI] - x[..., VX_I]) * dt
        x[..., Y] += (x[..., VY_JRI] - x[..., VY_I]) * dt
        return x

    def jacobian(self, x: ArrayLike, dt_s: ArrayLike) -> NDArray[np.float64]:
        """F = df/dx `(..., 10, 10)` (the model is linear, so F depends on dt only)."""
        x = np.asarray(x, dtype=float)
        dt = np.broadcast_to(np.asarray(dt_s, dtype=float), x.shape[:-1])
        jac = np.broadcast_to(np.eye(N_STATE), x.shape[:-1] + (N_STATE, N_STATE)).copy()
        jac[..., X, VX_I] = -dt
        jac[..., X, VX_JRI] = dt
        jac[..., Y, VY_I] = -dt
        jac[..., Y, VY_JRI] = dt
        return jac


@dataclass(frozen=True, slots=True)
class TurningProcessModel(ProcessNoise):
    """Eq. 4 for turning drones: the receiver's yaw rate turns its body frame, so p_ji, v_i and
    v_jRi (all in that frame) rotate by -omega_i dt; the yaws advance by their rates.

    Over one step both drones' velocities are taken constant over ground (as eq. 4 does) and the
    yaw rates constant: x' = R(-omega_i dt) applied to [p + (v_jRi - v_i) dt, v_i, v_jRi], psi_j
    += omega_j dt, psi_i += omega_i dt. With both rates 0 it is exactly `ProcessModel`. The own
    rate comes from the own autopilot, the neighbour's from its messages (a field, or successive
    yaws). Linear in x for given rates, so F is the transition matrix itself. Same Q as eq. 7.
    """

    def jacobian(
        self,
        x: ArrayLike,
        dt_s: ArrayLike,
        yaw_rate_i_radps: ArrayLike,
        yaw_rate_j_radps: ArrayLike,
    ) -> NDArray[np.float64]:
        """F = df/dx `(..., 10, 10)` for per-filter dt and yaw rates (scalars broadcast)."""
        del yaw_rate_j_radps  # it only shifts psi_j: no x dependence
        x = np.asarray(x, dtype=float)
        shape = x.shape[:-1]
        dt = np.broadcast_to(np.asarray(dt_s, dtype=float), shape)
        theta = np.broadcast_to(np.asarray(yaw_rate_i_radps, dtype=float), shape) * dt
        c, s = np.cos(theta), np.sin(theta)
        jac = np.broadcast_to(np.eye(N_STATE), shape + (N_STATE, N_STATE)).copy()
        # R(-theta) = [[c, s], [-s, c]] on (x, y), (vx_i, vy_i) and (vx_jRi, vy_jRi)
        for a, b in ((X, Y), (VX_I, VY_I), (VX_JRI, VY_JRI)):
            jac[..., a, a], jac[..., a, b], jac[..., b, a], jac[..., b, b] = c, s, -s, c
        for col, sign in ((VX_I, -1.0), (VX_JRI, 1.0)):
            jac[..., X, col], jac[..., X, col + 1] = sign * dt * c, sign * dt * s
            jac[..., Y, col], jac[..., Y, col + 1] = -sign * dt * s, sign * dt * c
        return jac

    def function(
        self,
        x: ArrayLike,
        dt_s: ArrayLike,
        yaw_rate_i_radps: ArrayLike,
        yaw_rate_j_radps: ArrayLike,
    ) -> NDArray[np.float64]:
        """x_{k+1} = f(x_k, dt, omega_i, omega_j)."""
        x = np.asarray(x, dtype=float)
        out = (self.jacobian(x, dt_s, yaw_rate_i_radps, 0.0) @ x[..., None])[..., 0]
        dt = np.asarray(dt_s, dtype=float)
        out[..., PSI_J] += np.asarray(yaw_rate_j_radps, dtype=float) * dt
        out[..., PSI_I] += np.asarray(yaw_rate_i_radps, dtype=float) * dt
        return out


@dataclass(frozen=True, slots=True)
class OwnStateModel(_Linearised):
    """The 8 non-range rows of eq. 5: [vx_i, vy_i, vx_j, vy_j, psi_j, psi_i, z_j, z_i].

    v_j is measured in j's body frame: h = R(psi_j - psi_i)^T v_jRi. Yaw rows are angles: their
    residuals are wrapped to [-pi, pi). Noise is eq. 6 with the paper's SDs (0.2 each).
    """

    sigma_v_mps: float = 0.2
    sigma_psi_rad: float = 0.2
    sigma_z_m: float = 0.2

    def __post_init__(self) -> None:
        if min(self.sigma_v_mps, self.sigma_psi_rad, self.sigma_z_m) <= 0:
            raise ValueError(f"measurement noise SDs must be > 0: {self}")

    @property
    def ndim_meas(self) -> int:
        return N_OWN_MEAS

    @property
    def noise_var(self) -> NDArray[np.float64]:
        sd = [self.sigma_v_mps] * 4 + [self.sigma_psi_rad] * 2 + [self.sigma_z_m] * 2
        return np.square(np.asarray(sd, dtype=float))

    @property
    def angle_rows(self) -> tuple[int, ...]:
        return (4, 5)

    def linearise(self, x: NDArray[np.float64]) -> Linearisation:
        a = x[..., PSI_J] - x[..., PSI_I]
        c, s = np.cos(a), np.sin(a)
        vx, vy = x[..., VX_JRI], x[..., VY_JRI]
        h = np.take(x, _OWN_GATHER, axis=-1)
        h_x = c * vx + s * vy
        h_y = c * vy - s * vx
        h[..., 2] = h_x
        h[..., 3] = h_y
        cols = (VX_JRI, VY_JRI, PSI_J, PSI_I)
        rows = (
            SparseRow((VX_I,), None),
            SparseRow((VY_I,), None),
            SparseRow(cols, (c, s, h_y, -h_y)),
            SparseRow(cols, (-s, c, -h_x, h_x)),
            SparseRow((PSI_J,), None),
            SparseRow((PSI_I,), None),
            SparseRow((Z_J,), None),
            SparseRow((Z_I,), None),
        )
        return Linearisation(h, rows)

    def measure(
        self,
        v_i_body_mps: ArrayLike,
        v_j_body_mps: ArrayLike,
        yaw_j_rad: ArrayLike,
        yaw_i_rad: ArrayLike,
        height_j_m: ArrayLike,
        height_i_m: ArrayLike,
    ) -> NDArray[np.float64]:
        """Stack what the two drones report into the measurement vector `(..., 8)`."""
        vi = np.asarray(v_i_body_mps, dtype=float)
        vj = np.asarray(v_j_body_mps, dtype=float)
        parts = np.broadcast_arrays(
            vi[..., 0],
            vi[..., 1],
            vj[..., 0],
            vj[..., 1],
            np.asarray(yaw_j_rad, dtype=float),
            np.asarray(yaw_i_rad, dtype=float),
            np.asarray(height_j_m, dtype=float),
            np.asarray(height_i_m, dtype=float),
        )
        return np.stack(parts, axis=-1)


def range_m(x: ArrayLike) -> NDArray[np.float64]:
    """Eq. 1: 3-D range between the drones, sqrt(x^2 + y^2 + (z_j - z_i)^2) (floored, see EPS)."""
    x = np.asarray(x, dtype=float)
    dz = x[..., Z_J] - x[..., Z_I]
    return np.sqrt(x[..., X] ** 2 + x[..., Y] ** 2 + dz * dz + RANGE_EPS_M**2)


def _range_parts(x: NDArray[np.float64]):
    """Range and its gradient w.r.t. (x, y, z_j, z_i), divided by the range: shared work."""
    px, py = x[..., X], x[..., Y]
    dz = x[..., Z_J] - x[..., Z_I]
    rho2 = px * px + py * py + dz * dz + RANGE_EPS_M**2
    return np.sqrt(rho2), rho2, px, py, dz


class _OneRange(_Linearised):
    """Mixin of the one-row range measurements: one row, no angle, the variance of `_sigma`."""

    __slots__ = ()

    @property
    def ndim_meas(self) -> int:
        return 1

    @property
    def noise_var(self) -> NDArray[np.float64]:
        return np.array([self._sigma**2])  # type: ignore[attr-defined]

    @property
    def angle_rows(self) -> tuple[int, ...]:
        return ()


@dataclass(frozen=True, slots=True)
class RssiModel(_OneRange):
    """Eq. 3, log-distance: S = Pn - 10 gamma log10(range), Gaussian noise sigma (dB).

    Paper defaults: Pn = -63 dB at 1 m, gamma = 2 (free space), sigma_m = 5 dB.
    """

    pn_dbm: float = -63.0
    gamma: float = 2.0
    sigma_dbm: float = 5.0

    def __post_init__(self) -> None:
        if not (self.gamma > 0 and self.sigma_dbm > 0):
            raise ValueError(f"RSSI model needs gamma > 0 and sigma_dbm > 0: {self}")

    @property
    def _sigma(self) -> float:
        return self.sigma_dbm

    def rssi_dbm(self, distance_m: ArrayLike) -> NDArray[np.float64]:
        """The model's RSSI at a distance (no noise)."""
        d = np.asarray(distance_m, dtype=float)
        return self.pn_dbm - 10.0 * self.gamma * np.log10(d)

    def invert(self, rssi_dbm: ArrayLike) -> NDArray[np.float64]:
        """The distance the model gives for an RSSI: the naive range estimate the EKF must beat."""
        s = np.asarray(rssi_dbm, dtype=float)
        return 10.0 ** ((self.pn_dbm - s) / (10.0 * self.gamma))

    def linearise(self, x: NDArray[np.float64]) -> Linearisation:
        rho, rho2, px, py, dz = _range_parts(x)
        h = (self.pn_dbm - 10.0 * self.gamma * np.log10(rho))[..., None]
        k = (-10.0 * self.gamma / _LN10) / rho2  # dS/drho * drho/d(.) = k * (.)
        kdz = k * dz
        return Linearisation(h, (SparseRow(_RANGE_COLS, (k * px, k * py, kdz, -kdz)),))


@dataclass(frozen=True, slots=True)
class UwbRangeModel(_OneRange):
    """A direct two-way-ranging measurement of eq. 1 (UWB), Gaussian noise sigma (m)."""

    sigma_m: float = 0.1

    def __post_init__(self) -> None:
        if not self.sigma_m > 0:
            raise ValueError(f"UWB range model needs sigma_m > 0: {self}")

    @property
    def _sigma(self) -> float:
        return self.sigma_m

    def linearise(self, x: NDArray[np.float64]) -> Linearisation:
        rho, _, px, py, dz = _range_parts(x)
        k = 1.0 / rho
        kdz = k * dz
        return Linearisation(rho[..., None], (SparseRow(_RANGE_COLS, (k * px, k * py, kdz, -kdz)),))


@dataclass(frozen=True, slots=True)
class Models:
    """The set of models one bank runs with (paper defaults)."""

    process: ProcessModel = field(default_factory=ProcessModel)
    own: OwnStateModel = field(default_factory=OwnStateModel)
    rssi: RssiModel = field(default_factory=RssiModel)
    uwb: UwbRangeModel = field(default_factory=UwbRangeModel)
