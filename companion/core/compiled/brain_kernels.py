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

from companion.core.compiled.ekf_kernels import (
    KIND_RSSI,
    KIND_UWB,
    healthy_one,
    own_rows,
    predict_one,
    range_loglik_one,
    range_row,
)
from companion.core.state import PSI_I, PSI_J, VX_I, VX_JRI, VY_I, VY_JRI, Z_I, Z_J, X, Y

SEQ_MODULUS = 2**32
_HALF_SEQ = 2**31
_JIT = {"cache": True, "nogil": True, "error_model": "numpy"}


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
    """`brain._initial_rows` + `ekf.initial_state` for one filter, into x0 (10,), P0 (10, 10)."""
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
    for i in range(10):
        for j in range(10):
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
def ingest(
    pars, own_var, q, centre, K, one_metre, turns,
    x, P, active, last_rx, last_seq, direction_ne, hx, hP, hll,
    o_vx, o_vy, o_yaw, o_h, o_n, o_e,
    received, seq, r_vx, r_vy, r_yaw, r_h, r_t, r_rssi, r_rng,
    accepted, ignored, created, n_gated, reset,
):  # fmt: skip
    """`brain.ingest` for every drone and slot (see there); `pars` holds the scalars:
    [timeout, init distance (NaN: measured), position var, diagonal, gate (inf: none),
    hypothesis memory, RSSI Pn, gamma, var, UWB var]."""
    timeout, init_d, pos_var, diag, gate, memory = (
        pars[0],
        pars[1],
        pars[2],
        pars[3],
        pars[4],
        pars[5],
    )
    pn, gamma, rssi_var, uwb_var = pars[6], pars[7], pars[8], pars[9]
    n_slots = active.shape[0] // o_vx.shape[0]
    z = np.empty(8)
    xp = np.empty(10)
    xc = np.empty(10)
    u = np.empty(10)
    Pc = np.empty((10, 10))
    score = np.empty(K)
    was_reset = np.empty(K, dtype=np.bool_)
    gated_k = np.empty(K, dtype=np.int64)
    for row in range(active.shape[0]):
        accepted[row] = created[row] = ignored[row] = reset[row] = False
        n_gated[row] = 0
        if not received[row]:
            continue
        d = (seq[row] - last_seq[row]) % SEQ_MODULUS
        if d < 0:
            d += SEQ_MODULUS
        fresh = d > 0 and d < _HALF_SEQ and r_t[row] >= last_rx[row]
        was_active = active[row]
        if was_active and not fresh:
            ignored[row] = True
            continue
        accepted[row] = True
        created[row] = not was_active
        drone = row // n_slots
        z[0], z[1], z[2], z[3] = o_vx[drone], o_vy[drone], r_vx[row], r_vy[row]
        z[4], z[5], z[6], z[7] = r_yaw[row], o_yaw[drone], r_h[row], o_h[drone]
        dt = r_t[row] - last_rx[row] if was_active else 0.0
        dt = min(max(dt, 0.0), timeout)
        rssi, rng = r_rssi[row], r_rng[row]
        has_rssi, has_rng = math.isfinite(rssi), math.isfinite(rng)
        # where a new filter starts (the own flight direction, the measured range)
        dn, de = direction_ne[drone, 0], direction_ne[drone, 1]
        if not one_metre and (math.isnan(dn) or math.isnan(de)):
            dn, de = _towards_centre(centre, o_n[drone], o_e[drone])
        if math.isnan(init_d):
            if has_rng:
                dist = rng
            elif has_rssi:
                dist = 10.0 ** ((pn - rssi) / (10.0 * gamma))
            else:
                dist = 1.0
            if math.isnan(dist):
                dist = 1.0
            dist = min(max(dist, 0.1), max(diag, 0.1))
        else:
            dist = init_d
        for k in range(K):
            if K == 1:
                xs, Ps = x[row], P[row]
            else:
                xs, Ps = hx[row, k], hP[row, k]
            for a in range(10):
                xp[a] = xs[a]
                for b in range(10):
                    Pc[a, b] = Ps[a, b]
            if was_active:
                predict_one(xp, Pc, dt, q)
            else:
                _start(xp, Pc, z, turns[k], dist, dn, de, o_yaw[drone], one_metre, pos_var, own_var)
            ll = 0.0
            if K > 1:
                if has_rssi:
                    ll += range_loglik_one(xp, Pc, KIND_RSSI, pn, gamma, rssi_var, rssi)
                if has_rng:
                    ll += range_loglik_one(xp, Pc, KIND_UWB, 0.0, 0.0, uwb_var, rng)
            for a in range(10):
                xc[a] = xp[a]
            g = own_rows(xc, xp, Pc, u, z, own_var, math.inf)
            if has_rssi:
                g += range_row(xc, xp, Pc, u, KIND_RSSI, pn, gamma, rssi_var, rssi, gate)
            if has_rng:
                g += range_row(xc, xp, Pc, u, KIND_UWB, 0.0, 0.0, uwb_var, rng, gate)
            bad = not healthy_one(xc, Pc, 1e4, 1e-6)
            if bad:
                _start(xc, Pc, z, turns[k], dist, dn, de, o_yaw[drone], one_metre, pos_var, own_var)
            for a in range(10):
                xs[a] = xc[a]
                for b in range(10):
                    Ps[a, b] = Pc[a, b]
            gated_k[k] = g
            was_reset[k] = bad
            if K > 1:
                if was_active:
                    score[k] = hll[row, k] * math.exp(-dt / memory) + ll
                else:
                    score[k] = 0.0 + ll
        if K == 1:
            n_gated[row] = gated_k[0]
            reset[row] = was_reset[0]
        else:
            any_reset = False
            for k in range(K):
                any_reset |= was_reset[k]
            if any_reset:
                low = score[0]
                for k in range(1, K):  # numpy's min: NaN wins
                    if math.isnan(low):
                        break
                    if math.isnan(score[k]) or score[k] < low:
                        low = score[k]
                for k in range(K):
                    if was_reset[k]:
                        score[k] = low
            best = 0
            for k in range(1, K):  # numpy's argmax: the first maximum, NaN wins
                if math.isnan(score[best]):
                    break
                if score[k] > score[best] or math.isnan(score[k]):
                    best = k
            for k in range(K):
                hll[row, k] = score[k]
            x[row] = hx[row, best]
            P[row] = hP[row, best]
            n_gated[row] = gated_k[best]
            reset[row] = any_reset
        active[row] = True
        last_rx[row] = r_t[row]
        s_ = seq[row] % SEQ_MODULUS
        last_seq[row] = s_ + SEQ_MODULUS if s_ < 0 else s_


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
def decide_paper(
    pars, verts, inward, centre, sched, turn_c, turn_s, t_s,
    x, active, last_rx, direction_ne,
    o_vx, o_vy, o_yaw, o_n, o_e,
    cmd, rule, new_dir, n_rej, wall_d, in_cones, rel_pos, rng_out, axis, alpha,
):  # fmt: skip
    """`brain.decide_step` with the paper policy for every drone; `pars`: [timeout, radius,
    eps, kappa, avoidance, v_nominal, d_safe, max command speed, max escape speed]."""
    timeout, radius, eps, kappa = pars[0], pars[1], pars[2], pars[3]
    avoid, v_nom, d_safe, limit, max_esc = pars[4] > 0, pars[5], pars[6], pars[7], pars[8]
    n_drones = o_vx.shape[0]
    n_slots = active.shape[0] // n_drones
    n_s = active.shape[0]
    apex = np.empty((n_s, 2))
    ca = np.empty(n_s)
    sa = np.empty(n_s)
    ch = np.empty(n_s)
    use = np.empty(n_s, dtype=np.bool_)
    m = turn_c.shape[0]
    for s in range(n_s):
        age = min(max(t_s - last_rx[s], 0.0), timeout) if active[s] else 0.0
        rvx, rvy = x[s, VX_JRI], x[s, VY_JRI]
        px = x[s, X] + (rvx - x[s, VX_I]) * age
        py = x[s, Y] + (rvy - x[s, VY_I]) * age
        dz = x[s, Z_J] - x[s, Z_I]
        rho = math.sqrt(px**2 + py**2 + dz**2)
        rel_pos[s, 0], rel_pos[s, 1] = px, py
        rng_out[s] = rho
        r = max(rho, 1e-6)
        a = 2.0 * math.atan(max(2.0 * radius + r + eps, 0.0) / (kappa * r))
        alpha[s] = a
        ax = math.atan2(py, px)
        axis[s] = ax
        apex[s, 0], apex[s, 1] = rvx, rvy
        ca[s], sa[s], ch[s] = math.cos(ax), math.sin(ax), math.cos(0.5 * a)
        use[s] = active[s] and avoid
    for dr in range(n_drones):
        base = dr * n_slots
        yaw, pn, pe = o_yaw[dr], o_n[dr], o_e[dr]
        pdn, pde = direction_ne[dr, 0], direction_ne[dr, 1]
        if math.isnan(pdn) or math.isnan(pde):
            pdn, pde = _towards_centre(centre, pn, pe)
        nrm = math.hypot(pdn, pde)  # task._unit
        if nrm > 1e-9:
            pdn, pde = pdn / max(nrm, 1e-12), pde / max(nrm, 1e-12)
        else:
            pdn, pde = 1.0, 0.0
        c, s = math.cos(yaw), math.sin(yaw)
        cn, sn = math.cos(-yaw), math.sin(-yaw)
        vbx, vby = o_vx[dr], o_vy[dr]
        vn, ve = c * vbx - s * vby, s * vbx + c * vby
        # wall rule (task.wall_state): the nearest edge, approached?
        best_e = 0
        dmin = (pn - verts[0, 0]) * inward[0, 0] + (pe - verts[0, 1]) * inward[0, 1]
        for e in range(1, verts.shape[0]):
            de = (pn - verts[e, 0]) * inward[e, 0] + (pe - verts[e, 1]) * inward[e, 1]
            if de < dmin:
                dmin, best_e = de, e
        rate = vn * inward[best_e, 0] + ve * inward[best_e, 1]
        m1 = dmin < d_safe and rate < 0
        wall_d[dr] = dmin
        inc = _in_union(vbx, vby, base, n_slots, use, apex, ca, sa, ch)
        in_cones[dr] = inc
        cx = v_nom * (cn * pdn - sn * pde)
        cy = v_nom * (sn * pdn + cn * pde)
        rl = 0
        rej = 0
        if inc and not m1:
            # escape search from the previous command at the nominal speed
            nrm = math.hypot(cx, cy)
            if nrm > 1e-12:
                ux, uy = cx / max(nrm, 1e-12), cy / max(nrm, 1e-12)
            else:
                ux, uy = 1.0, 0.0
            s0 = min(v_nom, max_esc)
            found = False
            for lv in range(sched.shape[0] + 1):
                if lv == 0:
                    speed = s0
                else:
                    speed = sched[lv - 1]
                    if not (speed > s0 and speed <= max_esc + 1e-12):
                        continue
                for k in range(m):
                    tx = speed * (turn_c[k] * ux - turn_s[k] * uy)
                    ty = speed * (turn_s[k] * ux + turn_c[k] * uy)
                    if _in_union(tx, ty, base, n_slots, use, apex, ca, sa, ch):
                        rej += 1
                    else:
                        found = True
                        cx, cy = tx, ty
                        break
                if found:
                    break
            if found:
                rl = 2
            else:
                rl = 3
                cx, cy = 0.0, 0.0
        if m1:
            tn, te = _towards_centre(centre, pn, pe)
            cx = v_nom * (cn * tn - sn * te)
            cy = v_nom * (sn * tn + cn * te)
            rl = 1
        n_rej[dr] = rej
        rule[dr] = rl
        dn_, de_ = c * cx - s * cy, s * cx + c * cy  # remembered direction (task._unit)
        nrm = math.hypot(dn_, de_)
        if nrm > 1e-9:
            new_dir[dr, 0], new_dir[dr, 1] = dn_ / max(nrm, 1e-12), de_ / max(nrm, 1e-12)
        else:
            new_dir[dr, 0], new_dir[dr, 1] = pdn, pde
        speed = math.hypot(cx, cy)
        if speed > limit:
            f = limit / max(speed, 1e-12)
            cx, cy = cx * f, cy * f
        cmd[dr, 0], cmd[dr, 1] = cx, cy
