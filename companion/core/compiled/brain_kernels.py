"""numba kernels of the Brain step: ingest (accept, predict, start, update, health, hypotheses)
and the paper policy's decision (cones of eq. 8-12, M1 wall rule, clockwise escape search).

Same maths as `companion.core.brain`, `companion.core.cones` and `companion.core.task` (the
reference), one drone and slot at a time. Arrays are flat: slots `(D * S, ...)`, drones
`(D, ...)`; the state arrays are updated in place (the caller passes copies).
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

from companion.core.compiled import layout as L
from companion.core.compiled.ekf_kernels import (
    KIND_RSSI,
    KIND_UWB,
    healthy_one,
    own_rows,
    predict_one,
    predict_turning_one,
    range_loglik_one,
    range_row,
)
from companion.core.state import PSI_I, PSI_J, VX_I, VX_JRI, VY_I, VY_JRI, Z_I, Z_J, X, Y

SEQ_MODULUS = 2**32
_HALF_SEQ = 2**31
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


@njit(**_JIT)
def _speed_level(lv, sched, s0, max_esc):
    """Escape speed level lv: 0 is the desired speed s0, then the schedule's levels above s0 and
    within the cap; -1.0 for a level to skip (`cones.speed_levels`)."""
    if lv == 0:
        return s0
    speed = sched[lv - 1]
    if speed > s0 and speed <= max_esc + 1e-12:
        return speed
    return -1.0


@njit(**_JIT)
def _towards_centre(centre, pn, pe):
    """`task.towards_centre_ne` of one position: unit vector (north when at the centre)."""
    dn, de = centre[0] - pn, centre[1] - pe
    nrm = math.hypot(dn, de)
    if nrm > 1e-9:
        m = max(nrm, 1e-12)
        return dn / m, de / m
    return 1.0, 0.0


@njit(**_JIT)
def _start(x0, P0, z, turn, dist, dn, de, yaw, one_metre, pos_var, var_own):
    """`reference._initial_rows` + `ekf.initial_state` for one filter, into x0 (N_STATE,) and
    P0 (N_STATE, N_STATE)."""
    a = z[4] - z[5]
    c, s = math.cos(a), math.sin(a)
    x0[VX_I] = z[0]
    x0[VY_I] = z[1]
    x0[VX_JRI] = c * z[2] - s * z[3]
    x0[VY_JRI] = s * z[2] + c * z[3]
    x0[PSI_J] = z[4]
    x0[PSI_I] = z[5]
    x0[Z_J] = z[6]
    x0[Z_I] = z[7]
    if one_metre:
        ct, st = math.cos(turn), math.sin(turn)
        x0[X] = ct * 1.0 - st * 1.0
        x0[Y] = st * 1.0 + ct * 1.0
    else:
        cy, sy = math.cos(-yaw), math.sin(-yaw)
        fx = cy * dn - sy * de
        fy = sy * dn + cy * de
        b = math.atan2(fy, fx) + turn
        x0[X] = dist * math.cos(b)
        x0[Y] = dist * math.sin(b)
    for i in range(L.N_STATE):
        for j in range(L.N_STATE):
            P0[i, j] = 0.0
    P0[X, X] = pos_var
    P0[Y, Y] = pos_var
    for col in (VX_I, VY_I, VX_JRI, VY_JRI):
        P0[col, col] = var_own[0]
    P0[PSI_J, PSI_J] = var_own[4]
    P0[PSI_I, PSI_I] = var_own[5]
    P0[Z_J, Z_J] = var_own[6]
    P0[Z_I, Z_I] = var_own[7]


@njit(**_JIT)
def _first_distance(init_d, has_rng, r_rng, has_rssi, r_rssi, pn, gamma, diag):
    """A new filter's first range guess: `init_d`, else the UWB range, else the RSSI inverted
    through the log-distance model, else 1 m; clipped to [0.1 m, the arena's diagonal]."""
    if not math.isnan(init_d):
        return init_d
    if has_rng:
        dist = r_rng
    elif has_rssi:
        dist = 10.0 ** ((pn - r_rssi) / (10.0 * gamma))
    else:
        dist = 1.0
    if math.isnan(dist):
        dist = 1.0
    return min(max(dist, 0.1), max(diag, 0.1))


@njit(**_JIT)
def _copy(x_from, P_from, x_to, P_to):
    """One filter's state and covariance copied element by element."""
    for a in range(L.N_STATE):
        x_to[a] = x_from[a]
        for b in range(L.N_STATE):
            P_to[a, b] = P_from[a, b]


@njit(**_JIT)
def _pick(K, score, was_reset):
    """The best hypothesis of a slot and whether any was reset; a reset one's score becomes
    the slot's worst first (it must earn its place). numpy's min and argmax: NaN wins, the
    first maximum is taken."""
    any_reset = False
    for k in range(K):
        any_reset |= was_reset[k]
    if any_reset:
        low = score[0]
        for k in range(1, K):
            if math.isnan(low):
                break
            if math.isnan(score[k]) or score[k] < low:
                low = score[k]
        for k in range(K):
            if was_reset[k]:
                score[k] = low
    best = 0
    for k in range(1, K):
        if math.isnan(score[best]):
            break
        if score[k] > score[best] or math.isnan(score[k]):
            best = k
    return best, any_reset


@njit(**_JIT)
def _choose(K, row, x, P, hx, hP, hll, score, was_reset, gated_k):
    """After a reception: the slot's estimate is its best hypothesis (`_pick`, scores kept);
    (rows gated, reset) of the estimate's filter."""
    if K == 1:
        return gated_k[0], was_reset[0]
    best, any_reset = _pick(K, score, was_reset)
    for k in range(K):
        hll[row, k] = score[k]
    x[row] = hx[row, best]
    P[row] = hP[row, best]
    return gated_k[best], any_reset


@njit(**_JIT)
def _ingest_row(
    pars, own_var, q, centre, K, one_metre, turns, turning,
    x, P, active, last_rx, last_seq, direction_ne, hx, hP, hll,
    drone, row, o_vx, o_vy, o_yaw, o_h, o_n, o_e, o_rate,
    seq, r_vx, r_vy, r_yaw, r_h, r_t, r_rssi, r_rng,
    z, xp, xc, u, Pc, F, A, score, was_reset, gated_k,
):  # fmt: skip
    """One reception of one slot (`reference.ingest`'s work for one row), state updated in place.

    Returns (status, rows gated, reset): status 0 = ignored (duplicate / older), 1 = accepted,
    2 = accepted by a free slot (a new neighbour). `pars`: see `ingest`; the rest is scratch."""
    timeout, init_d, pos_var = pars[L.IN_TIMEOUT], pars[L.IN_INIT_DISTANCE], pars[L.IN_POSITION_VAR]
    diag, gate, memory = pars[L.IN_DIAGONAL], pars[L.IN_GATE], pars[L.IN_MEMORY]
    pn, gamma = pars[L.IN_RSSI_PN], pars[L.IN_RSSI_GAMMA]
    rssi_var, uwb_var = pars[L.IN_RSSI_VAR], pars[L.IN_UWB_VAR]
    d = (seq - last_seq[row]) % SEQ_MODULUS
    if d < 0:
        d += SEQ_MODULUS
    fresh = d > 0 and d < _HALF_SEQ and r_t >= last_rx[row]
    was_active = active[row]
    if was_active and not fresh:
        return 0, 0, False
    z[0], z[1], z[2], z[3] = o_vx, o_vy, r_vx, r_vy
    z[4], z[5], z[6], z[7] = r_yaw, o_yaw, r_h, o_h
    dt = r_t - last_rx[row] if was_active else 0.0
    dt = min(max(dt, 0.0), timeout)
    has_rssi, has_rng = math.isfinite(r_rssi), math.isfinite(r_rng)
    # where a new filter starts (the own flight direction, the measured range)
    dn, de = direction_ne[drone, 0], direction_ne[drone, 1]
    if not one_metre and (math.isnan(dn) or math.isnan(de)):
        dn, de = _towards_centre(centre, o_n, o_e)
    dist = _first_distance(init_d, has_rng, r_rng, has_rssi, r_rssi, pn, gamma, diag)
    for k in range(K):
        if K == 1:
            xs, Ps = x[row], P[row]
        else:
            xs, Ps = hx[row, k], hP[row, k]
        _copy(xs, Ps, xp, Pc)
        if not was_active:
            _start(xp, Pc, z, turns[k], dist, dn, de, o_yaw, one_metre, pos_var, own_var)
        elif turning:
            predict_turning_one(xp, Pc, dt, o_rate, q, F, A)
        else:
            predict_one(xp, Pc, dt, q)
        ll = 0.0
        if K > 1:
            if has_rssi:
                ll += range_loglik_one(xp, Pc, KIND_RSSI, pn, gamma, rssi_var, r_rssi)
            if has_rng:
                ll += range_loglik_one(xp, Pc, KIND_UWB, 0.0, 0.0, uwb_var, r_rng)
        for a in range(L.N_STATE):
            xc[a] = xp[a]
        g = own_rows(xc, xp, Pc, u, z, own_var, math.inf)
        if has_rssi:
            g += range_row(xc, xp, Pc, u, KIND_RSSI, pn, gamma, rssi_var, r_rssi, gate)
        if has_rng:
            g += range_row(xc, xp, Pc, u, KIND_UWB, 0.0, 0.0, uwb_var, r_rng, gate)
        bad = not healthy_one(xc, Pc, 1e4, 1e-6)
        if bad:
            _start(xc, Pc, z, turns[k], dist, dn, de, o_yaw, one_metre, pos_var, own_var)
        _copy(xc, Pc, xs, Ps)
        gated_k[k] = g
        was_reset[k] = bad
        if K > 1:
            if was_active:
                score[k] = hll[row, k] * math.exp(-dt / memory) + ll
            else:
                score[k] = 0.0 + ll
    n_gated, any_reset = _choose(K, row, x, P, hx, hP, hll, score, was_reset, gated_k)
    active[row] = True
    last_rx[row] = r_t
    s_ = seq % SEQ_MODULUS
    last_seq[row] = s_ + SEQ_MODULUS if s_ < 0 else s_
    return 1 if was_active else 2, n_gated, any_reset


@njit(**_JIT)
def _scratch(K):
    """The work arrays of `_ingest_row` (one set per kernel call)."""
    return (
        np.empty(L.N_OWN_MEAS),
        np.empty(L.N_STATE),
        np.empty(L.N_STATE),
        np.empty(L.N_STATE),
        np.empty((L.N_STATE, L.N_STATE)),
        np.empty((L.N_STATE, L.N_STATE)),
        np.empty((L.N_STATE, L.N_STATE)),
        np.empty(K),
        np.empty(K, dtype=np.bool_),
        np.empty(K, dtype=np.int64),
    )


@njit(**_JIT)
def ingest(
    pars, own_var, q, centre, K, one_metre, turns, turning,
    x, P, active, last_rx, last_seq, direction_ne, hx, hP, hll,
    o_vx, o_vy, o_yaw, o_h, o_n, o_e, o_rate,
    received, seq, r_vx, r_vy, r_yaw, r_h, r_t, r_rssi, r_rng,
    accepted, ignored, created, n_gated, reset,
):  # fmt: skip
    """`reference.ingest` for every drone and slot (see there); `pars` holds the scalars named
    `layout.IN_*`. With `turning` the filters predict with
    the own yaw rate `o_rate` (`models.TurningProcessModel`); else `o_rate` is not read."""
    n_slots = active.shape[0] // o_vx.shape[0]
    z, xp, xc, u, Pc, F, A, score, was_reset, gated_k = _scratch(K)
    for row in range(active.shape[0]):
        accepted[row] = created[row] = ignored[row] = reset[row] = False
        n_gated[row] = 0
        if not received[row]:
            continue
        drone = row // n_slots
        rate = o_rate[drone] if turning else 0.0
        status, g, bad = _ingest_row(
            pars, own_var, q, centre, K, one_metre, turns, turning,
            x, P, active, last_rx, last_seq, direction_ne, hx, hP, hll,
            drone, row, o_vx[drone], o_vy[drone], o_yaw[drone], o_h[drone], o_n[drone],
            o_e[drone], rate,
            seq[row], r_vx[row], r_vy[row], r_yaw[row], r_h[row], r_t[row], r_rssi[row],
            r_rng[row], z, xp, xc, u, Pc, F, A, score, was_reset, gated_k,
        )  # fmt: skip
        if status == 0:
            ignored[row] = True
            continue
        accepted[row] = True
        created[row] = status == 2
        n_gated[row] = g
        reset[row] = bad


@njit(**_JIT)
def _inside(vx, vy, ax, ay, cos_axis, sin_axis, cos_h):
    """`cones.inside_each` for one velocity and one active cone."""
    dx, dy = vx - ax, vy - ay
    along = dx * cos_axis + dy * sin_axis
    d2c2 = (dx * dx + dy * dy) * (cos_h * cos_h)
    a2 = along * along
    if cos_h >= 0:
        return along >= 0 and a2 >= d2c2
    return along >= 0 or a2 <= d2c2


@njit(**_JIT)
def _in_union(vx, vy, base, n_slots, use, apex, ca, sa, ch):
    for j in range(n_slots):
        s = base + j
        if use[s] and _inside(vx, vy, apex[s, 0], apex[s, 1], ca[s], sa[s], ch[s]):
            return True
    return False


@njit(**_JIT)
def _unit_or(vx, vy, fx, fy):
    """`task._unit` of one vector: v / |v|, or the fallback (fx, fy) when |v| <= 1e-9."""
    nrm = math.hypot(vx, vy)
    if nrm > 1e-9:
        return vx / max(nrm, 1e-12), vy / max(nrm, 1e-12)
    return fx, fy


@njit(**_JIT)
def _walls_ok(tx, ty, c, s, near, inward):
    """`task._wall_admissible` of one body-frame candidate: it approaches no near border."""
    tn, te = c * tx - s * ty, s * tx + c * ty
    for e in range(near.shape[0]):
        if near[e] and tn * inward[e, 0] + te * inward[e, 1] < 0:
            return False
    return True


@njit(**_JIT)
def _n_inside(vx, vy, base, n_slots, use, apex, ca, sa, ch):
    """How many active cones hold one velocity (`cones.inside_each(...).sum(-1)`)."""
    n = 0
    for j in range(n_slots):
        s = base + j
        if use[s] and _inside(vx, vy, apex[s, 0], apex[s, 1], ca[s], sa[s], ch[s]):
            n += 1
    return n


@njit(**_JIT)
def _turned(speed, c, s, ux, uy):
    """The unit direction (ux, uy) turned by the angle of cos c, sin s, at `speed`."""
    return speed * (c * ux - s * uy), speed * (s * ux + c * uy)


@njit(**_JIT)
def _combined(
    m1, inc, cx, cy, pdn, pde, pn, pe, c, s, cn, sn, base, n_slots, use, apex, ca, sa, ch,
    centre, verts, inward, near, v_nom, d_safe, max_esc, sched, turn_c, turn_s,
):  # fmt: skip
    """`task.decide`'s "combined" branch for one drone: (command x, y, rule, rejections)."""
    if not (m1 or inc or _in_union(cx, cy, base, n_slots, use, apex, ca, sa, ch)):
        return cx, cy, 0, 0
    if m1:
        sn_, se_ = _towards_centre(centre, pn, pe)
    else:
        sn_, se_ = pdn, pde
    bx, by = cn * sn_ - sn * se_, sn * sn_ + cn * se_  # the start direction, body frame
    nrm = math.hypot(bx, by)
    if nrm > 1e-12:
        ux, uy = bx / max(nrm, 1e-12), by / max(nrm, 1e-12)
    else:
        ux, uy = 1.0, 0.0
    for e in range(verts.shape[0]):
        de = (pn - verts[e, 0]) * inward[e, 0] + (pe - verts[e, 1]) * inward[e, 1]
        near[e] = de < d_safe
    s0 = min(v_nom, max_esc)
    m = turn_c.shape[0]
    rej = 0
    for lv in range(sched.shape[0] + 1):  # cone-free and wall-respecting, level-major
        speed = _speed_level(lv, sched, s0, max_esc)
        if speed < 0.0:  # a level not above the desired speed, or above the cap
            continue
        for k in range(m):
            tx, ty = _turned(speed, turn_c[k], turn_s[k], ux, uy)
            if _walls_ok(tx, ty, c, s, near, inward) and not _in_union(
                tx, ty, base, n_slots, use, apex, ca, sa, ch
            ):
                return tx, ty, 1 if m1 else 2, rej
            rej += 1
    # boxed in: the first wall-respecting candidate in the fewest cones (stop if none)
    best = -1
    vx, vy = 0.0, 0.0
    for lv in range(sched.shape[0] + 1):
        speed = _speed_level(lv, sched, s0, max_esc)
        if speed < 0.0:  # a level not above the desired speed, or above the cap
            continue
        for k in range(m):
            tx, ty = _turned(speed, turn_c[k], turn_s[k], ux, uy)
            if _walls_ok(tx, ty, c, s, near, inward):
                n_in = _n_inside(tx, ty, base, n_slots, use, apex, ca, sa, ch)
                if best < 0 or n_in < best:
                    best, vx, vy = n_in, tx, ty
    return vx, vy, 3, rej


@njit(**_JIT)
def _cone(
    s, t_s, timeout, radius, eps, kappa, avoid, x, active, last_rx, margin, apex, ca, sa, ch,
    use, rel_pos, rng_out, axis, alpha,
):  # fmt: skip
    """Slot `s`'s estimate extrapolated to `t_s` and its cone (eq. 8-12, widened by its
    margin), written into the per-slot arrays."""
    age = min(max(t_s - last_rx[s], 0.0), timeout) if active[s] else 0.0
    rvx, rvy = x[s, VX_JRI], x[s, VY_JRI]
    px = x[s, X] + (rvx - x[s, VX_I]) * age
    py = x[s, Y] + (rvy - x[s, VY_I]) * age
    dz = x[s, Z_J] - x[s, Z_I]
    rho = math.sqrt(px**2 + py**2 + dz**2)
    rel_pos[s, 0], rel_pos[s, 1] = px, py
    rng_out[s] = rho
    r = max(rho, 1e-6)
    a = 2.0 * math.atan(max(2.0 * radius + margin[s] + r + eps, 0.0) / (kappa * r))
    alpha[s] = a
    ax = math.atan2(py, px)
    axis[s] = ax
    apex[s, 0], apex[s, 1] = rvx, rvy
    ca[s], sa[s], ch[s] = math.cos(ax), math.sin(ax), math.cos(0.5 * a)
    use[s] = active[s] and avoid


@njit(**_JIT)
def _nearest_wall(pn, pe, vn, ve, verts, inward):
    """The wall rule's input (task.wall_state): the distance to the nearest edge and the
    velocity along its inward normal (negative: approaching it)."""
    best_e = 0
    dmin = (pn - verts[0, 0]) * inward[0, 0] + (pe - verts[0, 1]) * inward[0, 1]
    for e in range(1, verts.shape[0]):
        de = (pn - verts[e, 0]) * inward[e, 0] + (pe - verts[e, 1]) * inward[e, 1]
        if de < dmin:
            dmin, best_e = de, e
    return dmin, vn * inward[best_e, 0] + ve * inward[best_e, 1]


@njit(**_JIT)
def _escape(cx, cy, v_nom, max_esc, sched, turn_c, turn_s, base, n_slots, use, apex, ca, sa, ch):
    """The paper's escape search (M2) from the command (cx, cy): the first candidate outside
    every cone, speed level by level; (command, rule, rejected); stop (FALLBACK) if none."""
    nrm = math.hypot(cx, cy)
    if nrm > 1e-12:
        ux, uy = cx / max(nrm, 1e-12), cy / max(nrm, 1e-12)
    else:
        ux, uy = 1.0, 0.0
    s0 = min(v_nom, max_esc)
    rej = 0
    for lv in range(sched.shape[0] + 1):
        speed = _speed_level(lv, sched, s0, max_esc)
        if speed < 0.0:  # a level not above the desired speed, or above the cap
            continue
        for k in range(turn_c.shape[0]):
            tx, ty = _turned(speed, turn_c[k], turn_s[k], ux, uy)
            if _in_union(tx, ty, base, n_slots, use, apex, ca, sa, ch):
                rej += 1
            else:
                return tx, ty, 2, rej
    return 0.0, 0.0, 3, rej


@njit(**_JIT)
def decide(
    pars, verts, inward, centre, sched, turn_c, turn_s, t_s, combined,
    x, active, last_rx, direction_ne, margin,
    o_vx, o_vy, o_yaw, o_n, o_e,
    cmd, rule, new_dir, n_rej, wall_d, in_cones, rel_pos, rng_out, axis, alpha,
):  # fmt: skip
    """`reference.decide_step` with the "paper" or (`combined`) the "combined" policy for every
    drone; `pars` holds the scalars named `layout.DE_*`; `margin` (per slot, m) widens each
    cone as if the two radii were that much larger (eq. 12: 2r + margin; zeros: the paper's
    cones)."""
    timeout, radius, eps = pars[L.DE_TIMEOUT], pars[L.DE_RADIUS], pars[L.DE_EPSILON]
    kappa, avoid, v_nom = pars[L.DE_KAPPA], pars[L.DE_AVOIDANCE] > 0, pars[L.DE_V_NOMINAL]
    d_safe, limit, max_esc = pars[L.DE_D_SAFE], pars[L.DE_MAX_COMMAND], pars[L.DE_MAX_ESCAPE]
    n_drones = o_vx.shape[0]
    n_slots = active.shape[0] // n_drones
    n_s = active.shape[0]
    apex = np.empty((n_s, 2))
    ca = np.empty(n_s)
    sa = np.empty(n_s)
    ch = np.empty(n_s)
    use = np.empty(n_s, dtype=np.bool_)
    near = np.empty(verts.shape[0], dtype=np.bool_)
    for s in range(n_s):
        _cone(s, t_s, timeout, radius, eps, kappa, avoid, x, active, last_rx, margin, apex, ca,
              sa, ch, use, rel_pos, rng_out, axis, alpha)  # fmt: skip
    for dr in range(n_drones):
        base = dr * n_slots
        yaw, pn, pe = o_yaw[dr], o_n[dr], o_e[dr]
        pdn, pde = direction_ne[dr, 0], direction_ne[dr, 1]
        if math.isnan(pdn) or math.isnan(pde):
            pdn, pde = _towards_centre(centre, pn, pe)
        pdn, pde = _unit_or(pdn, pde, 1.0, 0.0)
        c, s = math.cos(yaw), math.sin(yaw)
        cn, sn = math.cos(-yaw), math.sin(-yaw)
        vbx, vby = o_vx[dr], o_vy[dr]
        vn, ve = c * vbx - s * vby, s * vbx + c * vby
        dmin, rate = _nearest_wall(pn, pe, vn, ve, verts, inward)
        m1 = dmin < d_safe and rate < 0
        wall_d[dr] = dmin
        inc = _in_union(vbx, vby, base, n_slots, use, apex, ca, sa, ch)
        in_cones[dr] = inc
        cx = v_nom * (cn * pdn - sn * pde)
        cy = v_nom * (sn * pdn + cn * pde)
        rl = 0
        rej = 0
        if combined:
            cx, cy, rl, rej = _combined(
                m1, inc, cx, cy, pdn, pde, pn, pe, c, s, cn, sn, base, n_slots, use, apex, ca,
                sa, ch, centre, verts, inward, near, v_nom, d_safe, max_esc, sched, turn_c,
                turn_s,
            )  # fmt: skip
        else:
            if inc and not m1:  # escape search from the previous command at the nominal speed
                cx, cy, rl, rej = _escape(
                    cx, cy, v_nom, max_esc, sched, turn_c, turn_s, base, n_slots, use, apex, ca,
                    sa, ch,
                )  # fmt: skip
            if m1:
                tn, te = _towards_centre(centre, pn, pe)
                cx = v_nom * (cn * tn - sn * te)
                cy = v_nom * (sn * tn + cn * te)
                rl = 1
        n_rej[dr] = rej
        rule[dr] = rl
        dn_, de_ = c * cx - s * cy, s * cx + c * cy  # remembered direction (task._unit)
        new_dir[dr, 0], new_dir[dr, 1] = _unit_or(dn_, de_, pdn, pde)
        speed = math.hypot(cx, cy)
        if speed > limit:
            f = limit / max(speed, 1e-12)
            cx, cy = cx * f, cy * f
        cmd[dr, 0], cmd[dr, 1] = cx, cy


@njit(**_JIT)
def _unpack(cf, opts):
    """`step_one`'s packed constants as their arrays (views of `cf`, by `layout`'s names)."""
    nt, n_sched, m = opts[L.OP_N_TURNS], opts[L.OP_N_SPEEDS], opts[L.OP_N_HEADINGS]
    o = L.CF_TAIL
    return (
        cf[L.CF_INGEST : L.CF_INGEST + L.N_INGEST],
        cf[L.CF_DECIDE : L.CF_DECIDE + L.N_DECIDE],
        cf[L.CF_OWN_VAR : L.CF_OWN_VAR + L.N_OWN_MEAS],
        cf[L.CF_Q : L.CF_Q + L.N_STATE],
        cf[L.CF_CENTRE : L.CF_CENTRE + 2],
        cf[o : o + nt],
        cf[o + nt : o + nt + n_sched],
        cf[o + nt + n_sched : o + nt + n_sched + m],
        cf[o + nt + n_sched + m : o + nt + n_sched + 2 * m],
    )


@njit(**_JIT)
def step_one(
    cf, edges, opts, x, P, active, last_rx, last_seq, direction_ne, hx, hP, hll,
    inp, rec, margin, out_slot, out_f, out_i, out_b,
):  # fmt: skip
    """One single Brain's whole step (`Brain.step` on the kernels): expire, every reception in
    order, decide; the state arrays are updated in place. Few arguments: each costs the call
    a fraction of a microsecond.

    Every index of `cf` (the packed constants), `opts`, `inp` (own state and time), `rec`
    (R, N_RX: the receptions in the order to ingest them: one by one in time order is `Brain`'s
    rounds, as slots do not interact in the ingest) and the outputs `out_slot` (S, N_SLOT_OUT),
    `out_f`, `out_i`, `out_b` (2, S) is named in `layout`; `edges` (2, E, 2) = the arena's
    vertices and inward normals."""
    K, one_metre = opts[L.OP_K], opts[L.OP_ONE_METRE] != 0
    turning, combined = opts[L.OP_TURNING] != 0, opts[L.OP_COMBINED] != 0
    pars, dpars, own_var, q, centre, turns, sched, turn_c, turn_s = _unpack(cf, opts)
    t_s = inp[L.OWN_T]
    timeout = pars[L.IN_TIMEOUT]
    n_s = active.shape[0]
    created, freed = out_b[L.OB_CREATED], out_b[L.OB_FREED]
    for s in range(n_s):  # expire
        created[s] = False
        freed[s] = active[s] and (t_s - last_rx[s]) > timeout
        if freed[s]:
            active[s] = False
    z, xp, xc, u, Pc, F, A, score, was_reset, gated_k = _scratch(K)
    n_acc = n_ign = n_gated = n_reset = 0
    for r in range(rec.shape[0]):
        row = int(rec[r, L.RX_SLOT])
        status, g, bad = _ingest_row(
            pars, own_var, q, centre, K, one_metre, turns, turning,
            x, P, active, last_rx, last_seq, direction_ne, hx, hP, hll,
            0, row, inp[L.OWN_VX], inp[L.OWN_VY], inp[L.OWN_YAW], inp[L.OWN_HEIGHT],
            inp[L.OWN_NORTH], inp[L.OWN_EAST], inp[L.OWN_YAW_RATE],
            np.int64(rec[r, L.RX_SEQ]), rec[r, L.RX_VX], rec[r, L.RX_VY], rec[r, L.RX_YAW],
            rec[r, L.RX_HEIGHT], rec[r, L.RX_TIME], rec[r, L.RX_RSSI], rec[r, L.RX_RANGE],
            z, xp, xc, u, Pc, F, A, score, was_reset, gated_k,
        )  # fmt: skip
        if status == 0:
            n_ign += 1
            continue
        n_acc += 1
        n_gated += g
        n_reset += 1 if bad else 0
        if status == 2:
            created[row] = True
    cmd = np.empty((1, 2))
    rule = np.empty(1, dtype=np.int8)
    n_rej = np.empty(1, dtype=np.int64)
    in_c = np.empty(1, dtype=np.bool_)
    rel_pos = np.empty((n_s, 2))
    rng = np.empty(n_s)
    axis = np.empty(n_s)
    alpha = np.empty(n_s)
    decide(
        dpars, edges[0], edges[1], centre, sched, turn_c, turn_s, t_s, combined,
        x, active, last_rx, direction_ne, margin,
        inp[L.OWN_VX : L.OWN_VX + 1], inp[L.OWN_VY : L.OWN_VY + 1],
        inp[L.OWN_YAW : L.OWN_YAW + 1], inp[L.OWN_NORTH : L.OWN_NORTH + 1],
        inp[L.OWN_EAST : L.OWN_EAST + 1],
        cmd, rule, direction_ne, n_rej, out_f[L.OF_WALL_DISTANCE : L.OF_WALL_DISTANCE + 1], in_c,
        rel_pos, rng, axis, alpha,
    )  # fmt: skip
    for s in range(n_s):
        row = out_slot[s]
        row[L.SL_REL_X], row[L.SL_REL_Y], row[L.SL_RANGE] = rel_pos[s, 0], rel_pos[s, 1], rng[s]
        row[L.SL_BEARING], row[L.SL_ALPHA], row[L.SL_LAST_RX] = axis[s], alpha[s], last_rx[s]
        row[L.SL_VEL_X], row[L.SL_VEL_Y] = x[s, VX_JRI], x[s, VY_JRI]
    out_f[L.OF_CMD_X], out_f[L.OF_CMD_Y] = cmd[0, 0], cmd[0, 1]
    out_i[L.OI_RULE], out_i[L.OI_REJECTED] = rule[0], n_rej[0]
    out_i[L.OI_IN_CONES] = 1 if in_c[0] else 0
    out_i[L.OI_ACCEPTED], out_i[L.OI_IGNORED] = n_acc, n_ign
    out_i[L.OI_GATED], out_i[L.OI_RESET] = n_gated, n_reset
