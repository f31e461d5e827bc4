"""Image Jacobian providers for the controller: constant, the constant-curvature model, Broyden.

A provider gives ``J`` (2 x n, px per mm of tendon), the image motion of the target per
tendon displacement, through one interface (:class:`JacobianProvider`):

``matrix(q_mm, target_px)``
    the Jacobian to invert for this frame;
``observe(dq_mm, flow_px)``
    the tendon step sent for the previous frame and the image motion it produced.

The orientation correction ``R(theta_hat)`` is applied by the controller to the
image-space command, so it composes with any provider: ``dq = J^+ R(theta_hat) u``.
"""

from __future__ import annotations

import math
from typing import Protocol, runtime_checkable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.camera import PinholeCamera
from continuum_servo.kinematics import TendonSection, image_jacobian

__all__ = ["BroydenJacobian", "ConstantJacobian", "JacobianProvider", "ModelJacobian"]


@runtime_checkable
class JacobianProvider(Protocol):
    """What the controller needs from a Jacobian source."""

    def matrix(self, q_mm: ArrayLike, target_px: ArrayLike | None) -> NDArray[np.float64]:
        """Jacobian ``J`` (2 x n, px/mm) at set-points ``q_mm`` for the target at ``target_px``."""
        ...

    def observe(self, dq_mm: ArrayLike, flow_px: ArrayLike) -> None:
        """Learn from the step ``dq_mm`` (n,) and the image motion ``flow_px`` (2,) it made."""
        ...


class ConstantJacobian:
    """A fixed Jacobian ``J`` (2 x n, px/mm): for a robot whose J the user already has.

    Parameters
    ----------
    jacobian : array_like, shape (2, n)
        Image motion of the target per tendon displacement, px/mm; finite.

    Examples
    --------
    >>> jac = ConstantJacobian([[250.0, 0.0, -250.0, 0.0], [0.0, 250.0, 0.0, -250.0]])
    >>> jac.matrix([0.0] * 4, None).shape
    (2, 4)
    """

    def __init__(self, jacobian: ArrayLike) -> None:
        jac = np.array(jacobian, dtype=np.float64)
        if jac.ndim != 2 or jac.shape[0] != 2 or not np.all(np.isfinite(jac)):
            raise ValueError(f"jacobian must be a finite (2, n) matrix, got shape {jac.shape}")
        self._jac = jac

    def matrix(self, q_mm: ArrayLike, target_px: ArrayLike | None) -> NDArray[np.float64]:
        """``J`` itself (a copy), whatever ``q_mm`` and ``target_px``."""
        return self._jac.copy()

    def observe(self, dq_mm: ArrayLike, flow_px: ArrayLike) -> None:
        """Nothing to learn: ``J`` is given."""


class ModelJacobian:
    """Constant-curvature model Jacobian at the set-point configuration.

    ``J = L_s(target, Z) T(b(q)) A^+`` from :func:`continuum_servo.kinematics.image_jacobian`,
    with ``q`` the commanded set-points (the controller's belief; the real
    configuration inside a tortuous path is unknown) and a nominal scene depth.

    Parameters
    ----------
    section : TendonSection
    camera : PinholeCamera
    depth_mm : float
        Nominal depth of the target along the optical axis, mm.
    at_target : bool
        Linearize at the target's pixel (True) or at the image centre (False); the two
        agree once the target is centred.
    """

    def __init__(
        self,
        section: TendonSection,
        camera: PinholeCamera,
        depth_mm: float = 15.0,
        *,
        at_target: bool = True,
    ) -> None:
        if not (math.isfinite(depth_mm) and depth_mm > 0):
            raise ValueError(f"depth_mm must be finite and > 0, got {depth_mm}")
        self.section = section
        self.camera = camera
        self.depth_mm = float(depth_mm)
        self.at_target = at_target

    def matrix(self, q_mm: ArrayLike, target_px: ArrayLike | None) -> NDArray[np.float64]:
        """Model ``J`` (2 x n) at ``q_mm``; the target's pixel if ``at_target`` and given."""
        pixel = target_px if self.at_target else None
        return image_jacobian(q_mm, self.section, self.camera, pixel=pixel, depth_mm=self.depth_mm)

    def observe(self, dq_mm: ArrayLike, flow_px: ArrayLike) -> None:
        """The model does not learn; present for the common interface."""


class BroydenJacobian:
    r"""Model-less online Jacobian estimate by Broyden's rank-1 update.

    After a tendon step ``dq`` that produced the image motion ``v``,

    .. math:: J \leftarrow J + \eta\,\frac{(v - J\,dq)\,dq^\top}{dq^\top dq}

    the least change of ``J`` (Frobenius norm) that makes it explain the observation
    (for ``eta = 1``). This is the model-less baseline of Yip and Camarillo
    ("Model-less feedback control of continuum manipulators in constrained
    environments", IEEE T-RO 2014), there estimated from tip and tendon sensing, here
    from optical flow. Steps shorter than ``min_step_mm`` are skipped: their flow is
    dominated by tracking noise and friction.

    Parameters
    ----------
    initial : array_like, shape (2, n)
        Initial estimate, e.g. the model Jacobian at the straight configuration.
    eta : float
        Update gain in ``(0, 1]``.
    min_step_mm : float
        Minimum ``|dq|`` for an update.
    """

    def __init__(self, initial: ArrayLike, *, eta: float = 0.5, min_step_mm: float = 1e-3) -> None:
        j0 = np.array(initial, dtype=np.float64)
        if j0.ndim != 2 or j0.shape[0] != 2 or not np.all(np.isfinite(j0)):
            raise ValueError(f"initial must be a finite (2, n) matrix, got shape {j0.shape}")
        if not 0.0 < eta <= 1.0:
            raise ValueError(f"eta must be in (0, 1], got {eta}")
        if not min_step_mm > 0.0:
            raise ValueError(f"min_step_mm must be > 0, got {min_step_mm}")
        self._initial = j0
        self.eta = float(eta)
        self.min_step_mm = float(min_step_mm)
        self._jac = j0.copy()
        self.n_updates = 0

    def matrix(self, q_mm: ArrayLike, target_px: ArrayLike | None) -> NDArray[np.float64]:
        """Current estimate (2 x n); independent of ``q_mm`` and ``target_px``."""
        return self._jac.copy()

    def observe(self, dq_mm: ArrayLike, flow_px: ArrayLike) -> None:
        """Rank-1 update from one step; non-finite or too short steps are ignored."""
        dq = np.asarray(dq_mm, dtype=np.float64).reshape(-1)
        v = np.asarray(flow_px, dtype=np.float64).reshape(-1)
        if dq.shape != (self._jac.shape[1],) or v.shape != (2,):
            raise ValueError(
                f"dq_mm must have shape ({self._jac.shape[1]},) and flow_px (2,), "
                f"got {dq.shape} and {v.shape}"
            )
        if not (np.all(np.isfinite(dq)) and np.all(np.isfinite(v))):
            return
        norm2 = float(dq @ dq)
        if norm2 <= self.min_step_mm**2:
            return
        self._jac += self.eta * np.outer(v - self._jac @ dq, dq) / norm2
        self.n_updates += 1

    def reset(self) -> None:
        """Back to the initial estimate."""
        self._jac = self._initial.copy()
        self.n_updates = 0
