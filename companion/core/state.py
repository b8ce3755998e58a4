"""Indices of the relative-localization state (paper eq. 4) and of the own-state measurement.

State: [x_ji, y_ji, vx_i, vy_i, vx_jRi, vy_jRi, psi_j, psi_i, z_j, z_i] -- position of j in i's
body frame (x forward, y right), i's body velocity, j's body velocity rotated into i's body frame,
both NED yaws, both heights (up). The own-state measurement carries the 8 non-range rows of eq. 5:
[vx_i, vy_i, vx_j, vy_j, psi_j, psi_i, z_j, z_i] with v_j in j's own body frame.
"""

from __future__ import annotations

N_STATE = 10

X, Y, VX_I, VY_I, VX_JRI, VY_JRI, PSI_J, PSI_I, Z_J, Z_I = range(N_STATE)

#: rows of the own-state measurement vector
M_VX_I, M_VY_I, M_VX_J, M_VY_J, M_PSI_J, M_PSI_I, M_Z_J, M_Z_I = range(8)
N_OWN_MEAS = 8
