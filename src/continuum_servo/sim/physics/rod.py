r"""A Cosserat rod in one fused numba step: PyElastica's discretization, without its overhead.

The internal loads are those of PyElastica 1.0's ``CosseratRod`` (Gazzola et al. 2018,
"Forward and inverse problems in the mechanics of soft filaments", eqs. 3.3-3.10), for a
rod of ``N`` elements on ``N + 1`` nodes with directors ``Q_k`` (rows ``d1, d2, d3``):

.. math::
    \sigma_k = e_k Q_k t_k - d_3, \quad n_k = S_k \sigma_k, \quad
    f_j = \Delta^h\!\big(Q_k^\top n_k / e_k\big),

    \kappa_k = -\frac{\log(Q_{k+1} Q_k^\top)^\vee}{\hat D_k}, \quad \tau_k = B_k \kappa_k,

    c_k = \Delta^h\!\Big(\frac{\tau}{\mathcal E^3}\Big)
        + \mathcal A^h\!\Big(\frac{\kappa \times \tau}{\mathcal E^3}\hat D\Big)
        + (Q_k t_k \times n_k)\,\hat l_k
        + \frac{J_k \omega_k}{e_k} \times \omega_k
        + \frac{J_k \omega_k}{e_k^2}\dot e_k

(``Delta^h`` the nodal difference, ``A^h`` the trapezoidal average, ``e`` and ``E`` the
element and Voronoi dilatations). :func:`step` integrates them with PyElastica's
``PositionVerlet`` and its ``AnalyticalLinearDamper``
(``v <- v exp(-nu dt)``, ``omega <- omega exp(-nu_r dt)^e``). ``tests/test_physics.py``
checks the step against PyElastica's own on the same graded rod (stored by
``benchmarks/pyelastica_reference.py``).

numba's on-disk cache keys each kernel by its own file only, and
:func:`~continuum_servo.sim.physics.mechanics.advance` compiles these kernels into itself:
after editing this file, clear ``__pycache__/*.nbi`` (or touch ``mechanics.py``).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numpy.typing import NDArray

__all__ = ["RodArrays", "inner_kernel", "internal_loads", "kinematic_half_step", "rod_arrays"]

inner_kernel = numba.njit(cache=True, no_cpython_wrapper=True, no_cfunc_wrapper=True)
"""The decorator of a kernel that only other kernels call: ``numba.njit(cache=True)``
without the wrappers that let Python call it (the compiled code it runs is the same). On a
fresh clone each wrapper costs its share of the kernels' compile (docs/physics.md,
"Compile time")."""


class RodArrays:
    """Rest geometry and material of a graded straight rod (SI units).

    Parameters
    ----------
    rest_lengths_m : ndarray, shape (N,)
        Element rest lengths.
    youngs_pa, shear_pa : ndarray, shape (N,)
        Per-element moduli (bending and stretch use ``E``, shear and twist ``G``).
    radius_m, density_kg_m3 : float
    inertia_scale : float
        Factor on the rotational inertia (a larger stable step; docs/physics.md).
    axial_scale : ndarray, shape (N,)
        Factor on each element's shear and stretch stiffness (1 in the bending section).
    torsion_scale : ndarray, shape (N,)
        Factor on each element's torsional stiffness ``G J`` (a braided shaft).
    """

    def __init__(
        self,
        rest_lengths_m: NDArray[np.float64],
        youngs_pa: NDArray[np.float64],
        shear_pa: NDArray[np.float64],
        *,
        radius_m: float,
        density_kg_m3: float,
        inertia_scale: float,
        axial_scale: NDArray[np.float64],
        torsion_scale: NDArray[np.float64],
    ) -> None:
        n = rest_lengths_m.shape[0]
        area = math.pi * radius_m**2
        i_area = math.pi * radius_m**4 / 4.0
        self.n_elements = n
        self.radius_m = radius_m
        self.rest_lengths = rest_lengths_m.astype(np.float64)
        self.rest_voronoi = 0.5 * (self.rest_lengths[1:] + self.rest_lengths[:-1])
        element_mass = density_kg_m3 * area * self.rest_lengths
        self.mass = np.zeros(n + 1)
        self.mass[:-1] += 0.5 * element_mass
        self.mass[1:] += 0.5 * element_mass
        # Mass second moment per element (PyElastica: rho I l), scaled.
        j = density_kg_m3 * self.rest_lengths * inertia_scale
        self.inertia = np.stack([j * i_area, j * i_area, j * 2.0 * i_area])
        alpha_c = 27.0 / 28.0  # PyElastica's shear correction for a circular section
        self.shear = np.stack(
            [
                alpha_c * shear_pa * area * axial_scale,
                alpha_c * shear_pa * area * axial_scale,
                youngs_pa * area * axial_scale,
            ]
        )
        bend_el = np.stack(
            [youngs_pa * i_area, youngs_pa * i_area, shear_pa * 2.0 * i_area * torsion_scale]
        )
        # Voronoi stiffness: length-weighted average of the two elements (as PyElastica).
        lw = self.rest_lengths
        self.bend = (bend_el[:, 1:] * lw[1:] + bend_el[:, :-1] * lw[:-1]) / (lw[1:] + lw[:-1])


def rod_arrays(**kwargs: object) -> RodArrays:
    """Shorthand for :class:`RodArrays` (keyword arguments as its constructor)."""
    return RodArrays(**kwargs)  # type: ignore[arg-type]


@numba.njit(cache=True)
def kinematic_half_step(
    x: NDArray[np.float64],
    v: NDArray[np.float64],
    q: NDArray[np.float64],
    w: NDArray[np.float64],
    h: float,
) -> None:
    """``x += h v``; ``Q_k <- exp(-h [omega_k]) Q_k`` (Rodrigues, as PyElastica)."""
    for i in range(3):
        for k in range(x.shape[1]):
            x[i, k] += h * v[i, k]
    for k in range(q.shape[2]):
        v0, v1, v2 = w[0, k], w[1, k], w[2, k]
        theta = math.sqrt(v0 * v0 + v1 * v1 + v2 * v2)
        v0 /= theta + 1e-14
        v1 /= theta + 1e-14
        v2 /= theta + 1e-14
        theta *= h
        s = math.sin(theta)
        c = 1.0 - math.cos(theta)
        r00 = 1.0 - c * (v1 * v1 + v2 * v2)
        r11 = 1.0 - c * (v0 * v0 + v2 * v2)
        r22 = 1.0 - c * (v0 * v0 + v1 * v1)
        r01 = s * v2 + c * v0 * v1
        r10 = -s * v2 + c * v0 * v1
        r02 = -s * v1 + c * v0 * v2
        r20 = s * v1 + c * v0 * v2
        r12 = s * v0 + c * v1 * v2
        r21 = -s * v0 + c * v1 * v2
        for b in range(3):
            o0, o1, o2 = q[0, b, k], q[1, b, k], q[2, b, k]
            q[0, b, k] = r00 * o0 + r01 * o1 + r02 * o2
            q[1, b, k] = r10 * o0 + r11 * o1 + r12 * o2
            q[2, b, k] = r20 * o0 + r21 * o1 + r22 * o2


@numba.njit(cache=True)
def internal_loads(
    x: NDArray[np.float64],
    v: NDArray[np.float64],
    q: NDArray[np.float64],
    w: NDArray[np.float64],
    rest_l: NDArray[np.float64],
    rest_vl: NDArray[np.float64],
    shear: NDArray[np.float64],
    bend: NDArray[np.float64],
    inertia: NDArray[np.float64],
    forces: NDArray[np.float64],
    torques: NDArray[np.float64],
    dilatation: NDArray[np.float64],
) -> None:
    """Add the internal forces (nodes, world frame) and torques (elements, material frame).

    Parameters
    ----------
    x, v : ndarray, shape (3, N + 1)
    q : ndarray, shape (3, 3, N)
    w : ndarray, shape (3, N)
        Angular velocities in the material frame.
    rest_l, rest_vl : ndarray, shape (N,), (N - 1,)
    shear, bend, inertia : ndarray, shape (3, N), (3, N - 1), (3, N)
        Diagonals of ``S``, ``B`` (Voronoi) and ``J``.
    forces, torques : ndarray, shape (3, N + 1), (3, N)
        Accumulated into.
    dilatation : ndarray, shape (N,)
        Written: ``e_k``, needed by the angular update.
    """
    n = rest_l.shape[0]
    lengths = np.empty(n)
    for k in range(n):
        dx0 = x[0, k + 1] - x[0, k]
        dx1 = x[1, k + 1] - x[1, k]
        dx2 = x[2, k + 1] - x[2, k]
        length = math.sqrt(dx0 * dx0 + dx1 * dx1 + dx2 * dx2) + 1e-14
        lengths[k] = length
        t0, t1, t2 = dx0 / length, dx1 / length, dx2 / length
        e = length / rest_l[k]
        dilatation[k] = e
        qt0 = q[0, 0, k] * t0 + q[0, 1, k] * t1 + q[0, 2, k] * t2
        qt1 = q[1, 0, k] * t0 + q[1, 1, k] * t1 + q[1, 2, k] * t2
        qt2 = q[2, 0, k] * t0 + q[2, 1, k] * t1 + q[2, 2, k] * t2
        n0 = shear[0, k] * (e * qt0)
        n1 = shear[1, k] * (e * qt1)
        n2 = shear[2, k] * (e * qt2 - 1.0)
        for i in range(3):
            cs = (q[0, i, k] * n0 + q[1, i, k] * n1 + q[2, i, k] * n2) / e
            forces[i, k] += cs
            forces[i, k + 1] -= cs
        # (Q t x n) l_hat
        torques[0, k] += (qt1 * n2 - qt2 * n1) * rest_l[k]
        torques[1, k] += (qt2 * n0 - qt0 * n2) * rest_l[k]
        torques[2, k] += (qt0 * n1 - qt1 * n0) * rest_l[k]
        # Lagrangian transport and unsteady dilatation: (J w / e) x w + (J w / e^2) de/dt.
        e_dot = (
            dx0 * (v[0, k + 1] - v[0, k])
            + dx1 * (v[1, k + 1] - v[1, k])
            + dx2 * (v[2, k + 1] - v[2, k])
        ) / (length * rest_l[k])
        jw0 = inertia[0, k] * w[0, k] / e
        jw1 = inertia[1, k] * w[1, k] / e
        jw2 = inertia[2, k] * w[2, k] / e
        torques[0, k] += jw1 * w[2, k] - jw2 * w[1, k] + jw0 * e_dot / e
        torques[1, k] += jw2 * w[0, k] - jw0 * w[2, k] + jw1 * e_dot / e
        torques[2, k] += jw0 * w[1, k] - jw1 * w[0, k] + jw2 * e_dot / e
    for k in range(n - 1):
        k0, k1, k2, trace = _relative_rotation(q, k)
        trace = min(max(trace, -1.0), 3.0)
        theta = math.acos(0.5 * trace - 0.5)
        # theta / sin(theta), by its series near 0 (PyElastica adds 1e-14 instead).
        ratio = 1.0 + theta * theta / 6.0 if theta < 1e-4 else theta / math.sin(theta)
        mag = -0.5 * ratio / rest_vl[k]
        kap0, kap1, kap2 = k0 * mag, k1 * mag, k2 * mag
        c0, c1, c2 = bend[0, k] * kap0, bend[1, k] * kap1, bend[2, k] * kap2
        ve = 0.5 * (lengths[k] + lengths[k + 1]) / rest_vl[k]
        inv3 = 1.0 / (ve * ve * ve)
        torques[0, k] += c0 * inv3
        torques[1, k] += c1 * inv3
        torques[2, k] += c2 * inv3
        torques[0, k + 1] -= c0 * inv3
        torques[1, k + 1] -= c1 * inv3
        torques[2, k + 1] -= c2 * inv3
        h = 0.5 * rest_vl[k] * inv3
        x0 = (kap1 * c2 - kap2 * c1) * h
        x1 = (kap2 * c0 - kap0 * c2) * h
        x2 = (kap0 * c1 - kap1 * c0) * h
        torques[0, k] += x0
        torques[1, k] += x1
        torques[2, k] += x2
        torques[0, k + 1] += x0
        torques[1, k + 1] += x1
        torques[2, k + 1] += x2


@inner_kernel
def _relative_rotation(q: NDArray[np.float64], k: int) -> tuple[float, float, float, float]:
    """``R = Q_{k+1} Q_k^T``: its skew part ``(R_21 - R_12, R_02 - R_20, R_10 - R_01)`` and
    its trace (one function: a row-index helper would compile once per literal index)."""
    b0, b1, b2 = q[:, 0, k + 1], q[:, 1, k + 1], q[:, 2, k + 1]
    a0, a1, a2 = q[:, 0, k], q[:, 1, k], q[:, 2, k]
    # R_ij = sum_c b[i, c] a[j, c], with b[i, c] = q[i, c, k + 1] and a[j, c] = q[j, c, k].
    r01 = b0[0] * a0[1] + b1[0] * a1[1] + b2[0] * a2[1]
    r10 = b0[1] * a0[0] + b1[1] * a1[0] + b2[1] * a2[0]
    r02 = b0[0] * a0[2] + b1[0] * a1[2] + b2[0] * a2[2]
    r20 = b0[2] * a0[0] + b1[2] * a1[0] + b2[2] * a2[0]
    r12 = b0[1] * a0[2] + b1[1] * a1[2] + b2[1] * a2[2]
    r21 = b0[2] * a0[1] + b1[2] * a1[1] + b2[2] * a2[1]
    trace = 0.0
    for i in range(3):
        trace += b0[i] * a0[i] + b1[i] * a1[i] + b2[i] * a2[i]
    return r21 - r12, r02 - r20, r10 - r01, trace


@numba.njit(cache=True)
def dynamic_update(
    v: NDArray[np.float64],
    w: NDArray[np.float64],
    forces: NDArray[np.float64],
    torques: NDArray[np.float64],
    mass: NDArray[np.float64],
    inertia: NDArray[np.float64],
    dilatation: NDArray[np.float64],
    dt: float,
    damp_v: float,
    damp_w: float,
) -> None:
    """``v += dt f / m``, ``omega += dt e J^-1 c``, then the analytical linear damper."""
    for k in range(v.shape[1]):
        for i in range(3):
            v[i, k] = (v[i, k] + dt * forces[i, k] / mass[k]) * damp_v
    for k in range(w.shape[1]):
        e = dilatation[k]
        dw = damp_w**e
        for i in range(3):
            w[i, k] = (w[i, k] + dt * e * torques[i, k] / inertia[i, k]) * dw
