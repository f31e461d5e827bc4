"""Constant-curvature kinematics of a tendon-driven bending section, and its image Jacobian.

Model (Webster and Jones 2010, "Design and kinematic modeling of constant curvature
continuum robots: a review"): a section of length ``L`` bends with curvature ``kappa``
in the plane at angle ``phi`` about its axis. We write the bending as one vector

.. math:: b = \\kappa L\\,(\\cos\\phi, \\sin\\phi) \\quad [\\mathrm{rad}]

whose norm ``theta = |b|`` is the total bending angle. Tendon ``i`` runs at radius ``r``
and angle ``beta_i`` around the backbone; pulling it by ``q_i`` (mm, shortening
positive) bends the section toward it:

.. math:: q_i = r\\,(b_x \\cos\\beta_i + b_y \\sin\\beta_i), \\qquad q = A b.

Frames: the base frame has z along the section's initial tangent; the tip frame is the
base frame carried along the arc without twist, and the camera frame is the tip frame
(x right, y down, z forward). Every formula uses functions of ``theta`` that are smooth
at ``theta = 0`` (series below 1e-2 rad), so the straight limit is exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.camera import PinholeCamera, interaction_matrix

__all__ = [
    "TendonSection",
    "bending_from_curvature",
    "bending_from_tendons",
    "curvature_from_bending",
    "image_jacobian",
    "image_jacobian_fd",
    "project_point",
    "tendons_from_bending",
    "tip_pose_from_bending",
    "tip_twist_jacobian",
]

_SERIES_BELOW = 1e-2


@dataclass(frozen=True)
class TendonSection:
    """Geometry of one tendon-driven constant-curvature bending section.

    Parameters
    ----------
    length_mm : float
        Bending-section length L. The paper does not give it; 20 mm is typical of the
        distal section of a 2.2 mm steerable catheter.
    tendon_radius_mm : float
        Radius r of the tendon lumens from the backbone (0.8 mm inside a 2.2 mm shaft).
    n_tendons : int
        Number of tendons, evenly spaced at ``beta_i = 2 pi i / n`` (default 4: 90 deg).
    """

    length_mm: float = 20.0
    tendon_radius_mm: float = 0.8
    n_tendons: int = 4

    def __post_init__(self) -> None:
        if not self.length_mm > 0:
            raise ValueError(f"length_mm must be > 0, got {self.length_mm}")
        if not self.tendon_radius_mm > 0:
            raise ValueError(f"tendon_radius_mm must be > 0, got {self.tendon_radius_mm}")
        if self.n_tendons < 3:
            raise ValueError(f"n_tendons must be at least 3, got {self.n_tendons}")

    # Cached: the controller evaluates the Jacobian every frame. cached_property stores in
    # the instance __dict__, which a frozen dataclass allows.
    @cached_property
    def tendon_angles_rad(self) -> NDArray[np.float64]:
        """Angles ``beta_i`` of the tendons around the backbone, shape (n,), read-only."""
        return _read_only(2.0 * math.pi * np.arange(self.n_tendons) / self.n_tendons)

    @cached_property
    def tendon_matrix(self) -> NDArray[np.float64]:
        """``A`` (n x 2) with ``q = A b``: rows ``r (cos beta_i, sin beta_i)``."""
        beta = self.tendon_angles_rad
        return _read_only(self.tendon_radius_mm * np.stack([np.cos(beta), np.sin(beta)], axis=1))

    @cached_property
    def bending_matrix(self) -> NDArray[np.float64]:
        """Least-squares inverse ``A^+`` (2 x n): ``b = A^+ q``, equal to ``2 A^T / (n r^2)``."""
        return _read_only(2.0 * self.tendon_matrix.T / (self.n_tendons * self.tendon_radius_mm**2))


def _read_only(arr: NDArray[np.float64]) -> NDArray[np.float64]:
    arr.flags.writeable = False
    return arr


def tendons_from_bending(bending_rad: ArrayLike, section: TendonSection) -> NDArray[np.float64]:
    """Tendon displacements ``q = A b`` (mm, pull positive) for bending vector(s) ``b``.

    Parameters
    ----------
    bending_rad : array_like, shape (..., 2)
    section : TendonSection

    Returns
    -------
    ndarray, shape (..., n)

    See Also
    --------
    bending_from_tendons : the inverse (least squares for redundant tendons).
    """
    b = np.asarray(bending_rad, dtype=np.float64)
    return b @ section.tendon_matrix.T


def bending_from_tendons(q_mm: ArrayLike, section: TendonSection) -> NDArray[np.float64]:
    """Bending vector ``b = A^+ q`` from tendon displacements (least squares).

    The common mode of ``q`` (all tendons pulled equally, which compresses the backbone
    but does not bend it) is discarded, as is any antagonistic imbalance beyond the
    bending plane.

    Parameters
    ----------
    q_mm : array_like, shape (..., n)
    section : TendonSection

    Returns
    -------
    ndarray, shape (..., 2)
        ``kappa L (cos phi, sin phi)`` in radians.
    """
    q = np.asarray(q_mm, dtype=np.float64)
    if q.shape[-1:] != (section.n_tendons,):
        raise ValueError(f"q_mm must have shape (..., {section.n_tendons}), got {q.shape}")
    return q @ section.bending_matrix.T


def curvature_from_bending(bending_rad: ArrayLike, length_mm: float) -> tuple[float, float]:
    """Curvature ``kappa`` (1/mm) and bending-plane angle ``phi`` (rad) of a bending vector.

    ``phi`` is 0 for a straight section (any value would do).
    """
    bx, by = np.asarray(bending_rad, dtype=np.float64)
    theta = math.hypot(bx, by)
    phi = math.atan2(by, bx) if theta > 0 else 0.0
    return theta / length_mm, phi


def bending_from_curvature(kappa: float, phi_rad: float, length_mm: float) -> NDArray[np.float64]:
    """Bending vector ``kappa L (cos phi, sin phi)``, shape (2,)."""
    theta = kappa * length_mm
    return np.array([theta * math.cos(phi_rad), theta * math.sin(phi_rad)])


def _smooth_terms(theta: float) -> tuple[float, float, float, float, float]:
    """``sin t/t, (1-cos t)/t^2, (t-sin t)/t^3`` and the derivatives ``s'(t)/t, a'(t)/t``."""
    t2 = theta * theta
    if theta < _SERIES_BELOW:
        s = 1.0 - t2 / 6.0 + t2 * t2 / 120.0
        a = 0.5 - t2 / 24.0 + t2 * t2 / 720.0
        c3 = 1.0 / 6.0 - t2 / 120.0 + t2 * t2 / 5040.0
        ds = -1.0 / 3.0 + t2 / 30.0
        da = -1.0 / 12.0 + t2 / 180.0
    else:
        st, ct = math.sin(theta), math.cos(theta)
        s = st / theta
        a = (1.0 - ct) / t2
        c3 = (theta - st) / (t2 * theta)
        ds = (theta * ct - st) / (t2 * theta)
        da = (theta * st - 2.0 * (1.0 - ct)) / (t2 * t2)
    return s, a, c3, ds, da


def _hat_planar(bx: float, by: float) -> NDArray[np.float64]:
    """``[w]_x``, the cross-product matrix of the bending axis ``w = (-b_y, b_x, 0)``."""
    return np.array([[0.0, -0.0, bx], [0.0, 0.0, by], [-bx, -by, 0.0]])


# Constants of the per-frame pose and twist (built once, never written).
_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])
_DW_DB = np.array([[0.0, -1.0], [1.0, 0.0], [0.0, 0.0]])  # d(omega)/d(b)
for _const in (_EYE3, _LAST_ROW, _DW_DB):
    _const.flags.writeable = False


def tip_pose_from_bending(bending_rad: ArrayLike, length_mm: float) -> NDArray[np.float64]:
    r"""Tip pose ``tip2base`` of a constant-curvature section, in closed form.

    With :math:`\theta = |b|` and rotation axis vector :math:`\omega = (-b_y, b_x, 0)`,

    .. math::
        p = L\left(\frac{1-\cos\theta}{\theta^2} b_x,\;
                   \frac{1-\cos\theta}{\theta^2} b_y,\;
                   \frac{\sin\theta}{\theta}\right), \qquad
        R = I + \frac{\sin\theta}{\theta}[\omega]_\times
              + \frac{1-\cos\theta}{\theta^2}[\omega]_\times^2

    which is Webster and Jones' :math:`R_z(\phi) R_y(\kappa L) R_z(-\phi)` and
    :math:`p = \frac{1}{\kappa}(\cos\phi(1-\cos\kappa L), \sin\phi(1-\cos\kappa L), \sin\kappa L)`.
    A 90 degree bend puts the tip ``2L/pi`` sideways and ``2L/pi`` forward.

    Parameters
    ----------
    bending_rad : array_like, shape (2,)
    length_mm : float

    Returns
    -------
    ndarray, shape (4, 4)
        Homogeneous transform from tip (camera) frame to base frame, mm.
    """
    # Python floats: the same IEEE products as on NumPy scalars, without their overhead
    bx, by = np.asarray(bending_rad, dtype=np.float64).reshape(2).tolist()
    theta = math.hypot(bx, by)
    s, a, _, _, _ = _smooth_terms(theta)
    wx = _hat_planar(bx, by)
    pose = np.empty((4, 4))
    pose[3] = _LAST_ROW
    pose[:3, :3] = _EYE3 + s * wx + a * (wx @ wx)
    pose[:3, 3] = (length_mm * (a * bx), length_mm * (a * by), length_mm * s)
    return pose


def tip_twist_jacobian(bending_rad: ArrayLike, length_mm: float) -> NDArray[np.float64]:
    r"""Body twist of the tip per unit change of the bending vector, shape (6, 2).

    Linear part :math:`R^\top \partial p/\partial b`; angular part
    :math:`J_r(\omega)\,\partial\omega/\partial b` with the right Jacobian of SO(3),
    :math:`J_r = I - \frac{1-\cos\theta}{\theta^2}[\omega]_\times
    + \frac{\theta-\sin\theta}{\theta^3}[\omega]_\times^2`.
    Both are expressed in the tip (camera) frame, ``(v [mm/rad], w [rad/rad])``.
    """
    bx, by = np.asarray(bending_rad, dtype=np.float64).reshape(2).tolist()  # Python floats
    theta = math.hypot(bx, by)
    s, a, c3, ds, da = _smooth_terms(theta)
    # d/db of (a bx, a by, s), using d(theta)/db = b / theta; L times each on floats
    dp = np.array(
        [
            [length_mm * (a + da * bx * bx), length_mm * (da * bx * by)],
            [length_mm * (da * bx * by), length_mm * (a + da * by * by)],
            [length_mm * (ds * bx), length_mm * (ds * by)],
        ]
    )
    wx = _hat_planar(bx, by)
    wx2 = wx @ wx
    rot = _EYE3 + s * wx + a * wx2
    jr = _EYE3 - a * wx + c3 * wx2
    twist = np.empty((6, 2))  # both products written in place: no concatenation
    np.matmul(rot.T, dp, out=twist[:3])
    np.matmul(jr, _DW_DB, out=twist[3:])
    return twist


def project_point(
    tip2base: NDArray[np.float64], point_base_mm: ArrayLike, camera: PinholeCamera
) -> NDArray[np.float64]:
    """Pixel position of a base-frame point seen by the tip camera, shape (2,)."""
    p = np.asarray(point_base_mm, dtype=np.float64)
    rot = tip2base[:3, :3]
    p_cam = rot.T @ (p - tip2base[:3, 3])
    return camera.project(p_cam)


def image_jacobian(
    q_mm: ArrayLike,
    section: TendonSection,
    camera: PinholeCamera,
    *,
    pixel: ArrayLike | None = None,
    depth_mm: float = 15.0,
) -> NDArray[np.float64]:
    r"""Model image Jacobian ``J = d(pixel)/dq`` (2 x n), semi-analytic.

    .. math:: J = L_s(u, Z)\; T(b)\; A^+

    with :math:`L_s` the point interaction matrix (:func:`interaction_matrix`),
    :math:`T` the tip twist per unit bending (:func:`tip_twist_jacobian`) and
    :math:`A^+` the bending-from-tendons map. It gives the image motion (px per mm of
    tendon) of a static scene point seen at ``pixel`` at depth ``depth_mm``.

    Parameters
    ----------
    q_mm : array_like, shape (n,)
        Configuration at which to linearize (the model's belief, e.g. the set-points).
    section : TendonSection
    camera : PinholeCamera
    pixel : array_like, shape (2,), optional
        Image point whose motion is modelled; default the image centre.
    depth_mm : float
        Nominal scene depth of that point along the optical axis, mm.

    Returns
    -------
    ndarray, shape (2, n)

    See Also
    --------
    image_jacobian_fd : the same by central finite differences of the projection.
    """
    if not depth_mm > 0:
        raise ValueError(f"depth_mm must be > 0, got {depth_mm}")
    px = camera.centre_px if pixel is None else np.asarray(pixel, dtype=np.float64)
    b = bending_from_tendons(q_mm, section)
    ls = interaction_matrix(px, depth_mm, camera)
    return ls @ tip_twist_jacobian(b, section.length_mm) @ section.bending_matrix


def image_jacobian_fd(
    q_mm: ArrayLike,
    section: TendonSection,
    camera: PinholeCamera,
    *,
    pixel: ArrayLike | None = None,
    depth_mm: float = 15.0,
    step_mm: float = 1e-5,
) -> NDArray[np.float64]:
    """Model image Jacobian by central finite differences of the projection (2 x n).

    The scene point seen at ``pixel`` at ``depth_mm`` in configuration ``q_mm`` is fixed
    in the base frame; each tendon is perturbed by ``+-step_mm`` and the point
    re-projected. Used to test :func:`image_jacobian`.
    """
    q = np.asarray(q_mm, dtype=np.float64)
    px = camera.centre_px if pixel is None else np.asarray(pixel, dtype=np.float64)
    pose = tip_pose_from_bending(bending_from_tendons(q, section), section.length_mm)
    p_cam = camera.backproject(px, depth_mm)
    p_base = pose[:3, :3] @ p_cam + pose[:3, 3]
    jac = np.empty((2, section.n_tendons))
    for i in range(section.n_tendons):
        dq = np.zeros_like(q)
        dq[i] = step_mm
        plus = tip_pose_from_bending(bending_from_tendons(q + dq, section), section.length_mm)
        minus = tip_pose_from_bending(bending_from_tendons(q - dq, section), section.length_mm)
        jac[:, i] = (project_point(plus, p_base, camera) - project_point(minus, p_base, camera)) / (
            2.0 * step_mm
        )
    return jac
