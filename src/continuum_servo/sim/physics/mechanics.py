r"""What PyElastica lacks: the inner-wall contact, the tendons, the proximal shaft, one fused step.

Inner-wall contact (per element centre ``X`` in the tube, rod radius ``a``, bore radius
``R_b``; ``c`` the closest centreline point, ``n`` the unit radial direction): with the
penetration ``delta = |X - c|_perp - (R_b - a)``,

.. math::
    F_n = -\max(0,\ k_n \ell \delta + c_n \ell\, \dot\delta)\, n

and stick/slip friction on the rod's surface point ``X + a n``, whose slip velocity is
``v_s = v + \omega \times a n`` (tangential part): an elastic stick displacement
``z <- z + v_s dt`` held at ``|k_t \ell z| <= \mu_w |F_n|`` (slip rescales it), the force
``F_t = -k_t \ell z``, and its twisting torque ``a n \times F_t``.

Tendons (tendon ``i`` at angle ``beta_i`` in the material frame, radius ``r``): it runs
through the points ``p_j = X_k + r(\cos\beta_i d_1 + \sin\beta_i d_2)`` at the element
centres of its route (entering at node 0 in lumen routing) and ends at the tip node, so
its loads are the gradient of its elastic energy in the rod's coordinates. Its segment
tensions obey the capstan law with memory: with ``phi_j`` the turning angle at point ``j``,

.. math::
    T_j \leftarrow \operatorname{clip}\big(T_j,\ T_{j-1} e^{-\mu \varphi_j},\
    T_{j-1} e^{+\mu \varphi_j}\big)

(stick holds the stored tension; slip sets it on the bound), so a monotonic pull gives
``T_0 exp(-mu sum phi)`` and a reversal leaves the distal tension held until the bound
reaches it. The loads on the rod at point ``j`` are ``T_j u_j - T_{j-1} u_{j-1}`` (the
tendon's turn, including the friction's axial part), placed at ``p_j`` with the torque
``(p_j - X_k) x F``. The motor sets the length of the tendon: with the tendon's
compliance ``c'`` per metre,

.. math::
    c' \Big(L_p \bar T_p + \sum_j \ell_j T_j\Big)
    = \sum_j \ell_j + (L_p - \delta_{ax}) + q_m - L_u

(``L_u`` the unstretched length between tip and motor at ``q_m = 0``), solved for the
motor-side tension by Newton's method on the piecewise-linear left side; a viscous part
``c_t d(stretch)/dt`` (the tendon's internal damping) loads the rod but not the memory.
``coil`` routing runs the tendon in a sheath to the base of the bending section (no load
on the shaft; the sheath's wrap still costs tension), ``lumen`` routing along the whole
shaft. The straight proximal shaft outside the model is a spring at the first node:
axial ``k_ax = E A / L_p``, torsional ``k_t = G J / L_p``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from continuum_servo.sim.physics.rod import dynamic_update, internal_loads, kinematic_half_step
from continuum_servo.sim.physics.tube import closest_on_tube

__all__ = ["advance"]

# Scalar parameters, one float array (P_* indices).
P_DT, P_DAMP_V, P_DAMP_W, P_GAP, P_KN, P_CN, P_KT, P_MU_W = 0, 1, 2, 3, 4, 5, 6, 7
P_RADIUS, P_TENDON_R, P_MU_T, P_COMPLIANCE, P_LPROX, P_W0 = 8, 9, 10, 11, 12, 13
P_K_AX, P_K_TW, P_LUMEN, P_FIRST, P_N_IN_TUBE, P_TENSION_CONTROL = 14, 15, 16, 17, 18, 19
P_C_TENDON = 20
N_PARAMS = 21


@numba.njit(cache=True)
def _cross(a0, a1, a2, b0, b1, b2):  # type: ignore[no-untyped-def]
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@numba.njit(cache=True)
def _add_at_element(forces, torques, x, q, k, p0, p1, p2, f0, f1, f2):  # type: ignore[no-untyped-def]
    """Force ``f`` (world) at point ``p`` on element ``k``: halves to its nodes, its torque."""
    forces[0, k] += 0.5 * f0
    forces[1, k] += 0.5 * f1
    forces[2, k] += 0.5 * f2
    forces[0, k + 1] += 0.5 * f0
    forces[1, k + 1] += 0.5 * f1
    forces[2, k + 1] += 0.5 * f2
    r0 = p0 - 0.5 * (x[0, k] + x[0, k + 1])
    r1 = p1 - 0.5 * (x[1, k] + x[1, k + 1])
    r2 = p2 - 0.5 * (x[2, k] + x[2, k + 1])
    t0, t1, t2 = _cross(r0, r1, r2, f0, f1, f2)
    for a in range(3):
        torques[a, k] += q[a, 0, k] * t0 + q[a, 1, k] * t1 + q[a, 2, k] * t2


@numba.njit(cache=True)
def _add_at_node(forces, torques, x, q, node, k, p0, p1, p2, f0, f1, f2):  # type: ignore[no-untyped-def]
    """Force ``f`` at point ``p`` carried by node ``node``, its torque on element ``k``."""
    forces[0, node] += f0
    forces[1, node] += f1
    forces[2, node] += f2
    t0, t1, t2 = _cross(p0 - x[0, node], p1 - x[1, node], p2 - x[2, node], f0, f1, f2)
    for a in range(3):
        torques[a, k] += q[a, 0, k] * t0 + q[a, 1, k] * t1 + q[a, 2, k] * t2


@numba.njit(cache=True)
def wall_contact(x, v, q, w, rest_l, pieces, hints, stick, par, forces, torques, contact):  # type: ignore[no-untyped-def]
    """Inner-wall contact with stick/slip friction for the elements inside the tube."""
    dt = par[P_DT]
    a = par[P_RADIUS]
    xc = np.empty(3)
    for k in range(int(par[P_N_IN_TUBE])):
        for i in range(3):
            xc[i] = 0.5 * (x[i, k] + x[i, k + 1])
        c0, c1, c2, t0, t1, t2 = closest_on_tube(pieces, xc, hints[k] - 1, hints[k] + 2)
        d0, d1, d2 = xc[0] - c0, xc[1] - c1, xc[2] - c2
        along = d0 * t0 + d1 * t1 + d2 * t2
        d0, d1, d2 = d0 - along * t0, d1 - along * t1, d2 - along * t2
        dist = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + 1e-15
        pen = dist - par[P_GAP]
        contact[k] = pen
        if pen <= 0.0:
            stick[0, k] = 0.0
            stick[1, k] = 0.0
            stick[2, k] = 0.0
            continue
        n0, n1, n2 = d0 / dist, d1 / dist, d2 / dist
        vc0 = 0.5 * (v[0, k] + v[0, k + 1])
        vc1 = 0.5 * (v[1, k] + v[1, k + 1])
        vc2 = 0.5 * (v[2, k] + v[2, k + 1])
        ell = rest_l[k]
        fn = max(0.0, par[P_KN] * ell * pen + par[P_CN] * ell * (vc0 * n0 + vc1 * n1 + vc2 * n2))
        # World angular velocity Q^T w; the surface point moves at v + w x (a n).
        w0 = q[0, 0, k] * w[0, k] + q[1, 0, k] * w[1, k] + q[2, 0, k] * w[2, k]
        w1 = q[0, 1, k] * w[0, k] + q[1, 1, k] * w[1, k] + q[2, 1, k] * w[2, k]
        w2 = q[0, 2, k] * w[0, k] + q[1, 2, k] * w[1, k] + q[2, 2, k] * w[2, k]
        s0, s1, s2 = _cross(w0, w1, w2, a * n0, a * n1, a * n2)
        z0 = stick[0, k] + dt * (vc0 + s0)
        z1 = stick[1, k] + dt * (vc1 + s1)
        z2 = stick[2, k] + dt * (vc2 + s2)
        zn_ = z0 * n0 + z1 * n1 + z2 * n2
        z0, z1, z2 = z0 - zn_ * n0, z1 - zn_ * n1, z2 - zn_ * n2
        kt = par[P_KT] * ell
        zn = math.sqrt(z0 * z0 + z1 * z1 + z2 * z2)
        limit = par[P_MU_W] * fn
        if kt * zn > limit:  # slip: the stick spring stays on the friction cone
            sc = limit / (kt * zn)
            z0, z1, z2 = z0 * sc, z1 * sc, z2 * sc
        stick[0, k], stick[1, k], stick[2, k] = z0, z1, z2
        _add_at_element(
            forces,
            torques,
            x,
            q,
            k,
            xc[0] + a * n0,
            xc[1] + a * n1,
            xc[2] + a * n2,
            -fn * n0 - kt * z0,
            -fn * n1 - kt * z1,
            -fn * n2 - kt * z2,
        )


@numba.njit(cache=True)
def _tendon_points(x, q, beta, r, first, lumen, pts):  # type: ignore[no-untyped-def]
    """A tendon's lumen points, ``pts`` (3, M + 1): its entry at node 0 (lumen routing),
    the element centres from ``first`` on, and the termination at the tip node."""
    n = q.shape[2]
    off = 1 if lumen else 0
    m = n - first + off
    cb, sb = r * math.cos(beta), r * math.sin(beta)
    for j in range(m + 1):
        if j < off:
            k = 0
        else:
            k = min(first + j - off, n - 1)
        for i in range(3):
            if j < off:
                base = x[i, 0]
            elif j < m:
                base = 0.5 * (x[i, k] + x[i, k + 1])
            else:
                base = x[i, n]
            pts[i, j] = base + cb * q[0, i, k] + sb * q[1, i, k]


@numba.njit(cache=True)
def _clip(val, lo, hi):  # type: ignore[no-untyped-def]
    return min(max(val, lo), hi)


@numba.njit(cache=True)
def _profile(t_m, old_pre, old_seg, pre_g, pre_len, seg_g, seg_len, par, new_pre, new_seg):  # type: ignore[no-untyped-def]
    """Tensions for a motor-side tension ``t_m`` (memory ``old_*``); elongation and its slope.

    ``*_g`` are the capstan factors ``exp(mu phi)`` of each turn.
    """
    tp, slope = t_m, 1.0
    elong, d_elong = 0.0, 0.0
    for j in range(pre_g.shape[0]):  # the proximal wrap, then the sheath (coil)
        g = pre_g[j]
        lo, hi = tp / g, tp * g
        val = _clip(old_pre[j], lo, hi)
        slope = slope / g if val == lo else (slope * g if val == hi else 0.0)
        new_pre[j] = val
        tp = val
        if j == 0:  # the straight proximal shaft, its tension the mean of its two ends
            elong += par[P_LPROX] * 0.5 * (t_m + tp)
            d_elong += par[P_LPROX] * 0.5 * (1.0 + slope)
        else:
            elong += pre_len[j] * val
            d_elong += pre_len[j] * slope
    for j in range(seg_g.shape[0]):
        g = seg_g[j]
        lo, hi = tp / g, tp * g
        val = _clip(old_seg[j], lo, hi)
        slope = slope / g if val == lo else (slope * g if val == hi else 0.0)
        new_seg[j] = val
        tp = val
        elong += seg_len[j] * val
        d_elong += seg_len[j] * slope
    return par[P_COMPLIANCE] * elong, par[P_COMPLIANCE] * d_elong


@numba.njit(cache=True)
def _turn(a0, a1, a2, b0, b1, b2):  # type: ignore[no-untyped-def]
    """Angle between unit vectors, ``2 atan2(|a - b|, |a + b|)`` (exact near 0 and pi)."""
    d = math.sqrt((a0 - b0) ** 2 + (a1 - b1) ** 2 + (a2 - b2) ** 2)
    s = math.sqrt((a0 + b0) ** 2 + (a1 + b1) ** 2 + (a2 + b2) ** 2)
    return 2.0 * math.atan2(d, s)


@numba.njit(cache=True)
def tendon_workspace(n_elements, first, lumen, n_pre):  # type: ignore[no-untyped-def]
    """Scratch arrays of :func:`tendon_loads` (allocated once per call of :func:`advance`)."""
    m = n_elements - first + (1 if lumen else 0)
    return (
        np.empty((3, m + 1)),
        np.empty((3, m)),
        np.empty(m),
        np.empty(m),
        np.empty(n_pre),
        np.empty(m),
        np.empty(n_pre),
        np.zeros(n_pre),
    )


@numba.njit(cache=True)
def tendon_loads(
    x,
    q,
    rest_l,
    betas,
    t_motor,
    pre_t,
    seg_t,
    free_len,
    q_motor,
    axial_shift,
    par,
    forces,
    torques,
    paths,
    stretch,
    work,
):  # type: ignore[no-untyped-def]
    """Solve each tendon's tensions for its motor position and load the rod; ``paths`` out."""
    first = int(par[P_FIRST])
    n = q.shape[2]
    lumen = par[P_LUMEN] > 0.5
    off = 1 if lumen else 0
    m = n - first + off
    mu = par[P_MU_T]
    n_pre = pre_t.shape[1]
    pts, u, seg_len, seg_g, new_pre, new_seg, pre_g, pre_len = work
    pre_g[0] = math.exp(mu * par[P_W0])
    for j in range(1, n_pre):  # sheath: the shaft's turning between elements (coil only)
        ang = _turn(
            q[2, 0, j - 1], q[2, 1, j - 1], q[2, 2, j - 1], q[2, 0, j], q[2, 1, j], q[2, 2, j]
        )
        pre_g[j] = math.exp(mu * ang)
        pre_len[j] = rest_l[j - 1]
    for i in range(betas.shape[0]):
        _tendon_points(x, q, betas[i], par[P_TENDON_R], first, lumen, pts)
        path = 0.0
        for j in range(m):
            d0 = pts[0, j + 1] - pts[0, j]
            d1 = pts[1, j + 1] - pts[1, j]
            d2 = pts[2, j + 1] - pts[2, j]
            ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + 1e-15
            seg_len[j] = ln
            path += ln
            u[0, j], u[1, j], u[2, j] = d0 / ln, d1 / ln, d2 / ln
            if j == 0:
                ang = _turn(
                    q[2, 0, first], q[2, 1, first], q[2, 2, first], u[0, 0], u[1, 0], u[2, 0]
                )
            else:
                ang = _turn(u[0, j - 1], u[1, j - 1], u[2, j - 1], u[0, j], u[1, j], u[2, j])
            seg_g[j] = math.exp(mu * ang)
        paths[i] = path
        tm = t_motor[i]
        need = q_motor[i] + path + par[P_LPROX] - free_len[i]
        if lumen:
            need -= axial_shift
        # The tendon's internal damping on its stretch rate (damps the tip's axial mode).
        t_visc = par[P_C_TENDON] * (need - stretch[i]) / par[P_DT]
        stretch[i] = need
        if par[P_TENSION_CONTROL] > 0.5:
            t_visc = 0.0
        else:
            for _ in range(2):
                e, de = _profile(
                    tm, pre_t[i], seg_t[i], pre_g, pre_len, seg_g, seg_len, par, new_pre, new_seg
                )
                tm = max(0.0, tm + (need - e) / de)
        _profile(tm, pre_t[i], seg_t[i], pre_g, pre_len, seg_g, seg_len, par, new_pre, new_seg)
        t_motor[i] = tm
        if tm <= 0.0:  # a slack tendon has no stretch to damp
            t_visc = 0.0
        # Element by element: a slice assignment would compile numba's shape-error
        # message formatting (strings), seconds of compile time for nothing.
        for j in range(n_pre):
            pre_t[i, j] = new_pre[j]
        for j in range(m):
            seg_t[i, j] = new_seg[j]
        for j in range(m):  # the loads carry the viscous part, the memory does not
            new_seg[j] = max(0.0, new_seg[j] + t_visc)
        t_in = max(0.0, new_pre[n_pre - 1] + t_visc) if lumen else 0.0  # coil: sheath cancels
        for j in range(m):
            k = first + j - off
            f0 = new_seg[j] * u[0, j]
            f1 = new_seg[j] * u[1, j]
            f2 = new_seg[j] * u[2, j]
            if j > 0:
                f0 -= new_seg[j - 1] * u[0, j - 1]
                f1 -= new_seg[j - 1] * u[1, j - 1]
                f2 -= new_seg[j - 1] * u[2, j - 1]
            else:
                f0 -= t_in * q[2, 0, first]
                f1 -= t_in * q[2, 1, first]
                f2 -= t_in * q[2, 2, first]
            if k < 0:  # the entry, on node 0 (k + 1): the proximal lumen pulls it back
                # (k + 1, not a literal 0: numba would compile a second _add_at_node for it)
                _add_at_node(
                    forces, torques, x, q, k + 1, k + 1, pts[0, j], pts[1, j], pts[2, j], f0, f1, f2
                )
            else:
                _add_at_element(
                    forces, torques, x, q, k, pts[0, j], pts[1, j], pts[2, j], f0, f1, f2
                )
        # The termination: at the tip node, its moment on the last element.
        f0 = -new_seg[m - 1] * u[0, m - 1]
        f1 = -new_seg[m - 1] * u[1, m - 1]
        f2 = -new_seg[m - 1] * u[2, m - 1]
        _add_at_node(forces, torques, x, q, n, n - 1, pts[0, m], pts[1, m], pts[2, m], f0, f1, f2)


@numba.njit(cache=True)
def proximal_spring(x, v, q, w, x0, axis, d1_rest, par, forces, torques):  # type: ignore[no-untyped-def]
    """The straight shaft outside the model: axial and torsional springs at node 0.

    Returns the axial shift ``delta_ax`` (m, toward the handle positive).
    """
    shift = -(
        (x[0, 0] - x0[0]) * axis[0] + (x[1, 0] - x0[1]) * axis[1] + (x[2, 0] - x0[2]) * axis[2]
    )
    for i in range(3):
        forces[i, 0] += par[P_K_AX] * shift * axis[i]
    # Twist of element 0 about the axis: angle of d1 from its rest direction.
    d1 = q[0, :, 0]
    c = d1[0] * d1_rest[0] + d1[1] * d1_rest[1] + d1[2] * d1_rest[2]
    s0, s1, s2 = _cross(d1_rest[0], d1_rest[1], d1_rest[2], d1[0], d1[1], d1[2])
    s = s0 * axis[0] + s1 * axis[1] + s2 * axis[2]
    torques[2, 0] -= par[P_K_TW] * math.atan2(s, c)
    return shift


@numba.njit(cache=True)
def _constrain_base(x, v, q, w, x0, axis):  # type: ignore[no-untyped-def]
    """Node 0 moves along the axis only; element 0 turns about its axis only."""
    along = (x[0, 0] - x0[0]) * axis[0] + (x[1, 0] - x0[1]) * axis[1] + (x[2, 0] - x0[2]) * axis[2]
    va = v[0, 0] * axis[0] + v[1, 0] * axis[1] + v[2, 0] * axis[2]
    for i in range(3):
        x[i, 0] = x0[i] + along * axis[i]
        v[i, 0] = va * axis[i]
    w[0, 0] = 0.0
    w[1, 0] = 0.0


@numba.njit(cache=True)
def advance(state, rod, tube_pieces, hints, betas, par, q_start, q_end, n_steps, free_len):  # type: ignore[no-untyped-def]
    """``n_steps`` fused steps, the motors ramped linearly from ``q_start`` to ``q_end`` (m).

    ``state`` = (x, v, q, w, stick, t_motor, pre_t, seg_t, contact, paths, base, stretch);
    ``rod`` = (rest_l, rest_vl, mass, shear, bend, inertia); ``base`` holds x0, axis,
    d1_rest and the last axial shift.
    """
    x, v, q, w, stick, t_motor, pre_t, seg_t, contact, paths, base, stretch = state
    rest_l, rest_vl, mass, shear, bend, inertia = rod
    dt = par[P_DT]
    n = rest_l.shape[0]
    forces = np.zeros((3, n + 1))
    torques = np.zeros((3, n))
    dil = np.empty(n)
    x0, axis, d1_rest = base[0:3], base[3:6], base[6:9]
    q_now = np.empty_like(q_start)
    work = tendon_workspace(n, int(par[P_FIRST]), par[P_LUMEN] > 0.5, pre_t.shape[1])
    for s in range(n_steps):
        frac = (s + 1.0) / n_steps
        for i in range(q_now.shape[0]):
            q_now[i] = q_start[i] + frac * (q_end[i] - q_start[i])
        kinematic_half_step(x, v, q, w, 0.5 * dt)
        _constrain_base(x, v, q, w, x0, axis)
        forces[:] = 0.0
        torques[:] = 0.0
        internal_loads(x, v, q, w, rest_l, rest_vl, shear, bend, inertia, forces, torques, dil)
        wall_contact(x, v, q, w, rest_l, tube_pieces, hints, stick, par, forces, torques, contact)
        shift = proximal_spring(x, v, q, w, x0, axis, d1_rest, par, forces, torques)
        base[9] = shift
        tendon_loads(
            x,
            q,
            rest_l,
            betas,
            t_motor,
            pre_t,
            seg_t,
            free_len,
            q_now,
            shift,
            par,
            forces,
            torques,
            paths,
            stretch,
            work,
        )
        dynamic_update(v, w, forces, torques, mass, inertia, dil, dt, par[P_DAMP_V], par[P_DAMP_W])
        _constrain_base(x, v, q, w, x0, axis)
        kinematic_half_step(x, v, q, w, 0.5 * dt)
        _constrain_base(x, v, q, w, x0, axis)
