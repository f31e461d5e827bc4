"""The visual-servo step: target error -> corrected image command -> tendon set-points.

Per camera frame ``k`` (:meth:`ServoController.step`):

1. learn from the last interval: the flow ``v_k`` measured between frames ``k-1`` and
   ``k`` is the result of the command ``c_{k-1}`` sent after frame ``k-1``, so the
   estimator is updated with ``(c_{k-1}, v_k)`` and the Jacobian provider with
   ``(dq_{k-1}, v_k)``;
2. error ``e = centre - target`` (the image motion wanted for the target);
3. ``u = sat(K_p e)``, the step clipped to ``max_step_px``;
4. ``c = R(theta_hat) u`` (the estimator's ``correct(u)``) and ``dq = J^+ c`` with the
   damped pseudo-inverse;
5. tendon rate limit (the whole ``dq`` scaled uniformly, so its direction is kept),
   then position limits; the command actually sent is recomputed as ``c = J dq``.

When the target is not visible, or the image motion is unusable (invalid, missing or
non-finite), the controller holds: the set-points stay where they are and nothing is
learnt. No NaN or inf ever leaves :meth:`ServoController.step`.

The controller never imports the simulator: it sees an image motion and a target pixel
and returns set-points, so the same code runs on the simulator, a video or hardware.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal, Protocol

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field

from continuum_servo.adaptation import OrientationEstimator
from continuum_servo.camera import PinholeCamera
from continuum_servo.config import FrozenModel
from continuum_servo.geometry import all_finite
from continuum_servo.jacobians import JacobianProvider

__all__ = [
    "ControlOutput",
    "ControllerConfig",
    "HoldReason",
    "ImageMotionLike",
    "ServoController",
    "damped_pseudo_inverse",
    "limit_step",
    "saturate",
]

HoldReason = Literal["moving", "no_target", "no_motion", "invalid_motion", "non_finite"]


class ImageMotionLike(Protocol):
    """What the controller reads from the tracker's ``ImageMotion``."""

    @property
    def flow(self) -> ArrayLike: ...  # (2,) px/frame

    @property
    def valid(self) -> bool: ...

    @property
    def quality(self) -> float: ...  # [0, 1]


class ControllerConfig(FrozenModel):
    """Gains and limits of the visual-servo step.

    Parameters
    ----------
    gain_per_frame : float
        Proportional gain ``K_p``: the fraction of the error commanded per frame
        (0.05: a time constant of 20 frames, 0.67 s at 30 fps).
    max_step_px : float
        Saturation of ``|u|``, px per frame. Small enough that a target off by 130 px
        stays in view while the correction is still being learnt (a wrong correction of
        170 degrees first drives it away), and that the motors' lag (about one frame)
        turns the command only a little between a command and its measured flow.
    damping_px_per_mm : float
        ``lambda`` of the damped pseudo-inverse ``J^T (J J^T + lambda^2 I)^-1``; the
        model's singular values are ~250 px/mm, so 10 barely changes a regular J.
    q_limit_mm : float
        Tendon set-points are kept in ``[-q_limit_mm, q_limit_mm]`` (1.5 mm is about
        a 110 degree bend of the default 0.8 mm tendon radius).
    rate_limit_mm_s : float
        Largest tendon speed ``|dq_i| / dt_s``.
    dt_s : float
        Frame period (1/30 s for the paper's 30 fps endoscope).
    """

    gain_per_frame: float = Field(0.05, gt=0.0, le=1.0)
    max_step_px: float = Field(4.0, gt=0.0, allow_inf_nan=False)
    damping_px_per_mm: float = Field(10.0, ge=0.0, allow_inf_nan=False)
    q_limit_mm: float = Field(1.5, gt=0.0, allow_inf_nan=False)
    rate_limit_mm_s: float = Field(3.0, gt=0.0, allow_inf_nan=False)
    dt_s: float = Field(1.0 / 30.0, gt=0.0, allow_inf_nan=False)


@dataclass(frozen=True)
class ControlOutput:
    """Everything one step decided, for the robot and for the logs.

    Attributes
    ----------
    q_setpoint_mm : ndarray, shape (n,)
        Tendon set-points to send.
    dq_mm : ndarray, shape (n,)
        Step taken this frame (after limits); zero when held.
    command_px : ndarray, shape (2,)
        ``c = J dq``: the image-space command actually sent (after limits).
    u_px : ndarray, shape (2,)
        Uncorrected saturated step ``sat(K_p e)``.
    error_px : ndarray, shape (2,)
        ``e = centre - target``; zero when the target is not visible or not finite.
    theta_hat_rad : float
        Correction used for this frame's command.
    theta_meas_rad : float or None
        Measurement accepted this frame, None if none was.
    held : bool
        True if the set-points were left unchanged because the input was unusable.
    reason : str
        ``moving``, or why it held: ``no_target``, ``no_motion``, ``invalid_motion``,
        ``non_finite`` (:data:`HoldReason`); or, when the loop held before the controller
        saw a frame, the reason of :mod:`continuum_servo.safety` (``no_frame``,
        ``duplicate_frame``, ``watchdog``, ...).
    scale_hat, anisotropy_hat : float
        The estimator's learned gain and anisotropy (1 for the rotation estimators).
    """

    q_setpoint_mm: NDArray[np.float64]
    dq_mm: NDArray[np.float64]
    command_px: NDArray[np.float64]
    u_px: NDArray[np.float64]
    error_px: NDArray[np.float64]
    theta_hat_rad: float
    theta_meas_rad: float | None
    held: bool
    reason: str
    scale_hat: float = 1.0
    anisotropy_hat: float = 1.0


def damped_pseudo_inverse(jac: ArrayLike, damping: float) -> NDArray[np.float64]:
    r"""Damped least-squares inverse of an m x n matrix.

    .. math:: J^+_\lambda = J^\top (J J^\top + \lambda^2 I)^{-1}
              = V\,\mathrm{diag}\!\left(\frac{\sigma_i}{\sigma_i^2 + \lambda^2}\right) U^\top

    A 2 x n ``J`` whose ``J J^T`` is well conditioned (``det > 1e-12 tr^2``) takes the
    first form with the closed-form 2 x 2 inverse; otherwise the SVD gives it, so
    ``lambda = 0`` gives the Moore-Penrose pseudo-inverse even for a rank-deficient
    ``J``: singular values below ``1e-12 sigma_max`` (zero up to rounding) map to zero,
    as in ``numpy.linalg.pinv``.

    Parameters
    ----------
    jac : array_like, shape (m, n)
    damping : float
        ``lambda >= 0``, in the units of ``J``.

    Returns
    -------
    ndarray, shape (n, m)
    """
    j = np.asarray(jac, dtype=np.float64)
    if j.shape[0] == 2:  # the image Jacobian: a 2 x 2 inverse, a tenth of an SVD's cost
        a, b, c = float(j[0] @ j[0]), float(j[0] @ j[1]), float(j[1] @ j[1])
        # (a + c) * (a + c), not ** 2: a float's ** raises OverflowError where * gives inf
        # (and inf or NaN here sends a huge J to the SVD).
        if a * c - b * b > 1e-12 * (a + c) * (a + c):  # well conditioned: no cut-off
            l2 = float(damping) ** 2
            ad, cd = a + l2, c + l2
            return j.T @ (np.array([[cd, -b], [-b, ad]]) / (ad * cd - b * b))
    u, s, vt = np.linalg.svd(j, full_matrices=False)
    keep = s > 1e-12 * (s[0] if s.size else 0.0)
    inv = np.zeros_like(s)
    inv[keep] = s[keep] / (s[keep] ** 2 + float(damping) ** 2)
    return (vt.T * inv) @ u.T


def limit_step(
    q_now_mm: NDArray[np.float64], dq_mm: NDArray[np.float64], config: ControllerConfig
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The rig's limits on a tendon step: ``(q_new, dq)``, both shape (n,), mm.

    The rate limit ``|dq_i| <= rate_limit_mm_s * dt_s`` scales the whole step (its
    direction is kept), then the set-points are clipped to ``+-q_limit_mm``; ``dq`` is
    the step actually taken.
    """
    dq = np.asarray(dq_mm, dtype=np.float64).copy()
    max_dq = config.rate_limit_mm_s * config.dt_s
    peak = float(np.abs(dq).max()) if dq.size else 0.0
    if peak > max_dq:
        dq *= max_dq / peak
    # minimum(maximum()) is np.clip's arithmetic without its dispatch
    q_new = np.minimum(np.maximum(q_now_mm + dq, -config.q_limit_mm), config.q_limit_mm)
    return q_new, q_new - q_now_mm


def saturate(vec: ArrayLike, max_norm: float) -> NDArray[np.float64]:
    """Scale ``vec`` down to norm ``max_norm`` if it is longer; direction kept."""
    v = np.asarray(vec, dtype=np.float64)
    flat = v.ravel()
    n = math.sqrt(float(flat @ flat))  # np.linalg.norm's own sqrt(x . x), without its checks
    return v * (max_norm / n) if n > max_norm else v.copy()


class ServoController:
    """Image-based visual servo with orientation correction (Fig. 2 of Verghese et al.).

    Parameters
    ----------
    config : ControllerConfig
    jacobian : JacobianProvider
        Model (:class:`~continuum_servo.jacobians.ModelJacobian`) or learnt
        (:class:`~continuum_servo.jacobians.BroydenJacobian`).
    estimator : OrientationEstimator
        From :func:`~continuum_servo.adaptation.make_estimator`.
    centre_px : array_like, shape (2,), optional
        Set-point in the image, px (the image centre for the visual servo task).
    camera : PinholeCamera, optional
        Or the camera whose ``centre_px`` is the set-point. Exactly one of the two.

    Raises
    ------
    ValueError
        Neither or both of ``centre_px`` and ``camera``, or a non-finite centre.
    """

    def __init__(
        self,
        config: ControllerConfig,
        jacobian: JacobianProvider,
        estimator: OrientationEstimator,
        centre_px: ArrayLike | None = None,
        *,
        camera: PinholeCamera | None = None,
    ) -> None:
        if (centre_px is None) == (camera is None):
            raise ValueError("ServoController needs centre_px or camera (exactly one)")
        centre = camera.centre_px if camera is not None else centre_px
        self.centre_px = np.asarray(centre, dtype=np.float64).reshape(2)
        if not np.isfinite(self.centre_px).all():
            raise ValueError(f"centre_px must be finite, got {self.centre_px}")
        self.config = config
        self.jacobian = jacobian
        self.estimator = estimator
        self._prev_command_px = np.zeros(2)
        self._prev_dq_mm: NDArray[np.float64] | None = None

    def reset(self) -> None:
        """Forget the last command (the estimator and Jacobian are reset by their owners)."""
        self._prev_command_px = np.zeros(2)
        self._prev_dq_mm = None

    def step(
        self,
        target_px: ArrayLike | None,
        motion: ImageMotionLike | None,
        q_setpoint_now_mm: ArrayLike,
    ) -> ControlOutput:
        """One control step for the frame just captured.

        Parameters
        ----------
        target_px : array_like, shape (2,), or None
            Detected target pixel ``(x, y)``; None if not visible.
        motion : ImageMotion or None
            Tracker output for the interval ending at this frame (``.flow`` (2,) px,
            ``.valid``, ``.quality``); None if there is none.
        q_setpoint_now_mm : array_like, shape (n,)
            Set-points currently applied (the last output, or the robot's).

        Returns
        -------
        ControlOutput
        """
        q_now = np.asarray(q_setpoint_now_mm, dtype=np.float64).reshape(-1)
        n = q_now.shape[0]
        theta = self.estimator.theta_hat_rad
        if not all_finite(q_now):
            # There is no finite position to hold at, and guessing one could move the tip.
            raise ValueError(f"q_setpoint_now_mm must be finite, got {q_now}")
        reason, target, flow = self._usable(target_px, motion)
        if reason != "moving":
            return self._hold(q_now, theta, reason, target_px)
        assert motion is not None and target is not None and flow is not None  # (types)

        # 1. Learn from the interval that just ended.
        accepted = self.estimator.update(
            command_px=self._prev_command_px,
            flow_px=flow,
            valid=bool(motion.valid),
            quality=float(motion.quality),
        )
        theta_meas = self.estimator.last_measurement_rad if accepted else None
        if self._prev_dq_mm is not None and self._prev_dq_mm.shape == (n,):
            self.jacobian.observe(self._prev_dq_mm, flow)
        theta = self.estimator.theta_hat_rad

        # 2.-4. Error, saturated proportional step, rotation, damped inverse.
        cfg = self.config
        error = self.centre_px - target
        u = saturate(cfg.gain_per_frame * error, cfg.max_step_px)
        jac = np.asarray(self.jacobian.matrix(q_now, target), dtype=np.float64)
        if jac.shape != (2, n) or not all_finite(jac):
            return self._hold(q_now, theta, "non_finite", target)
        command_px = self.estimator.correct(u, jacobian=jac)
        dq = damped_pseudo_inverse(jac, cfg.damping_px_per_mm) @ command_px

        # 5. Rate limit (uniform scaling keeps the direction), then position limits.
        q_new, dq = limit_step(q_now, dq, cfg)
        command = jac @ dq
        if not (all_finite(q_new) and all_finite(command)):
            return self._hold(q_now, theta, "non_finite", target)
        self._prev_command_px = command
        self._prev_dq_mm = dq
        return ControlOutput(
            q_setpoint_mm=q_new,
            dq_mm=dq,
            command_px=command,
            u_px=u,
            error_px=error,
            theta_hat_rad=theta,
            theta_meas_rad=theta_meas,
            held=False,
            reason="moving",
            scale_hat=self.estimator.scale,
            anisotropy_hat=self.estimator.anisotropy,
        )

    @staticmethod
    def _usable(
        target_px: ArrayLike | None, motion: ImageMotionLike | None
    ) -> tuple[HoldReason, NDArray[np.float64] | None, NDArray[np.float64] | None]:
        """Why the step holds (``moving``: it does not), with the target and the flow as
        float arrays of shape (2,) once both are there (None before)."""
        if target_px is None:
            return "no_target", None, None
        if motion is None:
            return "no_motion", None, None
        target = np.asarray(target_px, dtype=np.float64).reshape(-1)
        flow = np.asarray(motion.flow, dtype=np.float64).reshape(-1)
        if target.shape != (2,) or flow.shape != (2,):
            raise ValueError(
                f"target_px and motion.flow must have shape (2,), got {target.shape} "
                f"and {flow.shape}"
            )
        if not bool(motion.valid):
            return "invalid_motion", target, flow
        if not (all_finite(target) and all_finite(flow)):
            return "non_finite", target, flow
        if not math.isfinite(float(motion.quality)):
            return "non_finite", target, flow
        return "moving", target, flow

    def _hold(
        self,
        q_mm: NDArray[np.float64],
        theta: float,
        reason: HoldReason,
        target_px: ArrayLike | None,
    ) -> ControlOutput:
        n = q_mm.shape[0]
        error = np.zeros(2)
        if target_px is not None:
            target = np.asarray(target_px, dtype=np.float64).reshape(-1)
            if target.shape == (2,) and all_finite(target):
                error = self.centre_px - target
        # Nothing was sent, so the next interval's flow answers no command.
        self._prev_command_px = np.zeros(2)
        self._prev_dq_mm = None
        return ControlOutput(
            q_setpoint_mm=q_mm.copy(),
            dq_mm=np.zeros(n),
            command_px=np.zeros(2),
            u_px=np.zeros(2),
            error_px=error,
            theta_hat_rad=theta,
            theta_meas_rad=None,
            held=True,
            reason=reason,
            scale_hat=self.estimator.scale,
            anisotropy_hat=self.estimator.anisotropy,
        )
