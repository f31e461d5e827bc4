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
centres of its route (entering at node 0 in lumen routing) and ends at the tip node. Each
tendon is a massless elastic chain, motor to tip, of segments ``c`` of length ``l_c``
(the proximal shaft's two halves, the sheath in coil routing, then the rod's segments;
the motor lengthens the first by ``q_m``) with the material coordinate ``a_c`` of the
tendon at point ``c`` (``a_C = 0`` at the termination, ``a_0`` the whole tendon's
material, held by the motor):

.. math::
    T_c = \frac{l_c - a_c + a_{c+1}}{c'\, l_c}, \qquad
    \text{stuck: } T_{c-1} - T_c = k_f (\bar a_c - a_c), \qquad
    \text{slipping: } T_{c-1} = e^{\pm\mu\varphi_c}\, T_c

(``c'`` the compliance per metre, ``k_f = k_s (l_{c-1} + l_c) / 2`` the friction spring
of point ``c``, ``abar_c`` its rest point, ``phi_c`` the turning angle). A stuck point is
within the capstan cone ``T_{c-1} e^{-\mu\varphi} <= T_c <= T_{c-1} e^{\mu\varphi}``; a
slipping one sits on it and drags ``abar_c`` along (friction dissipates).
The step's point states and tensions are its exact solution: the chain is fixed by the
tip's tension, point by point toward the motor (each point's friction returned onto its
cone), and the motor's end is monotone in it, so a scalar Newton solve finds it
(:func:`tendon_chain`). Material is conserved; while stuck the tendon is elastic (its
energy a function of the ``l_c``), so it does no work over a closed cycle. The loads on
the rod at point ``j`` are ``T_j u_j - T_{j-1} u_{j-1}`` (the turn and the friction's
axial part), placed at ``p_j`` with the torque ``(p_j - X_k) x F``: the gradient of the
chain's energy in the rod's coordinates. A viscous part ``c_t d(stretch)/dt`` (the
tendon's internal damping) loads the rod but not the chain.
``coil`` routing runs the tendon in a sheath to the base of the bending section (no load
on the shaft; the sheath's wrap still costs tension), ``lumen`` routing along the whole
shaft. The straight proximal shaft outside the model is a spring at the first node:
axial ``k_ax = E A / L_p``, torsional ``k_t = G J / L_p``.
"""

from __future__ import annotations

import math

import numba
import numpy as np

from continuum_servo.sim.physics.rod import (
    dynamic_update,
    inner_kernel,
    internal_loads,
    kinematic_half_step,
)
from continuum_servo.sim.physics.tube import closest_on_tube

__all__ = ["advance", "chain_size", "tendon_chain", "tendon_step"]

# Scalar parameters, one float array (P_* indices).
P_DT, P_DAMP_V, P_DAMP_W, P_GAP, P_KN, P_CN, P_KT, P_MU_W = 0, 1, 2, 3, 4, 5, 6, 7
P_RADIUS, P_TENDON_R, P_MU_T, P_COMPLIANCE, P_LPROX, P_W0 = 8, 9, 10, 11, 12, 13
P_K_AX, P_K_TW, P_LUMEN, P_FIRST, P_N_IN_TUBE, P_TENSION_CONTROL = 14, 15, 16, 17, 18, 19
P_C_TENDON, P_K_STICK, P_K_SHEATH = 20, 21, 22
N_PARAMS = 23


@inner_kernel
def _cross(a0, a1, a2, b0, b1, b2):  # type: ignore[no-untyped-def]
    return a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0


@inner_kernel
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


@inner_kernel
def _add_at_node(forces, torques, x, q, node, k, p0, p1, p2, f0, f1, f2):  # type: ignore[no-untyped-def]
    """Force ``f`` at point ``p`` carried by node ``node``, its torque on element ``k``."""
    forces[0, node] += f0
    forces[1, node] += f1
    forces[2, node] += f2
    t0, t1, t2 = _cross(p0 - x[0, node], p1 - x[1, node], p2 - x[2, node], f0, f1, f2)
    for a in range(3):
        torques[a, k] += q[a, 0, k] * t0 + q[a, 1, k] * t1 + q[a, 2, k] * t2


@inner_kernel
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


@inner_kernel
def _tendon_points(x, q, beta, r, first, pts):  # type: ignore[no-untyped-def]
    """A tendon's lumen points, ``pts`` (3, M + 1): its entry at node ``first`` (node 0 in
    lumen routing, the section's base in coil routing, where the sheath ends), the element
    centres from ``first`` on, and the termination at the tip node."""
    n = q.shape[2]
    m = n - first + 1
    cb, sb = r * math.cos(beta), r * math.sin(beta)
    for j in range(m + 1):
        k = first if j == 0 else min(first + j - 1, n - 1)
        for i in range(3):
            if j == 0:
                base = x[i, first]
            elif j < m:
                base = 0.5 * (x[i, k] + x[i, k + 1])
            else:
                base = x[i, n]
            pts[i, j] = base + cb * q[0, i, k] + sb * q[1, i, k]


@inner_kernel
def _turn(a0, a1, a2, b0, b1, b2):  # type: ignore[no-untyped-def]
    """Angle between unit vectors, ``2 atan2(|a - b|, |a + b|)`` (exact near 0 and pi)."""
    d = math.sqrt((a0 - b0) ** 2 + (a1 - b1) ** 2 + (a2 - b2) ** 2)
    s = math.sqrt((a0 + b0) ** 2 + (a1 + b1) ** 2 + (a2 + b2) ** 2)
    return 2.0 * math.atan2(d, s)


def chain_size(n_elements: int, first: int) -> tuple[int, int, int]:
    """``(n_pre, m, C)``: proximal tension slots, rod segments, and chain segments.

    A tendon's chain, motor to tip: the motor's half of the proximal shaft, its distal
    half (after the residual wrap; in coil routing with the sheath along the shaft's
    ``first`` elements, whose wrap acts at the sheath's end), then the ``m`` segments
    between its lumen points in the rod.
    """
    n_pre = 1
    m = n_elements - first + 1
    return n_pre, m, 1 + n_pre + m


@numba.njit(cache=True)
def tendon_workspace(n_tendons, n_elements, first, n_pre):  # type: ignore[no-untyped-def]
    """Scratch arrays of :func:`tendon_step` (allocated once per call of :func:`advance`)."""
    m = n_elements - first + 1
    c_n = 1 + n_pre + m
    return (
        np.empty((3, m + 1)),  # lumen points
        np.empty((3, m)),  # segment directions
        np.empty(c_n),  # chain segment lengths
        np.ones(c_n),  # capstan factors at the point before each segment
        np.empty(c_n),  # tensions (signed)
        np.empty(m),  # a tension buffer
        np.empty(c_n),  # material coordinates a_c
        np.empty((n_tendons, 3, n_elements + 1)),  # nodal loads of a unit tension
        np.empty((n_tendons, 3, n_elements)),  # their torques
        np.empty(n_tendons),  # stretch rates (NaN: no damper)
    )


@inner_kernel
def _tendon_geometry(x, q, rest_l, beta, q_m, shift, par, n_pre, pts, u, lam, g):  # type: ignore[no-untyped-def]
    """One tendon's points, directions, chain lengths and capstan factors; its rod path."""
    first = int(par[P_FIRST])
    lumen = par[P_LUMEN] > 0.5
    mu = par[P_MU_T]
    m = u.shape[1]
    _tendon_points(x, q, beta, par[P_TENDON_R], first, pts)
    half = 0.5 * par[P_LPROX]
    lam[0] = half + q_m  # the motor reels the tendon in: its path grows by q_m
    lam[1] = half - shift if lumen else half
    g[1] = math.exp(mu * par[P_W0])
    wrap = 0.0
    for j in range(1, first + 1):  # coil: the sheath along the shaft, one segment
        wrap += _turn(
            q[2, 0, j - 1], q[2, 1, j - 1], q[2, 2, j - 1], q[2, 0, j], q[2, 1, j], q[2, 2, j]
        )
        lam[1] += rest_l[j - 1]
    path = 0.0
    for j in range(m):
        d0 = pts[0, j + 1] - pts[0, j]
        d1 = pts[1, j + 1] - pts[1, j]
        d2 = pts[2, j + 1] - pts[2, j]
        ln = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2) + 1e-15
        lam[1 + n_pre + j] = ln
        path += ln
        u[0, j], u[1, j], u[2, j] = d0 / ln, d1 / ln, d2 / ln
        if j == 0:  # the entry (lumen) or the sheath's end (coil), with the sheath's wrap
            ang = wrap + _turn(
                q[2, 0, first], q[2, 1, first], q[2, 2, first], u[0, 0], u[1, 0], u[2, 0]
            )
        else:
            ang = _turn(u[0, j - 1], u[1, j - 1], u[2, j - 1], u[0, j], u[1, j], u[2, j])
        g[1 + n_pre + j] = math.exp(mu * ang)
    return path


@inner_kernel
def _load_tendon(x, q, pts, u, tens, t_in, par, forces, torques):  # type: ignore[no-untyped-def]
    """Loads of one tendon with rod-segment tensions ``tens`` (m,) and entry tension ``t_in``.

    At point ``j``: ``T_j u_j - T_{j-1} u_{j-1}`` (at the entry, on node ``first``:
    ``T_0 u_0 - t_in d3``), the gradient of the tendon's elastic energy in the rod's
    coordinates.
    """
    first = int(par[P_FIRST])
    n = q.shape[2]
    m = u.shape[1]
    for j in range(m):
        k = first + j - 1
        f0 = tens[j] * u[0, j]
        f1 = tens[j] * u[1, j]
        f2 = tens[j] * u[2, j]
        if j > 0:
            f0 -= tens[j - 1] * u[0, j - 1]
            f1 -= tens[j - 1] * u[1, j - 1]
            f2 -= tens[j - 1] * u[2, j - 1]
        else:
            f0 -= t_in * q[2, 0, first]
            f1 -= t_in * q[2, 1, first]
            f2 -= t_in * q[2, 2, first]
        if j == 0:  # the entry, on node `first` (lumen: the proximal lumen pulls it back;
            # coil: the sheath's end abuts the section's base there and takes the sheath's side)
            _add_at_node(
                forces, torques, x, q, first, first, pts[0, j], pts[1, j], pts[2, j], f0, f1, f2
            )
        else:
            _add_at_element(forces, torques, x, q, k, pts[0, j], pts[1, j], pts[2, j], f0, f1, f2)
    # The termination: at the tip node, its moment on the last element.
    f0 = -tens[m - 1] * u[0, m - 1]
    f1 = -tens[m - 1] * u[1, m - 1]
    f2 = -tens[m - 1] * u[2, m - 1]
    _add_at_node(forces, torques, x, q, n, n - 1, pts[0, m], pts[1, m], pts[2, m], f0, f1, f2)


STICK, SLIP_IN, SLIP_OUT = 0.0, 1.0, -1.0  # a point's state (SLIP_IN: toward the motor)


@inner_kernel
def _chain_sweep(lam, g, kf, anchor, comp, t_tip, t, a, state):  # type: ignore[no-untyped-def]
    """The chain from the tip to the motor for a tip tension ``t_tip >= 0``: ``t``, ``a``, states.

    Segment ``c`` at tension ``T_c`` holds ``a_c - a_{c+1} = l_c (1 - c' T_c)`` of
    material. At point ``c`` the friction spring's trial tension ``T_c + k_f (abar_c -
    a_c)`` is returned onto the capstan cone ``[T_c / g, g T_c]``: inside it the point
    sticks; above it, it slips toward the motor; below, away from it. Every ``T_c`` is
    then nondecreasing and every ``a_c`` decreasing in ``t_tip``, piecewise linearly.
    Returns ``(a_0, T_0, da_0 / dt_tip, dT_0 / dt_tip, changed)``, ``changed`` the number
    of points whose state differs from ``state``'s (which it overwrites).
    """
    c_n = lam.shape[0]
    tc, dtc = t_tip, 1.0
    an, dan = 0.0, 0.0
    changed = 0
    for c in range(c_n - 1, 0, -1):
        cl = comp * lam[c]
        an += lam[c] - tc * cl
        dan -= dtc * cl
        t[c] = tc
        a[c] = an
        tr = tc + kf[c] * (anchor[c] - an)
        dtr = dtc - kf[c] * dan
        gc = g[c]
        now = STICK
        if tr > tc * gc:
            tr, dtr, now = tc * gc, dtc * gc, SLIP_IN
        elif tr < tc / gc:
            tr, dtr, now = tc / gc, dtc / gc, SLIP_OUT
        if state[c] != now:
            changed += 1
            state[c] = now
        tc, dtc = tr, dtr
    cl = comp * lam[0]
    an += lam[0] - tc * cl
    dan -= dtc * cl
    t[0] = tc
    a[0] = an
    return an, tc, dan, dtc, changed


@numba.njit(cache=True)
def tendon_chain(lam, g, kf, anchor, mode, slack, t_fixed, t_guess, par, a, t):  # type: ignore[no-untyped-def]
    """One tendon's tensions ``t`` (C,), the step's exact stick/slip solution (docs/physics.md).

    ``anchor[0]`` is the material length from the tip to the motor (m, fixed while the
    motor holds position), ``anchor[c]`` the rest point of friction spring ``c`` in the
    material coordinate; ``mode`` and ``slack`` each point's and segment's state (out).
    The chain is one-dimensional: the tip's tension fixes it, point by point toward the
    motor (:func:`_chain_sweep`, each point's friction returned onto its capstan cone),
    and the motor's end ``a_0`` (under tension control, ``T_0``) is monotone and
    piecewise linear in it. So the step's solution is the root of one scalar function:
    Newton's method from ``t_guess`` (the last step's tip tension), exact once a step
    stays on one linear piece, kept in a bracket (across one kink: the root of the piece
    it lies on; else bisection). Stuck points keep their anchors (the tendon is elastic
    there), slipping ones drag theirs onto the cone (friction dissipates). A tendon with
    at least its path's length of material (or ``t_fixed <= 0``) is slack: no tension,
    every point stuck where its material is. Returns the number of sweeps (0: slack).
    """
    c_n = lam.shape[0]
    comp = par[P_COMPLIANCE]
    mode[0] = STICK  # the motor's end: no point
    if t_fixed >= 0.0:
        f_zero = -t_fixed
    else:
        f_zero = anchor[0]
        for c in range(c_n):
            f_zero -= lam[c]  # material less the path: the residual at no tension
    if f_zero >= 0.0:  # slack: every segment at (or below) its rest length
        for c in range(c_n):
            t[c] = 0.0
            a[c] = anchor[c]
            mode[c] = STICK
            slack[c] = 1.0
        if t_fixed >= 0.0:
            a[0] = lam[0] + a[1]
            anchor[0] = a[0]
        return 0
    # Accepted: a Newton correction of 1e-12 N at the tip, or a residual of a few units
    # in the last place of a_0 (or T_0), below which the sweep's rounding decides (points
    # held on their cones put many kinks within 1e-11 N of the root); or a bracket that
    # narrow.
    tol = 1e-12
    tol_f = 1e-15 * (t_fixed if t_fixed >= 0.0 else anchor[0])
    x = max(0.0, t_guess)
    x_lo, f_lo, s_lo = 0.0, f_zero, 0.0  # s_lo = 0: the slope there not yet known
    x_hi, f_hi, s_hi = math.inf, 0.0, 0.0
    for c in range(1, c_n):
        mode[c] = math.nan  # unknown: every state counts as changed on the first sweep
    newton = False
    sweeps = 0
    for _ in range(200):
        a0, t0, da0, dt0, changed = _chain_sweep(lam, g, kf, anchor, comp, x, t, a, mode)
        sweeps += 1
        if t_fixed >= 0.0:
            f, slope = t0 - t_fixed, dt0
        else:
            f, slope = anchor[0] - a0, -da0
        if abs(f) <= tol * slope + tol_f or (newton and changed == 0):
            break
        if f > 0.0:
            x_hi, f_hi, s_hi = x, f, slope
        else:
            x_lo, f_lo, s_lo = x, f, slope
        if x_hi - x_lo <= tol:
            break
        nxt = x - f / slope
        newton = True
        if x_hi < math.inf and s_lo > 0.0 and s_lo != s_hi:
            # Two linear pieces meeting at a kink: the root is on the one that crosses 0.
            kink = (f_hi - f_lo + s_lo * x_lo - s_hi * x_hi) / (s_lo - s_hi)
            nxt = x_lo - f_lo / s_lo
            if nxt > kink:
                nxt = x_hi - f_hi / s_hi
            newton = False
        if not (x_lo < nxt < x_hi):
            nxt = 0.5 * (x_lo + x_hi)
            newton = False
        if nxt == x:
            break
        x = nxt
    for c in range(1, c_n):
        if mode[c] != STICK:  # the anchor dragged on the cone, in the slip's direction
            anchor[c] = a[c] + (t[c - 1] - t[c]) / kf[c]
    for c in range(c_n):
        slack[c] = 0.0
    if t_fixed >= 0.0:
        anchor[0] = a[0]
    return sweeps


@numba.njit(cache=True)
def tendon_step(x, q, rest_l, mass, betas, q_motor, shift, par, forces, torques, tens, paths, work):  # type: ignore[no-untyped-def]
    """The tendons' tensions this step and their loads on the rod (docs/physics.md).

    ``tens`` = (t_motor, pre_t, seg_t, stretch, anchor, mode, slack): the tensions by
    part (out), the total stretch (the damper's memory), and each tendon's chain state
    (:func:`tendon_chain`). Called last before the velocity update: ``forces`` then holds
    every other load, which the tendons' damper needs (:func:`_tendon_damping`).
    """
    t_motor, pre_t, seg_t, stretch, anchor, mode, slack = tens
    pts, u, lam, g, t, buf, a, unit_f, unit_t, rate = work
    n_pre = pre_t.shape[1]
    m = u.shape[1]
    c_n = lam.shape[0]
    lumen = par[P_LUMEN] > 0.5
    control = par[P_TENSION_CONTROL] > 0.5
    kf = np.empty(c_n)
    for i in range(betas.shape[0]):
        paths[i] = _tendon_geometry(
            x, q, rest_l, betas[i], q_motor[i], shift, par, n_pre, pts, u, lam, g
        )
        # Friction springs: k_s times the point's share of lumen, in the rod only where
        # the point is the rod's (the entry, the sheath's end: half the first segment).
        kf[1] = par[P_K_STICK] * 0.5 * (lam[0] + lam[1])
        kf[2] = par[P_K_STICK] * 0.5 * lam[2]
        if not lumen:  # coil: the sheath's end spring ([physics] sheath_stick_n_per_m)
            kf[2] = par[P_K_SHEATH]
        for c in range(3, c_n):
            kf[c] = par[P_K_STICK] * 0.5 * (lam[c - 1] + lam[c])
        t_fixed = t_motor[i] if control else -1.0
        t_tip = seg_t[i, m - 1]  # the last step's: the solve's start
        tendon_chain(lam, g, kf, anchor[i], mode[i], slack[i], t_fixed, t_tip, par, a, t)
        # The stretch rate over the last step, the damper's (it loads the rod, never the
        # tendon's state); none under tension control or for a slack tendon.
        need = q_motor[i] + paths[i] + par[P_LPROX] - (shift if lumen else 0.0)
        rate[i] = (need - stretch[i]) / par[P_DT]
        stretch[i] = need
        t_motor[i] = max(0.0, t[0])
        # Element by element: a slice assignment would compile numba's shape-error
        # message formatting (strings), seconds of compile time for nothing.
        for j in range(n_pre):
            pre_t[i, j] = max(0.0, t[1 + j])
        for j in range(m):
            seg_t[i, j] = max(0.0, t[1 + n_pre + j])
        t_in = pre_t[i, n_pre - 1] if lumen else 0.0  # coil: the sheath takes its side
        _load_tendon(x, q, pts, u, seg_t[i], t_in, par, forces, torques)
        # The loads of a unit tension added along the whole tendon (the damper's pattern).
        for j in range(m):
            buf[j] = 1.0
        unit_f[i] = 0.0
        unit_t[i] = 0.0
        _load_tendon(x, q, pts, u, buf, 1.0 if lumen else 0.0, par, unit_f[i], unit_t[i])
        if control or t_motor[i] <= 0.0:
            rate[i] = math.nan  # marks the tendon without a damper
    _tendon_damping(seg_t, pre_t, lumen, mass, par, forces, torques, unit_f, unit_t, rate)


@inner_kernel
def _tendon_damping(seg_t, pre_t, lumen, mass, par, forces, torques, unit_f, unit_t, rate):  # type: ignore[no-untyped-def]
    r"""The tendons' internal damping, a uniform tension ``t_i = c_t \dot s_i`` per tendon.

    Its rate is taken at the velocities *after* this step's update (backward Euler in the
    damper): with ``P_i`` the nodal loads of a unit tension along tendon ``i`` (so
    ``\dot s_i = -P_i \cdot v``), ``v^+ = v + dt M^{-1}(F + \sum_j t_j P_j)`` gives

    .. math:: (I + c_t\, dt\, G)\, t = c_t (\dot s^{-} - dt\, P M^{-1} F), \qquad
              G_{ij} = P_i \cdot M^{-1} P_j

    (``\dot s^-`` the stretch rate over the last step, ``F`` every other load). An
    explicit damper on the section's light nodes (the sheath's end in coil routing) is
    unstable at this step (``omega dt`` about 1.9 for their axial mode); this one is not.
    The rotations' share of the rate stays explicit (rotational inertia x100). Each
    tension is then held where no segment of its tendon would go into compression.
    """
    n_t = rate.shape[0]
    cdt = par[P_C_TENDON] * par[P_DT]
    mat = np.zeros((n_t, n_t))
    rhs = np.zeros(n_t)
    n_nodes = mass.shape[0]
    for i in range(n_t):
        if math.isnan(rate[i]):
            mat[i, i] = 1.0
            continue
        acc = 0.0
        for k in range(n_nodes):
            for d in range(3):
                acc += unit_f[i, d, k] * forces[d, k] / mass[k]
        rhs[i] = par[P_C_TENDON] * (rate[i] - par[P_DT] * acc)
        for j in range(n_t):
            if math.isnan(rate[j]):
                continue
            gij = 0.0
            for k in range(n_nodes):
                for d in range(3):
                    gij += unit_f[i, d, k] * unit_f[j, d, k] / mass[k]
            mat[i, j] = cdt * gij + (1.0 if i == j else 0.0)
    for c in range(n_t):  # Gauss elimination (symmetric positive definite: no pivoting)
        for r in range(c + 1, n_t):
            w = mat[r, c] / mat[c, c]
            for cc in range(c, n_t):
                mat[r, cc] -= w * mat[c, cc]
            rhs[r] -= w * rhs[c]
    for c in range(n_t - 1, -1, -1):
        acc = rhs[c]
        for cc in range(c + 1, n_t):
            acc -= mat[c, cc] * rhs[cc]
        rhs[c] = acc / mat[c, c]
    for i in range(n_t):
        if math.isnan(rate[i]):
            continue
        low = pre_t[i, pre_t.shape[1] - 1] if lumen else math.inf
        for j in range(seg_t.shape[1]):
            low = min(low, seg_t[i, j])
        t_i = max(rhs[i], -low)
        for k in range(n_nodes):
            for d in range(3):
                forces[d, k] += t_i * unit_f[i, d, k]
        for k in range(unit_t.shape[2]):
            for d in range(3):
                torques[d, k] += t_i * unit_t[i, d, k]


@inner_kernel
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


@inner_kernel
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
def advance(state, rod, tube_pieces, hints, betas, par, q_path, n_steps):  # type: ignore[no-untyped-def]
    """``len(q_path) - 1`` motor sub-steps of ``n_steps`` fused steps each, in one call.

    In sub-step ``k`` the motors are ramped linearly from ``q_path[k]`` to
    ``q_path[k + 1]`` (m; ``q_path`` shape (K + 1, n)). ``state`` = (x, v, q, w, stick,
    t_motor, pre_t, seg_t, contact, paths, base, stretch, anchor, mode, slack); ``rod`` =
    (rest_l, rest_vl, mass, shear, bend, inertia); ``base`` holds x0, axis, d1_rest and
    the last axial shift.
    """
    x, v, q, w, stick, t_motor, pre_t, seg_t, contact, paths, base, stretch, anchor, mode, slack = (
        state
    )
    rest_l, rest_vl, mass, shear, bend, inertia = rod
    dt = par[P_DT]
    n = rest_l.shape[0]
    forces = np.zeros((3, n + 1))
    torques = np.zeros((3, n))
    dil = np.empty(n)
    x0, axis, d1_rest = base[0:3], base[3:6], base[6:9]
    n_t = q_path.shape[1]
    q_now = np.empty(n_t)
    n_pre = pre_t.shape[1]
    work = tendon_workspace(betas.shape[0], n, int(par[P_FIRST]), n_pre)
    tens = (t_motor, pre_t, seg_t, stretch, anchor, mode, slack)
    for k in range(q_path.shape[0] - 1):
        for s in range(n_steps):
            frac = (s + 1.0) / n_steps
            for i in range(n_t):
                q_now[i] = q_path[k, i] + frac * (q_path[k + 1, i] - q_path[k, i])
            kinematic_half_step(x, v, q, w, 0.5 * dt)
            _constrain_base(x, v, q, w, x0, axis)
            forces[:] = 0.0
            torques[:] = 0.0
            internal_loads(x, v, q, w, rest_l, rest_vl, shear, bend, inertia, forces, torques, dil)
            wall_contact(
                x, v, q, w, rest_l, tube_pieces, hints, stick, par, forces, torques, contact
            )
            shift = proximal_spring(x, v, q, w, x0, axis, d1_rest, par, forces, torques)
            base[9] = shift
            tendon_step(
                x, q, rest_l, mass, betas, q_now, shift, par, forces, torques, tens, paths, work
            )
            dynamic_update(
                v, w, forces, torques, mass, inertia, dil, dt, par[P_DAMP_V], par[P_DAMP_W]
            )
            _constrain_base(x, v, q, w, x0, axis)
            kinematic_half_step(x, v, q, w, 0.5 * dt)
            _constrain_base(x, v, q, w, x0, axis)
