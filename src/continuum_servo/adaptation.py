"""Orientation estimators: the angle ``theta`` of the correction ``R(theta)`` from optical flow.

The observed image motion over one frame is ``v = M c`` with ``c`` the image-space
command that was handed to ``J^+`` for that frame and ``M = J_* J^+ ~ s R(psi)`` (the
real actuation rotated by the roll ``psi`` of the tortuous path). Each update measures

.. math:: \\theta_{meas} = \\operatorname{atan2}(v \\times c,\\; v \\cdot c) = -\\psi

the signed angle that rotates ``v`` onto ``c`` (:func:`angle_from_flow`), and fuses it
into the estimate ``theta_hat``. Because ``c`` already contains the previous correction,
the measurement observes the *total* correction, not the residual, and every filter
here converges to ``theta_hat = -psi`` (docs/method.md).

Three estimators share one interface (:class:`OrientationEstimator`), built by
:func:`make_estimator` from a name and keyword parameters:

``none``
    No correction (the paper's ``alpha = 1``); measurements are still taken for logs.
``iir``
    The paper's converged filter, eq. (15)/(16) of Verghese et al., in circular form by
    default, the literal modular form as ``form="paper"``.
``kalman``
    The full scalar Kalman filter of eqs. (12)-(14), with the gain on the wrapped
    innovation (the paper writes it on the old estimate; see :class:`KalmanEstimator`).

All of them ignore a measurement (and return ``False`` from ``update``) unless the flow
and the command are long enough (below the thresholds ``J_* J^+`` is not full rank in
practice: friction ate the motion), the measurement is valid, its quality reaches
``min_quality``, and every input is finite. No NaN ever reaches the estimate.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from typing import Any, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field

from continuum_servo.config import FrozenModel, model_from_mapping
from continuum_servo.correction import (
    CORRECTION_NAMES,
    CorrectionEstimator,
    CorrectionName,
    make_correction_estimator,
)
from continuum_servo.errors import InputError
from continuum_servo.geometry import all_finite, rotate, signed_angle, unsigned_angle, wrap_angle

__all__ = [
    "ALL_ESTIMATOR_NAMES",
    "DEFAULT_ALPHA",
    "ESTIMATOR_NAMES",
    "EstimatorName",
    "IIREstimator",
    "IIRParams",
    "KalmanEstimator",
    "KalmanParams",
    "MeasurementParams",
    "NoCorrection",
    "OrientationEstimator",
    "angle_from_flow",
    "kalman_steady_state",
    "make_estimator",
]

AngleKind = Literal["signed", "acos"]

DEFAULT_ALPHA = 0.95
"""The IIR filter's default alpha, everywhere (library, trials, CLI): the paper's best."""


def angle_from_flow(
    flow_px: ArrayLike, command_px: ArrayLike, *, angle: AngleKind = "signed"
) -> float:
    r"""Measured correction angle from one frame's flow and the command sent for it.

    .. math:: \theta_{meas} = \operatorname{atan2}(v \times c,\; v \cdot c)

    the signed angle that rotates the observed flow ``v`` onto the command ``c``
    (``R(theta_meas) v`` is parallel to ``c``). With ``angle="acos"`` the paper's
    eq. (11), :math:`\cos^{-1}(c \cdot v / |c||v|) \in [0, \pi]`, which has no sign.

    Parameters
    ----------
    flow_px : array_like, shape (2,)
        Observed image motion ``v`` over the frame, px (x right, y down).
    command_px : array_like, shape (2,)
        Image-space command ``c`` actually handed to ``J^+`` for that frame, px.
    angle : {"signed", "acos"}

    Returns
    -------
    float
        Angle in radians, in ``[-pi, pi)`` (signed) or ``[0, pi]`` (acos).
    """
    if angle == "signed":
        return float(signed_angle(flow_px, command_px))
    if angle == "acos":
        return float(unsigned_angle(flow_px, command_px))
    raise ValueError(f"angle must be 'signed' or 'acos', got {angle!r}")


def kalman_steady_state(sigma_w_rad: float, sigma_v_rad: float) -> tuple[float, float]:
    r"""Steady-state prior variance and gain of the scalar random-walk Kalman filter.

    The fixed point of the Riccati recursion :math:`M' = (1 - K) M + Q`,
    :math:`K = M / (M + R)` with :math:`Q = \sigma_w^2, R = \sigma_v^2` is

    .. math:: M_\infty = \frac{Q + \sqrt{Q^2 + 4 Q R}}{2}, \qquad
              K_\infty = \frac{M_\infty}{M_\infty + R}

    and the converged filter is the IIR filter with :math:`\alpha = 1 - K_\infty`.

    Parameters
    ----------
    sigma_w_rad, sigma_v_rad : float
        Process and measurement noise standard deviations, rad.

    Returns
    -------
    (float, float)
        ``M_inf`` (rad^2, the predicted variance ``P + Q``) and ``K_inf``.
    """
    q = sigma_w_rad**2
    r = sigma_v_rad**2
    m = 0.5 * (q + math.sqrt(q * q + 4.0 * q * r))
    return m, m / (m + r)


class MeasurementParams(FrozenModel):
    """Gates on a measurement and how the angle is taken; shared by every estimator.

    Parameters
    ----------
    min_flow_px : float
        Update only if the flow ``|v|`` (px/frame) exceeds this. Below about half a
        pixel a KLT median flow's direction is off by several degrees (tracking noise,
        sub-pixel bias), and friction may have eaten the motion.
    min_command_px : float
        Update only if the command ``|c|`` (px/frame) exceeds this.
    min_quality : float
        Update only if the tracking quality (0..1) is at least this.
    angle : {"signed", "acos"}
        ``signed``: atan2 (ours); ``acos``: the paper's unsigned eq. (11), for comparison.
    """

    min_flow_px: float = Field(0.5, ge=0.0, allow_inf_nan=False)
    min_command_px: float = Field(0.5, ge=0.0, allow_inf_nan=False)
    min_quality: float = Field(0.0, ge=0.0, le=1.0)
    angle: AngleKind = "signed"


class IIRParams(MeasurementParams):
    """Parameters of :class:`IIREstimator`.

    Parameters
    ----------
    alpha : float
        Weight of the old estimate, ``0 <= alpha <= 1`` (paper: 1, 0.95, 0.75, 0.5).
    form : {"circular", "paper"}
        ``circular``: ``wrap(theta + (1 - alpha) wrap(z - theta))``;
        ``paper``: eq. (16), ``mod(alpha theta + (1 - alpha) z + pi, 2 pi) - pi``.
    theta0_rad : float
        Initial estimate.
    """

    alpha: float = Field(DEFAULT_ALPHA, ge=0.0, le=1.0)
    form: Literal["circular", "paper"] = "circular"
    theta0_rad: float = Field(0.0, allow_inf_nan=False)


class KalmanParams(MeasurementParams):
    """Parameters of :class:`KalmanEstimator` (eqs. (12)-(14) of the paper).

    Parameters
    ----------
    sigma_theta0_rad : float
        Initial standard deviation of the estimate (default pi: unknown).
    sigma_w_rad : float
        Process noise per frame, the random walk of the true angle.
    sigma_v_rad : float
        Measurement noise of one angle measurement.
    theta0_rad : float
        Initial estimate.
    adaptive_variance : bool
        Scale the measurement variance by flow length and tracking quality,
        ``R_eff = sigma_v^2 (ref_flow_px / |v|)^2 / max(quality, min_quality_weight)``:
        a flow vector with pixel noise ``s`` has angular noise ``~ s / |v|``.
    ref_flow_px : float
        Flow length at which ``R_eff = sigma_v^2`` (with full quality).
    min_quality_weight : float
        Floor on the quality in the variance, so a quality of 0 gives a large, finite R.
    """

    sigma_theta0_rad: float = Field(math.pi, gt=0.0, allow_inf_nan=False)
    sigma_w_rad: float = Field(0.01, gt=0.0, allow_inf_nan=False)
    sigma_v_rad: float = Field(0.3, gt=0.0, allow_inf_nan=False)
    theta0_rad: float = Field(0.0, allow_inf_nan=False)
    adaptive_variance: bool = False
    ref_flow_px: float = Field(2.0, gt=0.0, allow_inf_nan=False)
    min_quality_weight: float = Field(0.05, gt=0.0, le=1.0)


class OrientationEstimator(ABC):
    """Common interface: gate a measurement, measure the angle, fuse it.

    Subclasses implement :meth:`_fuse` and :meth:`reset`.
    """

    params: MeasurementParams

    def __init__(self, params: MeasurementParams) -> None:
        self.params = params
        self._theta_hat_rad = 0.0
        self._last_measurement_rad: float | None = None

    @property
    def theta_hat_rad(self) -> float:
        """Current estimate of the correction angle, rad, in ``[-pi, pi)``."""
        return self._theta_hat_rad

    @property
    def last_measurement_rad(self) -> float | None:
        """The last accepted measurement ``theta_meas``, rad; None before the first."""
        return self._last_measurement_rad

    @property
    def scale(self) -> float:
        """Learned gain: 1, these filters correct the rotation only."""
        return 1.0

    @property
    def anisotropy(self) -> float:
        """Learned anisotropy: 1, these filters correct the rotation only."""
        return 1.0

    def update(
        self,
        *,
        command_px: ArrayLike,
        flow_px: ArrayLike,
        valid: bool = True,
        quality: float = 1.0,
    ) -> bool:
        """Fuse one frame's measurement if it passes the gates.

        Keyword-only: :func:`angle_from_flow` takes the flow first, this the command
        first, and swapping the two silently measures ``+psi`` instead of ``-psi``.

        Parameters
        ----------
        command_px : array_like, shape (2,)
            Command ``c`` handed to ``J^+`` for the frame whose motion is ``flow_px``.
        flow_px : array_like, shape (2,)
            Observed image motion ``v`` over that frame, px.
        valid : bool
            Whether the tracker trusts this motion.
        quality : float
            Tracking quality in ``[0, 1]``.

        Returns
        -------
        bool
            True if the measurement was accepted and fused.
        """
        c = np.asarray(command_px, dtype=np.float64).reshape(-1)
        v = np.asarray(flow_px, dtype=np.float64).reshape(-1)
        if c.shape != (2,) or v.shape != (2,):
            raise ValueError(
                f"command_px and flow_px must have shape (2,), got {c.shape} and {v.shape}"
            )
        q = float(quality)
        if not (valid and math.isfinite(q) and all_finite(c) and all_finite(v)):
            return False
        flow_norm = math.hypot(v[0], v[1])
        p = self.params
        if flow_norm <= p.min_flow_px or math.hypot(c[0], c[1]) <= p.min_command_px:
            return False
        if q < p.min_quality:
            return False
        z = angle_from_flow(v, c, angle=p.angle)
        self._last_measurement_rad = z
        self._theta_hat_rad = float(wrap_angle(self._fuse(z, flow_norm, min(q, 1.0))))
        return True

    def correct(self, u_px: ArrayLike, jacobian: ArrayLike | None = None) -> NDArray[np.float64]:
        r"""The command handed to ``J^+`` for a wanted image motion ``u``.

        .. math:: c = R(\hat\theta)\, u

        Parameters
        ----------
        u_px : array_like, shape (2,)
            Wanted image motion, px.
        jacobian : array_like, shape (2, n), optional
            The ``J`` the command is handed to; not used here (the gain-compensating
            estimators' dither may read it, :meth:`continuum_servo.correction.
            CorrectionEstimator.correct`).

        Returns
        -------
        ndarray, shape (2,)
            Corrected command ``c``, px.
        """
        return rotate(u_px, self._theta_hat_rad)

    @abstractmethod
    def _fuse(self, z_rad: float, flow_norm_px: float, quality: float) -> float:
        """New estimate from the accepted measurement ``z_rad`` (finite)."""

    def reset(self) -> None:
        """Back to the initial state (estimate, variance, no measurement)."""
        self._theta_hat_rad = 0.0
        self._last_measurement_rad = None


class NoCorrection(OrientationEstimator):
    """No correction, ``theta_hat = 0`` always (the paper's ``alpha = 1``).

    Measurements still pass the gates and are recorded in
    :attr:`last_measurement_rad`, so a trial without correction logs what the
    correction would have been.
    """

    def _fuse(self, z_rad: float, flow_norm_px: float, quality: float) -> float:
        return 0.0


class IIREstimator(OrientationEstimator):
    r"""The converged Kalman filter as a first-order IIR filter with one parameter alpha.

    Circular form (default), an exponential average on the circle:

    .. math:: \hat\theta \leftarrow \operatorname{wrap}\big(\hat\theta
              + (1 - \alpha)\,\operatorname{wrap}(\theta_{meas} - \hat\theta)\big)

    Paper form (eq. (16) of Verghese et al.), kept for comparison:

    .. math:: \hat\theta \leftarrow \operatorname{mod}\big(\alpha\hat\theta
              + (1 - \alpha)\theta_{meas} + \pi,\ 2\pi\big) - \pi

    which averages the numbers, not the angles: with ``theta_hat`` at +179 deg and a
    measurement at -179 deg it jumps toward 0 by ``(1 - alpha) 358`` deg.
    """

    params: IIRParams

    def __init__(self, params: IIRParams | None = None) -> None:
        super().__init__(params or IIRParams())
        self.reset()

    def _fuse(self, z_rad: float, flow_norm_px: float, quality: float) -> float:
        a = self.params.alpha
        th = self._theta_hat_rad
        if self.params.form == "paper":
            return a * th + (1.0 - a) * z_rad
        return th + (1.0 - a) * float(wrap_angle(z_rad - th))

    def reset(self) -> None:
        super().reset()
        self._theta_hat_rad = float(wrap_angle(self.params.theta0_rad))


class KalmanEstimator(OrientationEstimator):
    r"""Scalar Kalman filter on a random-walk angle, with a wrapped innovation.

    Model (eqs. (12), (13)): :math:`\theta_t = \theta_{t-1} + w`,
    :math:`z_t = \theta_t + v`, :math:`w \sim N(0, \sigma_w^2)`, :math:`v \sim N(0, R)`.
    Per accepted measurement,

    .. math::
        M = P + \sigma_w^2, \quad K = \frac{M}{M + R}, \quad
        \hat\theta \leftarrow \operatorname{wrap}\big(\hat\theta
            + K\,\operatorname{wrap}(z - \hat\theta)\big), \quad P \leftarrow (1 - K) M

    Departure from the paper: its eq. (14) writes
    :math:`\hat\theta(t) = k\,\hat\theta(t-1) + (1 - k)\,\theta(t)` with the same
    :math:`k = M / (M + R)`, i.e. the gain on the *old estimate*. That trusts the prior
    most when it is least certain (``k -> 1`` for a large initial variance) and
    contradicts its own variance update; the standard filter above puts ``K`` on the
    innovation. Its steady state is the IIR filter with ``alpha = 1 - K_inf``
    (:func:`kalman_steady_state`). The time update runs once per accepted measurement
    (frames without a usable measurement carry no information about the angle).
    """

    params: KalmanParams

    def __init__(self, params: KalmanParams | None = None) -> None:
        super().__init__(params or KalmanParams())
        self.reset()

    @property
    def variance_rad2(self) -> float:
        """Posterior variance ``P`` of the estimate, rad^2."""
        return self._variance_rad2

    @property
    def last_gain(self) -> float | None:
        """Gain ``K`` of the last update; None before the first."""
        return self._last_gain

    def measurement_variance(self, flow_norm_px: float, quality: float) -> float:
        """``R`` for one measurement (rad^2): ``sigma_v^2``, or the adaptive form."""
        p = self.params
        r = p.sigma_v_rad**2
        if not p.adaptive_variance:
            return r
        ratio = p.ref_flow_px / flow_norm_px
        # products, not ** 2: a vanishing flow gives R = inf (no weight), not OverflowError
        return r * ratio * ratio / max(quality, p.min_quality_weight)

    def _fuse(self, z_rad: float, flow_norm_px: float, quality: float) -> float:
        m = self._variance_rad2 + self.params.sigma_w_rad**2
        k = m / (m + self.measurement_variance(flow_norm_px, quality))
        self._variance_rad2 = (1.0 - k) * m
        self._last_gain = k
        return self._theta_hat_rad + k * float(wrap_angle(z_rad - self._theta_hat_rad))

    def reset(self) -> None:
        super().reset()
        self._theta_hat_rad = float(wrap_angle(self.params.theta0_rad))
        self._variance_rad2 = self.params.sigma_theta0_rad**2
        self._last_gain: float | None = None


_RotationName = Literal["none", "iir", "kalman"]
EstimatorName = Literal[_RotationName, CorrectionName]
"""Every estimator :func:`make_estimator` builds, by name: the one list, fixed here and
in :mod:`continuum_servo.correction` (nothing is added as modules import)."""
ESTIMATOR_NAMES: tuple[str, ...] = get_args(_RotationName)
"""The rotation estimators (the paper's filters)."""
ALL_ESTIMATOR_NAMES: tuple[str, ...] = get_args(EstimatorName)
"""Every estimator :func:`make_estimator` builds, the gain-compensating ones last."""
_REGISTRY: dict[str, tuple[type[MeasurementParams], type[OrientationEstimator]]] = {
    "none": (MeasurementParams, NoCorrection),
    "iir": (IIRParams, IIREstimator),
    "kalman": (KalmanParams, KalmanEstimator),
}  # keyed by ESTIMATOR_NAMES (tests/test_correction.py checks it)


def make_estimator(name: str, **params: Any) -> OrientationEstimator | CorrectionEstimator:
    """Build an estimator by name.

    Parameters
    ----------
    name : {"none", "iir", "kalman", "vector", "affine", "auto"}
        The last three learn gain too (:mod:`continuum_servo.correction`).
    **params
        Fields of :class:`MeasurementParams`, :class:`IIRParams`,
        :class:`KalmanParams` or the correction estimators' parameter models
        respectively, e.g. ``alpha=0.95``.

    Returns
    -------
    OrientationEstimator or CorrectionEstimator

    Raises
    ------
    InputError
        One line naming the estimator and the field for an unknown name, an unknown
        parameter or an out-of-range value.
    """
    if name in CORRECTION_NAMES:
        return make_correction_estimator(name, **params)
    try:
        params_model, cls = _REGISTRY[name]
    except KeyError:
        raise InputError(
            f"estimator: unknown name {name!r} (expected one of {', '.join(ALL_ESTIMATOR_NAMES)})"
        ) from None
    return cls(model_from_mapping(params_model, params, f"estimator {name!r}"))
