"""The glue-to-kernel interface by name: where each number sits in the kernels' flat arrays.

The kernels take flat float and int arrays (a call with few arguments is cheaper); this module
is the one place that says which index holds what. `brain_glue` packs by these names,
`brain_kernels` unpacks by them (numba freezes them as constants), and `Brain` reads the fused
step's outputs by them. Adding a number: give it a name here, then pack and unpack it by name.
numba's cache is keyed on the kernel file, not this one: after changing an index here, touch
`brain_kernels.py` (or clear its cache) so that it recompiles.
"""

from __future__ import annotations

from companion.core.state import N_OWN_MEAS, N_STATE

# -- `ingest` scalars (`pars`) --------------------------------------------------------------
(
    IN_TIMEOUT,  #: silence timeout (s)
    IN_INIT_DISTANCE,  #: first guess's distance (m); NaN: the measured range
    IN_POSITION_VAR,  #: first guess's position variance (m^2)
    IN_DIAGONAL,  #: the arena's diagonal (m): the largest range guess
    IN_GATE,  #: the range innovation gate (chi^2); inf: none
    IN_MEMORY,  #: hypothesis memory (s)
    IN_RSSI_PN,  #: RSSI at 1 m (dBm)
    IN_RSSI_GAMMA,  #: path-loss exponent
    IN_RSSI_VAR,  #: RSSI noise variance
    IN_UWB_VAR,  #: UWB range noise variance
) = range(10)
N_INGEST = 10

# -- `decide` scalars (`pars`) --------------------------------------------------------------
(
    DE_TIMEOUT,  #: silence timeout (s)
    DE_RADIUS,  #: drone radius r (m)
    DE_EPSILON,  #: cone margin epsilon_alpha (m)
    DE_KAPPA,  #: kappa_alpha
    DE_AVOIDANCE,  #: 1.0 when the cones are used, 0.0 when not
    DE_V_NOMINAL,  #: nominal speed (m/s)
    DE_D_SAFE,  #: wall distance (m)
    DE_MAX_COMMAND,  #: command speed limit (m/s)
    DE_MAX_ESCAPE,  #: largest escape speed (m/s)
) = range(9)
N_DECIDE = 9

# -- `step_one`'s packed constants (`cf`): fixed blocks, then three of sizes given in `opts` --
CF_INGEST = 0
CF_DECIDE = CF_INGEST + N_INGEST
CF_OWN_VAR = CF_DECIDE + N_DECIDE  #: own-state measurement noise (N_OWN_MEAS)
CF_Q = CF_OWN_VAR + N_OWN_MEAS  #: process noise (N_STATE)
CF_CENTRE = CF_Q + N_STATE  #: arena centre (north, east)
CF_TAIL = CF_CENTRE + 2  #: then the hypotheses' turns, the escape speeds, cos and sin of turns

# -- `step_one`'s integer options (`opts`) --------------------------------------------------
OP_K, OP_ONE_METRE, OP_TURNING, OP_COMBINED, OP_N_TURNS, OP_N_SPEEDS, OP_N_HEADINGS = range(7)
N_OPTS = 7

# -- `step_one`'s own state and time (`inp`) ------------------------------------------------
OWN_VX, OWN_VY, OWN_YAW, OWN_HEIGHT, OWN_NORTH, OWN_EAST, OWN_YAW_RATE, OWN_T = range(8)
N_OWN = 8

# -- one reception, a row of `rec` (NaN: not measured) --------------------------------------
RX_SLOT, RX_SEQ, RX_VX, RX_VY, RX_YAW, RX_HEIGHT, RX_TIME, RX_RSSI, RX_RANGE = range(9)
N_RX = 9

# -- `step_one`'s outputs: per slot (`out_slot`), floats (`out_f`), counts (`out_i`) --------
(
    SL_REL_X,  #: relative position extrapolated to the step time, body frame (m)
    SL_REL_Y,
    SL_RANGE,  #: estimated range (m)
    SL_BEARING,  #: estimated bearing = cone axis (rad)
    SL_ALPHA,  #: cone expansion angle (rad)
    SL_VEL_X,  #: neighbour velocity in the own body frame (m/s)
    SL_VEL_Y,
    SL_LAST_RX,  #: receive time of the last accepted message (s)
) = range(8)
N_SLOT_OUT = 8
OF_CMD_X, OF_CMD_Y, OF_WALL_DISTANCE = range(3)
N_OUT_F = 3
OI_RULE, OI_REJECTED, OI_IN_CONES, OI_ACCEPTED, OI_IGNORED, OI_GATED, OI_RESET = range(7)
N_OUT_I = 7
OB_CREATED, OB_FREED = range(2)  #: rows of `out_b` (S each)
