r"""Estimators of the full image correction: rotation, gain and anisotropy of ``v = M c``.

The paper's filters (:mod:`continuum_servo.adaptation`) learn only the angle of
``M = J_* J^+``; the plant also scales (capstan gain 0.5 to 0.7 on the presets) and, on
rigs whose tendon pairs differ, stretches one direction more than the other. The three
estimators here learn more of ``M`` and hand the controller the command that undoes it
(:meth:`CorrectionEstimator.correct`):

``vector``
    The least-squares similarity ``v ~ m c``, ``m = s e^{i psi}`` in complex notation
    (``z = x + i y``), by weighted Procrustes with forgetting per pixel of commanded
    travel (:class:`VectorEstimator`); ``c = u / m = R(theta_hat) u / s_hat``.
``affine``
    Recursive least squares on the full 2 x 2 ``M`` with the same forgetting, bounded in
    condition number (:class:`AffineEstimator`); ``c = M_hat^-1 u``, regularised.
``auto``
    A Kalman filter on ``m`` that tunes itself: the measurement noise of windows of
    moves by residual covariance matching, of a dither measurement from its own fit's
    residuals, the process noise by the innovations' whiteness (:class:`AutoEstimator`);
    no alpha to choose.

All three share one measurement path (:class:`CorrectionEstimator.update`): per-frame
pairs ``(c_k, v_k)`` are summed over a short window (:class:`MeasurementWindow`; a
window also closes where the command reverses) because the tip's jitter and the
backlash's dead band enter a displacement once, not once per frame, and the window's
travel is ``sum |c_k|``. They also drive :class:`~continuum_servo.excitation.Dither`
(on by default, ``excitation=false`` turns it off): a window that holds dithered frames
teaches the rotation only, since the dead band shrinks the dither's flow and would bias
the gain low. No NaN or inf ever reaches an estimate (``update`` discards any step that
would produce one).

Sign conventions as in :mod:`continuum_servo.adaptation`: ``theta_hat = -psi`` is the
angle that rotates the observed flow onto the command.
"""

from __future__ import annotations

import cmath
import math
from abc import ABC, abstractmethod
from dataclasses import dataclass, replace
from typing import Annotated, Any, Literal, get_args

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, FiniteFloat, field_validator, model_validator

from continuum_servo.config import FrozenModel, model_from_mapping
from continuum_servo.errors import InputError
from continuum_servo.excitation import Dither, DitherParams, SquareMeasurement
from continuum_servo.geometry import polar_parts, wrap_angle

__all__ = [
    "CORRECTION_NAMES",
    "AffineEstimator",
    "AffineParams",
    "AutoEstimator",
    "AutoParams",
    "CorrectionEstimator",
    "CorrectionName",
    "CorrectionParams",
    "MeasurementWindow",
    "VectorEstimator",
    "VectorParams",
    "WindowPair",
    "make_correction_estimator",
    "tendon_pair_axes",
]


def _cplx(vec: NDArray[np.float64]) -> complex:
    return complex(float(vec[0]), float(vec[1]))


def _vec(z: complex) -> NDArray[np.float64]:
    return np.array([z.real, z.imag])


WidthPx = Annotated[float, Field(ge=0.0, le=1e4, allow_inf_nan=False)]
"""A candidate dead-band width, px of command."""
TAKE_UP_WIDTHS_PX: tuple[float, ...] = (0.0, 8.0, 16.0, 24.0, 32.0, 48.0, 64.0, 96.0)
"""``auto``'s candidate dead-band widths, px of command (:class:`PlayModel`): 0 (none) to
96, past the widest of the presets (two-bend's pairs: about 58 px of backlash and
hysteresis, +-30 % per tendon)."""


@dataclass(frozen=True)
class WindowPair:
    """A closed measurement window: summed command and flow, travel, dither flag.

    Attributes
    ----------
    command_px, flow_px : ndarray, shape (2,)
        ``C = sum c_k`` and ``V = sum v_k`` over the window's frames, px.
    travel_px : float
        ``sum |c_k|``, the commanded path length, px.
    dithered : bool
        Whether it is a dither measurement (:class:`MeasurementWindow`).
    frames : int
        Frame pairs summed.
    gain : float
        For a dither measurement, ``sqrt|det(A B^-1)|``: the gain of its least-squares
        map (shrunk by the dead band); 1 for a window of moves.
    noise_px2 : float
        For a dither measurement, the residual variance per axis of one frame's flow
        about its least-squares map, ``sigma^2 = (sum |v_k|^2 - tr(A B^-1 A^T)) /
        (2 n - 4)``, px^2 (:class:`MeasurementWindow`); 0 (unknown) for a window of moves.
    taken_up : bool
        A window of moves made while a command axis was crossing its dead band
        (:class:`PlayModel`): its motion is shrunk and bent.
    engaged_px : ndarray, shape (2,), or None
        The part of ``C`` that left the dead bands (:class:`PlayModel`).
    angle_rad, angle_var_rad2 : float or None
        A dither measurement fitted with its lag (``dither_fit="position_lag"``,
        :func:`dither_direction_angle`): the rotation its columns' directions read and
        its variance, rad and rad^2; None otherwise.
    """

    command_px: NDArray[np.float64]
    flow_px: NDArray[np.float64]
    travel_px: float
    dithered: bool
    frames: int
    gain: float = 1.0
    noise_px2: float = 0.0
    taken_up: bool = False
    engaged_px: NDArray[np.float64] | None = None
    angle_rad: float | None = None
    angle_var_rad2: float | None = None


def dither_direction_angle(
    in_phase: NDArray[np.float64],
    in_phase_var: NDArray[np.float64],
    quadrature: NDArray[np.float64] | None = None,
    quadrature_var: NDArray[np.float64] | None = None,
    axis_angles_rad: tuple[float, float] = (0.0, 0.5 * math.pi),
) -> tuple[float, float] | None:
    r"""The rotation read from a dither map's columns' directions, with its variance.

    Per command axis ``j`` (a tendon pair) the tip answers the dither along one image
    direction, the plant's column ``M e_j``: the pair's dead band and the motors' lag
    shrink and delay its response, they do not turn it. The in-phase column ``m_j``
    of the fit (and, if given, the lag's column ``q_j``, whose sign is minus the
    direction for a lag) lies along it, so the direction is the principal axis

    .. math:: u_j = \operatorname{argmax}_{|u| = 1}\;
              \frac{(u^\top m_j)^2}{\sigma_{m,j}^2} + \frac{(u^\top q_j)^2}{\sigma_{q,j}^2}

    (``m_j`` itself without ``q_j``), oriented along ``m_j / sigma_m - q_j / sigma_q``,
    and axis ``j``'s angle is ``a_j = arg u_j - beta_j``, ``beta_j`` the direction in
    the image that the command axis ``j`` points along (``j pi / 2`` for the image's
    own axes; the tendon pairs' directions, :func:`tendon_pair_axes`, for
    ``dither_axes="tendons"``). Its information is the
    debiased signal-to-noise :math:`P_j = |m_j|^2 / \sigma_{m,j}^2 + |q_j|^2 /
    \sigma_{q,j}^2 - n_j` (``n_j`` = 2 or 4: the noise's own share), and the angle is
    the circular mean :math:`\arg \sum_j P_j e^{i a_j}`, variance :math:`1 / \sum_j
    P_j`: the axis whose dead band lets more through decides, and the column lengths,
    which are the dead bands' and not the plant's, do not enter.

    Parameters
    ----------
    in_phase : ndarray, shape (2, 2)
        Columns ``m_j``, px of tip per px of command.
    in_phase_var : ndarray, shape (2,)
        Variance per component of each ``m_j``.
    quadrature : ndarray, shape (2, 2), optional
        Columns ``q_j`` in the same units (the lag's coefficients times ``2 pi / N``).
    quadrature_var : ndarray, shape (2,), optional
        Variance per component of each ``q_j``.
    axis_angles_rad : tuple of float
        ``(beta_0, beta_1)``, rad.

    Returns
    -------
    tuple of float or None
        ``(angle_rad, variance_rad2)``; None where no column has signal above its noise
        or a value is not finite.
    """
    angles, infos = [], []
    for j in range(2):
        m_j, v_m = in_phase[:, j], float(in_phase_var[j])
        if quadrature is None or quadrature_var is None:
            q_j, v_q = np.zeros(2), 1.0
        else:
            q_j, v_q = quadrature[:, j], float(quadrature_var[j])
        if not (v_m > 0.0 and v_q > 0.0):
            return None
        scatter = np.outer(m_j, m_j) / v_m + np.outer(q_j, q_j) / v_q
        if not np.all(np.isfinite(scatter)):
            return None
        u = np.linalg.eigh(scatter)[1][:, 1]
        if float(u @ m_j) / math.sqrt(v_m) - float(u @ q_j) / math.sqrt(v_q) < 0.0:
            u = -u
        own_noise = 2.0 if quadrature is None else 4.0
        info = float(m_j @ m_j) / v_m + float(q_j @ q_j) / v_q - own_noise
        if info > 0.0:
            angles.append(math.atan2(u[1], u[0]) - axis_angles_rad[j])
            infos.append(info)
    if not infos:
        return None
    z = sum(w * cmath.exp(1j * a) for w, a in zip(infos, angles, strict=True))
    if z == 0:
        return None
    return float(wrap_angle(cmath.phase(z))), 1.0 / sum(infos)


def tendon_pair_axes(jacobian: ArrayLike | None) -> NDArray[np.float64] | None:
    r"""The image directions of the 4-tendon layout's two antagonistic pairs, unit columns.

    Column ``j`` is :math:`b_j = J (e_j - e_{j+2}) / |J (e_j - e_{j+2})|`, the image
    motion the controller's ``J`` predicts for pair ``j`` (tendon ``j`` pulled, its
    antagonist ``j + 2`` released). A command along ``b_j`` moves that pair alone:
    ``J^+ J (e_j - e_{j+2})`` is ``e_j - e_{j+2}`` projected on ``J``'s row space, which
    for the model Jacobian (``J = L T A^+``) is the span of ``A``'s columns, where it
    lies already. The image axes are the pairs' only where ``J`` maps them there; at the
    presets' converged poses they are a few degrees off (measured in docs/method.md), and
    a dither along the image axes then moves both pairs, each through its own dead band.

    Parameters
    ----------
    jacobian : array_like, shape (2, 4), or None
        The controller's ``J`` for this frame, px/mm.

    Returns
    -------
    ndarray, shape (2, 2), or None
        ``[b_0, b_1]``; None for no ``J``, a ``J`` of another shape (no antagonistic
        pairs to excite one at a time), or pairs whose directions are not finite or
        less than 10 deg apart.
    """
    if jacobian is None:
        return None
    jac = np.asarray(jacobian, dtype=np.float64)
    if jac.shape != (2, 4) or not np.all(np.isfinite(jac)):
        return None
    axes = jac[:, :2] - jac[:, 2:]
    norms = np.linalg.norm(axes, axis=0)
    if not np.all(norms > 0.0):
        return None
    axes = axes / norms
    if not abs(float(np.linalg.det(axes))) > math.sin(math.radians(10.0)):
        return None
    return axes


PLAY_FRACTIONS: tuple[float, ...] = (0.0, 0.5, 0.7, 0.8, 0.85, 0.9, 0.93, 0.96, 0.98)
"""``dither_fit="position_play"``'s candidate half-widths of each axis's play, as fractions
of that axis's command amplitude over the measurement (0: the linear map)."""


def periodic_play(x: NDArray[np.float64], half_width: float) -> NDArray[np.float64]:
    r"""A play (backlash) operator's output along a periodic input, shape (n,).

    :math:`y_k = \operatorname{clip}(y_{k-1},\; x_k - r,\; x_k + r)`, started where a
    periodic input puts it. ``x`` spans two periods (a dither measurement's two
    cycles) of an input that may drift: one pass over it sets the element (an input
    that spans more than ``2 r`` leaves it where the last extreme pushed it, whatever
    its start), and the second pass starts from that end state less the input's drift
    over the window, :math:`\delta = 2\,\overline{x_{k+P} - x_k}` (``P = n // 2``),
    so that it continues the input as :math:`x_{k+n} = x_k + \delta`. ``r = 0`` returns
    ``x``.

    Parameters
    ----------
    x : ndarray, shape (n,)
        The input (a dither measurement's summed command along one axis), px.
    half_width : float
        ``r``, px.
    """
    if half_width <= 0.0:
        return x.copy()
    period = len(x) // 2
    drift = 2.0 * float(np.mean(x[period:] - x[: len(x) - period])) if period else 0.0
    xs = x.tolist()
    y = xs[0]
    for xk in xs:
        y = min(max(y, xk - half_width), xk + half_width)
    y -= drift
    out = []
    for xk in xs:
        y = min(max(y, xk - half_width), xk + half_width)
        out.append(y)
    return np.array(out)


def _position_design(
    axes_cols: NDArray[np.float64], d: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """The position fit's regressors ``[X, dD, 1, k]``, shape (n, p).

    ``X`` the axes' columns (the summed command ``D``, or its plays), then the per-frame
    command ``dD`` when ``d`` is given (the lag model's), an offset and a centred drift.
    """
    n = len(axes_cols)
    k = np.arange(n, dtype=np.float64)
    lag = [] if d is None else [np.diff(d, axis=0, prepend=np.zeros((1, 2)))]
    return np.column_stack([axes_cols, *lag, np.ones(n), k - k.mean()])


def _inv_or_none(x: NDArray[np.float64]) -> NDArray[np.float64] | None:
    """``(X^T X)^-1`` of a design ``X`` (None if singular)."""
    try:
        return np.linalg.inv(x.T @ x)
    except np.linalg.LinAlgError:
        return None


def _bic(x: NDArray[np.float64], y: NDArray[np.float64]) -> float:
    """Bayesian information criterion of the least-squares fit ``y ~ x`` (inf if singular)."""
    coef, _, rank, _ = np.linalg.lstsq(x, y, rcond=None)
    if rank < x.shape[1]:
        return math.inf
    n = y.size
    rss = float(np.sum((y - x @ coef) ** 2))
    return n * math.log(max(rss, 1e-300) / n) + y.shape[1] * x.shape[1] * math.log(n)


def _play_design(
    d: NDArray[np.float64], y: NDArray[np.float64]
) -> tuple[NDArray[np.float64], bool]:
    r"""``dither_fit="position_play"``'s regressors: the model the positions choose.

    Candidates, for the summed command ``D`` (n, 2) along the command axes and the
    summed flow ``y`` (n, 2): the lag
    model ``[D, c, 1, k]`` of ``position_lag``, and the play models ``[y_0, y_1, 1, k]``
    with ``y_j`` the play of ``D_j`` of half-width ``f_j A_j`` (:func:`periodic_play`,
    ``A_j`` half the range of ``D_j``, ``f_j`` in :data:`PLAY_FRACTIONS`). The one
    chosen has the least Bayesian information criterion over the ``2 n`` position
    components, :math:`2 n \log(\mathrm{RSS} / 2 n) + p \log(2 n)` (``p`` = 2 x its
    columns), so the play's extra freedom is paid for. Returned with the axes' columns
    first, and whether a play model was chosen.
    """
    amp = 0.5 * np.ptp(d, axis=0)
    plays = [[periodic_play(d[:, j], f * amp[j]) for f in PLAY_FRACTIONS] for j in range(2)]
    cands = [_position_design(d, d)]
    cands += [_position_design(np.column_stack([y0, y1])) for y0 in plays[0] for y1 in plays[1]]
    best = min(range(len(cands)), key=lambda i: _bic(cands[i], y))
    return cands[best], best > 0


class PlayModel:
    r"""Where each command axis is in its dead band, the band's width learnt from the flow.

    The tendon pairs of the 4-tendon layout move along the command's image axes (the
    model Jacobian's pair directions), and each pair has a dead band (backlash plus the
    hysteresis ramp) that the plant crosses after every reversal before the tip follows.
    Per axis ``j`` and candidate width ``w`` this keeps the summed command
    :math:`x_j = \sum_k c_{k,j}` and a play element centred at the start, as the
    plant's friction is, whose output steps are the command's *engaged* part:

    .. math:: y_j \leftarrow \operatorname{clip}(y_j,\; x_j - w/2,\; x_j + w/2),
              \qquad e_k = \Delta y

    The width in use is the candidate whose engaged commands explain the flows best by
    a similarity (rotation and gain, the Procrustes residual
    :math:`\sum |v|^2 - |\sum \bar e v|^2 / \sum |e|^2` over every frame so far): the
    band is a property of the rig (5 to 80 px of command on the presets), not a tuning,
    so it is measured, not set. Before any axis leaves the widest band, width 0 (the
    raw command) explains the flow best, so nothing is assumed at the start.

    Parameters
    ----------
    widths_px : tuple of float
        Candidate full widths ``w``, px of command (empty: off, ``e = c``).
    """

    def __init__(self, widths_px: tuple[float, ...]) -> None:
        self.widths_px = np.asarray(widths_px, dtype=np.float64)
        k = len(self.widths_px)
        self._x = np.zeros(2)
        self._y = np.zeros((k, 2))
        self._see = np.zeros(k)
        self._sev = np.zeros(k, dtype=complex)
        self._svv = 0.0
        self._best = int(np.argmin(self.widths_px)) if k else 0
        self.last_engaged_px = np.zeros(2)

    @property
    def width_px(self) -> float:
        """The width in use, px (0 when off)."""
        return float(self.widths_px[self._best]) if len(self.widths_px) else 0.0

    def advance(self, command_px: NDArray[np.float64], flow_px: NDArray[np.float64]) -> bool:
        """Add one frame's pair; True if its command was mostly inside the band in use.

        The frame's engaged command (the band in use) is :attr:`last_engaged_px`.
        """
        if not len(self.widths_px):
            self.last_engaged_px = command_px
            return False
        half = 0.5 * self.widths_px[:, None]
        y0 = self._y
        self._x = self._x + command_px
        self._y = np.clip(y0, self._x - half, self._x + half)
        steps = self._y - y0
        self.last_engaged_px = steps[self._best]
        v = complex(flow_px[0], flow_px[1])
        e = steps[:, 0] + 1j * steps[:, 1]
        self._see += np.abs(e) ** 2
        self._sev += np.conj(e) * v
        self._svv += abs(v) ** 2
        with np.errstate(divide="ignore", invalid="ignore"):
            resid = self._svv - np.where(self._see > 0, np.abs(self._sev) ** 2 / self._see, 0.0)
        self._best = int(np.argmin(resid))  # the first of equals: the narrowest
        travel = math.hypot(command_px[0], command_px[1])
        return math.hypot(*self.last_engaged_px) < 0.5 * travel


class MeasurementWindow:
    r"""Sums consecutive frame pairs ``(c_k, v_k)`` into displacements over a window.

    A window of moves closes after ``frames`` pairs, or before a pair whose command
    points against the window's summed command (a reversal: the backlash takes up a
    dead band there, and summing across it would cancel commanded travel that moved
    nothing). After a reversal of the per-frame command (``c_k . c_{k-1} < 0``) and at
    the start, the first ``settle_px`` of commanded travel are not measured at all:
    there the backlash is being taken up, the tendon pairs re-engage one after the
    other, and the tip moves less than commanded and in a bent direction.

    Dithered pairs go to a separate least-squares accumulator over ``dither_frames``
    pairs (a pair of dither cycles, one of each sense),
    :math:`A = \sum_k v_k c_k^\top`, :math:`B = \sum_k c_k c_k^\top`, closed as two
    equivalent pairs ``C_i = sqrt(b_i) e_i``, ``V_i = A B^-1 C_i`` (``B = sum b_i e_i
    e_i^T``), which carry exactly the same sums: over equal numbers of frames of each
    sense the phase lag of the tip's circle cancels, whereas the angle of a short
    window inside one cycle carries it, and a circle excites both directions. A dither
    run that stops before ``dither_frames`` is dropped.

    Parameters
    ----------
    frames : int
        Pairs per window of moves (1: every frame is its own measurement).
    dither_frames : int
        Dithered pairs per dither measurement.
    settle_px : float
        Commanded travel skipped after a reversal, px.
    take_up_widths_px : tuple of float
        Candidate dead-band widths of the take-up model (:class:`PlayModel`).
    dither_fit : {"flow", "position", "position_lag", "position_play"}
        ``flow``: the sums above, over per-frame commands and flows. ``position``: the
        same map fitted between the summed command and the summed flow since the
        measurement's first frame, ``P_k = m D_k + b + delta k`` (an offset and a drift
        beside it, which take up the loop's own slow motion), so that the tip's
        jitter, white in position, is not differenced into every frame's flow at twice
        its variance while the dither's flow is ``2 pi / N`` of its excursion (at the
        dither's ``E* = 0.5`` px the flow's fit has no signal above its own noise on the
        presets). The pairs handed on carry ``B`` as the positions' command scatter
        after the offset and the drift, and ``sigma^2`` as the positions' residual
        variance (``2 n - 8`` degrees of freedom). ``position_lag``: the per-frame
        command ``c_k`` beside them, ``P_k = m D_k + Q c_k + b + delta k``, so the lag
        of the tip behind the command (the motors' and the dead band's) is fitted, not
        left in ``m``; the pairs then also carry the angle of ``m``'s columns'
        directions (:func:`dither_direction_angle`) and its variance (``2 n - 12``
        degrees of freedom). ``position_play``: as ``position_lag``, but the map is
        fitted to each axis's play of its summed command where that explains the
        positions better (:func:`_play_design`): past the amplitude that just clears a
        tendon's dead band the tip follows the command only near its extremes, which a
        linear map with a lag reads degrees off when the two cycles' amplitudes differ
        (an option, docs/results.md, "Session 9: what biases the dither's readings").
    dither_quadrature : bool
        ``position_lag``: read the directions from ``Q`` as well as ``m``.
    """

    def __init__(
        self,
        frames: int,
        dither_frames: int,
        settle_px: float = 0.0,
        *,
        take_up_widths_px: tuple[float, ...] = (),
        dither_fit: Literal["flow", "position", "position_lag", "position_play"] = "flow",
        dither_quadrature: bool = False,
    ) -> None:
        self.frames = frames
        self.dither_quadrature = dither_quadrature
        self.dither_fit = dither_fit
        self.dither_frames = dither_frames
        self.settle_px = settle_px
        self._since_reversal_px = 0.0
        self._last_command: NDArray[np.float64] | None = None
        self.play = PlayModel(take_up_widths_px)
        self.clear()

    def clear(self) -> None:
        """Drop the open window (after a frame that could not be used)."""
        self._clear_moves()
        self._clear_dither()

    def _clear_moves(self) -> None:
        self._c = np.zeros(2)
        self._v = np.zeros(2)
        self._travel = 0.0
        self._n = 0
        self._taking_up = False
        self._e = np.zeros(2)

    def _clear_dither(self) -> None:
        self._a = np.zeros((2, 2))
        self._b = np.zeros((2, 2))
        self._vv = 0.0
        self._d_travel = 0.0
        self._nd = 0
        self._d_pos: list[NDArray[np.float64]] = []  # position fit: (D_k, P_k) per frame
        self._d_cum = np.zeros(4)
        self._d_axes = np.zeros((2, 2))  # summed command axes of the dithered frames

    def _close_dither(self) -> list[WindowPair]:
        if self.dither_fit != "flow":
            return self._close_dither_positions()
        b_vals, b_vecs = np.linalg.eigh(self._b)
        pairs = []
        if b_vals[0] > 1e-9 * b_vals[1] and np.all(np.isfinite(self._a)):
            m = self._a @ np.linalg.inv(self._b)
            share = self._d_travel / 2.0
            gain = math.sqrt(abs(float(np.linalg.det(m))))
            dof = max(2 * self._nd - 4, 1)
            noise = max(self._vv - float(np.trace(m @ self._a.T)), 0.0) / dof
            for b_i, e_i in zip(b_vals, b_vecs.T, strict=True):
                c = math.sqrt(b_i) * e_i
                pairs.append(WindowPair(c, m @ c, share, True, self._nd // 2, gain, noise))
        self._clear_dither()
        return pairs

    def _close_dither_positions(self) -> list[WindowPair]:
        """Close a dither measurement fitted on positions (``dither_fit="position"``)."""
        pairs = []
        n = len(self._d_pos)
        rows = np.array(self._d_pos)
        play = self.dither_fit == "position_play"
        lag = play or self.dither_fit == "position_lag"  # both read directions
        if n >= (12 if lag else 6) and np.all(np.isfinite(rows)):
            d = rows[:, :2]
            y = rows[:, 2:]
            x, played = (
                _play_design(d, y) if play else (_position_design(d, d if lag else None), False)
            )
            cov = _inv_or_none(x)
            if cov is None:
                self._clear_dither()
                return pairs
            coef = cov @ (x.T @ y)
            resid = y - x @ coef
            m = coef[:2].T
            # the commands' scatter after offset and drift (a play model's too: its pairs
            # carry the commands' size, and the map of the plays' outputs)
            scatter = _inv_or_none(_position_design(d)) if played else cov
            if scatter is None:
                self._clear_dither()
                return pairs
            b = np.linalg.inv(scatter[:2, :2])
            b = 0.5 * (b + b.T)
            b_vals, b_vecs = np.linalg.eigh(b)
            if b_vals[0] > 1e-9 * b_vals[1] and np.all(np.isfinite(m)):
                share = self._d_travel / 2.0
                gain = math.sqrt(abs(float(np.linalg.det(m))))
                noise = float(np.sum(resid**2)) / max(2 * n - 2 * x.shape[1], 1)
                angle: tuple[float, float] | None = None
                if lag:
                    kappa = 2.0 * math.pi / max(self.dither_frames // 2, 1)
                    axes: tuple[float, float] = (0.0, 0.5 * math.pi)
                    if np.any(self._d_axes):  # the mean direction of each command axis
                        a = self._d_axes
                        axes = (math.atan2(a[1, 0], a[0, 0]), math.atan2(a[1, 1], a[0, 1]))
                    quadrature = self.dither_quadrature and not played  # the lag model's
                    angle = dither_direction_angle(
                        m,
                        noise * np.diag(cov)[:2],
                        kappa * coef[2:4].T if quadrature else None,
                        noise * kappa**2 * np.diag(cov)[2:4],
                        axes,
                    )
                    if angle is None:
                        self._clear_dither()
                        return pairs
                for b_i, e_i in zip(b_vals, b_vecs.T, strict=True):
                    c = math.sqrt(b_i) * e_i
                    pair = WindowPair(c, m @ c, share, True, self._nd // 2, gain, noise)
                    if angle is not None:
                        pair = replace(pair, angle_rad=angle[0], angle_var_rad2=angle[1])
                    pairs.append(pair)
        self._clear_dither()
        return pairs

    def _close_moves(self) -> WindowPair:
        pair = WindowPair(
            self._c.copy(),
            self._v.copy(),
            self._travel,
            False,
            self._n,
            taken_up=self._taking_up,
            engaged_px=self._e.copy(),
        )
        self._clear_moves()
        return pair

    def add(
        self,
        command_px: NDArray[np.float64],
        flow_px: NDArray[np.float64],
        dithered: bool,
        measure: bool = True,
        axes: NDArray[np.float64] | None = None,
    ) -> list[WindowPair]:
        """Add one frame pair; return the windows it closed (zero, one or two).

        ``measure=False``: the pair is not measured here (a ``square`` dither's frame,
        which the dither measures itself); it only closes the open window of moves.
        ``axes`` (shape (2, 2), unit columns; ``dither_fit="position_lag"`` only): a
        dithered pair's command axes (:func:`tendon_pair_axes`): its command enters the
        dither's fit as its coordinates ``w = [b_0 b_1]^-1 c`` along them, and the
        columns' directions are read against the axes' mean directions over the
        measurement (:func:`dither_direction_angle`).
        """
        closed = []
        travel = math.hypot(command_px[0], command_px[1])
        taking_up = self.play.advance(command_px, flow_px)
        if not measure:
            if self._n:
                closed.append(self._close_moves())
            self._clear_dither()
            self._last_command = None
            return closed
        if dithered:
            if self._n:
                closed.append(self._close_moves())
            fit_c = command_px
            if axes is not None:
                fit_c = np.linalg.solve(axes, command_px)
                self._d_axes = self._d_axes + axes
            self._a += np.outer(flow_px, fit_c)
            self._b += np.outer(fit_c, fit_c)
            self._vv += float(flow_px @ flow_px)
            self._d_travel += travel
            self._nd += 1
            if self.dither_fit != "flow":
                self._d_cum = self._d_cum + np.concatenate([fit_c, flow_px])
                self._d_pos.append(self._d_cum)
            if self._nd >= self.dither_frames:
                closed += self._close_dither()
            return closed
        self._clear_dither()
        last, self._last_command = self._last_command, command_px.copy()
        if last is not None and float(command_px @ last) < 0.0:
            self._since_reversal_px = 0.0
        self._since_reversal_px += travel
        if self._since_reversal_px <= self.settle_px:
            self._clear_moves()
            return closed
        reversed_ = self._n and float(command_px @ self._c) < 0.0
        if reversed_ or (self._n and taking_up != self._taking_up):
            closed.append(self._close_moves())
        self._taking_up = taking_up
        self._e += self.play.last_engaged_px
        self._c += command_px
        self._v += flow_px
        self._travel += travel
        self._n += 1
        if self._n >= self.frames:
            closed.append(self._close_moves())
        return closed


class CorrectionParams(FrozenModel):
    """Measurement and excitation parameters shared by ``vector``, ``affine``, ``auto``.

    Parameters
    ----------
    window_frames : int
        Frames summed into one measurement (:class:`MeasurementWindow`).
    settle_px : float
        Commanded travel not measured after a reversal and at the start, px (0 by
        default: at the start the estimate is what is unknown, and the first frames'
        measurements are what turns the loop toward the target).
    take_up_widths_px : tuple of float
        Candidate widths of the tendon pairs' dead bands, px of command (:class:`PlayModel`;
        empty, the default here: no take-up model, every window is engaged). With
        candidates, a window of moves made while an axis carrying its command was inside
        the band (the learnt width) is marked ``taken_up``; ``vector`` and ``affine`` drop
        those, ``auto`` weighs them by ``take_up_noise_deg``.
    min_command_px : float
        A window is used only if its summed command ``|C|`` exceeds this, px.
    min_flow_px : float
        ... and its summed flow ``|V|`` exceeds this (0: least squares needs no flow
        gate, and one would bias the gain up by dropping the frames friction ate).
    min_gain : float
        A window of moves whose flow is shorter than ``min_gain |M_hat C|`` is not used:
        the dead band ate most of it (the first frames after a start or a reversal move
        the tip by 0.01 to 0.05 of the command on the presets, and the small moves that
        re-centre a drifting target 0.3 of the learned gain), and what it shows is the
        backlash's take-up, in which the tendon pairs re-engage one after the other and
        the motion is bent, not the engaged map the correction has to undo.
    min_quality : float
        Frames whose tracking quality is below this are not used.
    max_motion_px : float
        A frame whose command or flow is longer than this (px) is not a motion of the
        tip (no camera frame moves that far): it is dropped, which also keeps every
        product finite.
    theta0_rad, scale0 : float
        Initial correction angle and gain (``M_0 = s_0 R(-theta_0)``).
    scale_min, scale_max : float
        Bounds on the learned gain (on each singular value for ``affine``), so a
        wrong early estimate cannot multiply a command by more than ``1 / scale_min``
        (0.4 to 2.5: the presets' gains are 0.5 to 0.95; the first frames, whose flow
        the backlash and the motors' lag shrink, would otherwise drive it to ~0.1 and
        the command to ten times the step).
    excitation : bool
        Run the :class:`~continuum_servo.excitation.Dither` near the target.
    dither : DitherParams
        Its parameters (on the command line ``dither.period_frames=...``).
    dither_fit : {"flow", "position", "position_lag", "position_play"}
        How a circle dither's measurement is fitted (:class:`MeasurementWindow`):
        ``flow`` (``vector``, ``affine``), ``position``, ``position_lag`` (``auto``'s
        until session 9): on positions with the per-frame command beside them, the angle
        read from the columns' directions (:func:`dither_direction_angle`), or
        ``position_play`` (``auto``'s default): the same with each axis's play of its
        command where the positions choose it.
    dither_quadrature : bool
        ``position_lag``: read the directions from the lagging part of the response as
        well (False, the default: measured 11 to 25 deg off the probe on one command
        axis of the bent presets, docs/method.md).
    dither_columns : {"model", "fitted"}
        ``model`` (default): a dither map's column lengths taken from ``M_hat``
        (:meth:`CorrectionEstimator._dither_directions`); ``fitted``: the map as fitted,
        its polar rotation read (:meth:`CorrectionEstimator._fitted_dither_pairs`).
    dither_axes : {"image", "tendons"}
        The command axes a dither measurement is fitted along and its columns read
        against: ``image`` (the default; ``auto``'s is ``tendons``), the image's x
        and y; ``tendons`` (with ``dither_fit="position_play"``), the tendon pairs'
        image directions under the controller's ``J`` (:func:`tendon_pair_axes`, handed to
        :meth:`CorrectionEstimator.correct`; the image axes for a frame without a usable
        ``J``): each dithered command enters the fit as its coordinates along them, so
        each axis's column is one pair's response. The dither itself runs along the
        image axes either way. Needs ``dither_fit`` ``position_lag`` or
        ``position_play``; a ``square`` dither's measurement is its own
        (:meth:`Dither.take_measurement`), fitted along the image axes.
    """

    window_frames: int = Field(4, ge=1, le=1000)
    settle_px: float = Field(0.0, ge=0.0, le=1e4)
    take_up_widths_px: tuple[WidthPx, ...] = Field((), max_length=32)
    min_command_px: float = Field(0.5, ge=0.0, allow_inf_nan=False)
    min_flow_px: float = Field(0.0, ge=0.0, allow_inf_nan=False)
    min_gain: float = Field(0.4, ge=0.0, le=1.0)
    min_quality: float = Field(0.0, ge=0.0, le=1.0)
    max_motion_px: float = Field(1000.0, gt=0.0, le=1e6)
    theta0_rad: float = Field(0.0, allow_inf_nan=False)
    scale0: float = Field(1.0, gt=0.0, allow_inf_nan=False)
    scale_min: float = Field(0.4, gt=0.0, allow_inf_nan=False)
    scale_max: float = Field(2.5, gt=0.0, allow_inf_nan=False)
    excitation: bool = True
    dither: DitherParams = DitherParams()
    dither_fit: Literal["flow", "position", "position_lag", "position_play"] = "flow"
    dither_quadrature: bool = False
    dither_columns: Literal["model", "fitted"] = "model"
    dither_axes: Literal["image", "tendons"] = "image"

    @model_validator(mode="after")
    def _scale_bounds(self) -> CorrectionParams:
        if not self.scale_min <= self.scale0 <= self.scale_max:
            raise ValueError("need scale_min <= scale0 <= scale_max")
        tendons = self.dither_axes == "tendons"
        if tendons and self.dither_fit not in ("position_lag", "position_play"):
            raise ValueError(
                "dither_axes 'tendons' needs dither_fit 'position_lag' or 'position_play'"
            )
        return self


class CorrectionEstimator(ABC):
    """Common measurement path of the gain-compensating estimators.

    Subclasses implement :meth:`_fuse` (one window pair into the estimate, returning
    False to discard it), :attr:`matrix` (the current ``M_hat``), :meth:`_reset_state`
    and, where it is cheaper than inverting ``M_hat``, :meth:`correct`.
    """

    params: CorrectionParams
    _fuses_take_up = False  # windows of a dead band's take-up: dropped unless True

    def __init__(self, params: CorrectionParams) -> None:
        self.params = params
        self.dither: Dither | None = Dither(params.dither) if params.excitation else None
        self._dithered_last = False
        self.reset()

    # -- the estimate -------------------------------------------------------------------
    @property
    @abstractmethod
    def matrix(self) -> NDArray[np.float64]:
        """``M_hat``, shape (2, 2): the learned map from command to flow."""

    @property
    def theta_hat_rad(self) -> float:
        """Correction angle ``-phi`` of the polar rotation ``R(phi)`` of ``M_hat``, rad."""
        return float(wrap_angle(-polar_parts(self.matrix)[0]))

    @property
    def scale(self) -> float:
        """Learned gain ``sqrt(s_1 s_2)`` of ``M_hat``."""
        return polar_parts(self.matrix)[1]

    @property
    def anisotropy(self) -> float:
        """Ratio ``s_1 / s_2 >= 1`` of ``M_hat``'s singular values."""
        return polar_parts(self.matrix)[2]

    @property
    def last_measurement_rad(self) -> float | None:
        """Angle ``atan2(V x C, V . C)`` of the last accepted window, rad; None before."""
        return self._last_measurement_rad

    def correct(self, u_px: ArrayLike, jacobian: ArrayLike | None = None) -> NDArray[np.float64]:
        """Command to hand to ``J^+`` for the wanted image motion ``u``, shape (2,) px.

        ``c = M_hat^-1 u`` (:meth:`_undo`), plus this frame's dither step when the
        excitation runs. Call it once per command: it advances the dither.

        Parameters
        ----------
        u_px : array_like, shape (2,)
            Wanted image motion, px.
        jacobian : array_like, shape (2, n), optional
            The ``J`` the command is handed to (px/mm); read only with
            ``dither_axes="tendons"`` (:func:`tendon_pair_axes`).
        """
        u = np.asarray(u_px, dtype=np.float64).reshape(2)
        c = self._undo(u)
        self._dithered_last = False
        if self.dither is not None:
            step = self.dither.offset_step(
                u, self.scale, self.matrix, command_px=c, band_px=self._window.play.width_px
            )
            self._dithered_last = self.dither.active
            c = c + step
            if self._dithered_last and self.params.dither_axes == "tendons":
                # what this dithered command's fit reads along (read by update() only then)
                axes = tendon_pair_axes(jacobian)
                self._axes_last = np.eye(2) if axes is None else axes
        return c

    @abstractmethod
    def _undo(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        """``M_hat^-1 u`` (regularised where ``M_hat`` could be ill-conditioned)."""

    # -- learning -----------------------------------------------------------------------
    def update(
        self,
        *,
        command_px: ArrayLike,
        flow_px: ArrayLike,
        valid: bool = True,
        quality: float = 1.0,
    ) -> bool:
        """Add one frame's pair; fuse every window it closes.

        Parameters
        ----------
        command_px : array_like, shape (2,)
            Command ``c`` handed to ``J^+`` for the frame whose motion is ``flow_px``.
        flow_px : array_like, shape (2,)
            Observed image motion ``v`` over that frame, px.
        valid, quality
            The tracker's verdict; an invalid, low-quality or non-finite frame clears
            the open window.

        Returns
        -------
        bool
            True if a window closed on this frame and was fused.
        """
        c = np.asarray(command_px, dtype=np.float64).reshape(-1)
        v = np.asarray(flow_px, dtype=np.float64).reshape(-1)
        if c.shape != (2,) or v.shape != (2,):
            raise ValueError(
                f"command_px and flow_px must have shape (2,), got {c.shape} and {v.shape}"
            )
        dithered, self._dithered_last = self._dithered_last, False
        p = self.params
        q = float(quality)
        usable = valid and math.isfinite(q) and q >= p.min_quality
        usable = usable and bool(np.all(np.isfinite(c)) and np.all(np.isfinite(v)))
        usable = usable and max(float(np.max(np.abs(c))), float(np.max(np.abs(v)))) <= (
            p.max_motion_px
        )
        if not usable:
            self._window.clear()
            return False
        if dithered and self.dither is not None:
            self.dither.observe(v)
        if math.hypot(c[0], c[1]) == 0.0:
            return False  # the loop held: this flow answers no command
        accepted = False
        if dithered and self.dither is not None and self.dither.params.shape == "square":
            closed = self._window.add(c, v, dithered=False, measure=False)
            closed += self._square_pairs(self.dither.take_measurement())
        else:
            axes = self._axes_last if dithered else None
            closed = self._window.add(c, v, dithered, axes=axes)
        if self.dither is not None and not (self.dither.engaged and self.dither.steady):
            # still inside a dead band, or (warm_up_cycles) spanning the run's warm-up,
            # which the fit's periodic plays do not model
            closed = [w for w in closed if not w.dithered]
        closed = self._dither_directions(closed)
        if not self._fuses_take_up:
            closed = [w for w in closed if not w.taken_up]
        for pair in self._grouped(closed):
            c_len, v_len = math.hypot(*pair.command_px), math.hypot(*pair.flow_px)
            expected = float(np.linalg.norm(self.matrix @ pair.command_px))
            eaten = not pair.dithered and v_len < p.min_gain * expected
            if (
                c_len > p.min_command_px
                and v_len > p.min_flow_px
                and not eaten
                and self._fuse(pair)
            ):
                self._last_measurement_rad = float(
                    wrap_angle(cmath.phase(_cplx(pair.command_px) / _cplx(pair.flow_px)))
                    if np.any(pair.flow_px)
                    else 0.0
                )
                accepted = True
        return accepted

    def _grouped(self, pairs: list[WindowPair]) -> list[WindowPair]:
        """The closed windows as this estimator fuses them (all of them, by default)."""
        return pairs

    @staticmethod
    def _square_pairs(meas: SquareMeasurement | None) -> list[WindowPair]:
        r"""A ``square`` dither measurement as two equivalent dither pairs.

        Its columns ``m_j`` (variance ``v_j`` per component) are handed on as the least
        squares fit they equal: pairs ``C_j = c_j e_j``, ``V_j = c_j m_j`` with
        ``c_j = sqrt(sigma^2 / v_j)`` and noise ``sigma^2`` (the tip's jitter per frame),
        so that ``sigma^2 / c_j^2 = v_j`` and every estimator weighs each column by its
        own noise, as it weighs a circle's fit (:class:`MeasurementWindow`).
        """
        if meas is None or meas.jitter_px2 <= 0.0 or not np.all(meas.variance > 0.0):
            return []
        cols = meas.columns
        gain = math.sqrt(abs(float(np.linalg.det(cols))))
        scales = np.sqrt(meas.jitter_px2 / meas.variance)
        pairs = []
        for j in range(2):
            c = np.zeros(2)
            c[j] = scales[j]
            pairs.append(
                WindowPair(
                    c,
                    cols[:, j] * scales[j],
                    0.5 * meas.travel_px,
                    True,
                    meas.frames // 2,
                    gain,
                    meas.jitter_px2,
                )
            )
        return pairs

    def _dither_directions(self, pairs: list[WindowPair]) -> list[WindowPair]:
        r"""A dither measurement's map with its column lengths taken from ``M_hat``.

        Over both senses the dither's fitted map is ``M_d = M D`` with ``D`` diagonal in
        the command axes (the tendon pairs'): each pair's dead band scales its own
        response by the real part of its describing function and leaves its direction.
        The columns' directions are therefore the plant's, their lengths the dead
        bands': the map handed on is
        :math:`M_d\,\mathrm{diag}(g_d |\hat M e_j| / (\hat s |M_d e_j|))`, the raw
        map's gain ``g_d`` with ``M_hat``'s shape. A measurement whose column is zero or
        not finite is dropped.
        """
        dither = [w for w in pairs if w.dithered]
        if not dither:
            return pairs
        moves = [w for w in pairs if not w.dithered]
        if len(dither) != 2:
            return moves
        if dither[0].angle_rad is not None:
            return pairs  # read from its columns' directions already
        c = np.array([w.command_px for w in dither]).T
        v = np.array([w.flow_px for w in dither]).T
        with np.errstate(all="ignore"):
            m_d = v @ np.linalg.pinv(c)
        if self.params.dither_columns == "fitted":
            return moves + self._fitted_dither_pairs(m_d, dither)
        with np.errstate(all="ignore"):
            norms = np.linalg.norm(m_d, axis=0)
            shape = np.linalg.norm(self.matrix, axis=0) / max(self.scale, 1e-300)
            m = m_d * (dither[0].gain * shape / norms)
        if not (np.all(norms > 0) and np.all(np.isfinite(m))):
            return moves
        return moves + [
            WindowPair(
                w.command_px, m @ w.command_px, w.travel_px, True, w.frames, w.gain, w.noise_px2
            )
            for w in dither
        ]

    @staticmethod
    def _fitted_dither_pairs(
        m_d: NDArray[np.float64], dither: list[WindowPair]
    ) -> list[WindowPair]:
        r"""The dither's fitted map as it is (``dither_columns="fitted"``), as two pairs.

        ``C_j = sqrt(|C_1|^2 + |C_2|^2) / sqrt 2 e_j`` along the command axes, ``V_j =
        M_d C_j``: the same total command scatter, weighed equally per axis, so that a
        Procrustes ratio of the two reads the polar rotation of ``M_d`` (for a 2 x 2
        map the angle of ``(m_11 + m_22) + i (m_21 - m_12)``), whatever the dead bands
        made of its column lengths. A map that is not finite or is zero is dropped.
        """
        if not (np.all(np.isfinite(m_d)) and np.any(m_d)):
            return []
        size = math.sqrt(sum(float(w.command_px @ w.command_px) for w in dither) / 2.0)
        first = dither[0]
        return [
            WindowPair(c, m_d @ c, w.travel_px, True, w.frames, first.gain, first.noise_px2)
            for c, w in zip(
                (size * np.array([1.0, 0.0]), size * np.array([0.0, 1.0])), dither, strict=True
            )
        ]

    @abstractmethod
    def _fuse(self, pair: WindowPair) -> bool:
        """Fuse one window; False (and the estimate unchanged) if it would not be finite."""

    def reset(self) -> None:
        """Back to the initial estimate; open window, dither and measurement cleared."""
        p = self.params
        self._window = MeasurementWindow(
            p.window_frames,
            2 * p.dither.period_frames,
            p.settle_px,
            take_up_widths_px=p.take_up_widths_px,
            dither_fit=p.dither_fit,
            dither_quadrature=p.dither_quadrature,
        )
        self._last_measurement_rad: float | None = None
        self._dithered_last = False
        self._axes_last: NDArray[np.float64] | None = None  # dither_axes="tendons"
        if self.dither is not None:
            self.dither.reset()
        self._reset_state()

    @abstractmethod
    def _reset_state(self) -> None:
        """Initial estimate (``M_0 = s_0 R(-theta_0)``) and its bookkeeping."""

    def _effective_travel(self, pair: WindowPair) -> float:
        """Travel that counts for forgetting, px: a dither window's by what reached the tip.

        The dither's command mostly crosses the dead band; its travel is scaled by
        ``min(1, g_d / s_hat)`` (``g_d`` the dither map's gain, :class:`WindowPair`),
        the fraction of the commanded motion that moved
        the tip, so a dither cycle forgets what a move of the same tip motion would.
        """
        if not pair.dithered:
            return pair.travel_px
        return pair.travel_px * min(1.0, pair.gain / max(self.scale, 1e-300))

    def _m0(self) -> complex:
        return self.params.scale0 * cmath.exp(-1j * self.params.theta0_rad)

    def _bounded(self, m: complex) -> complex:
        """``m`` with its magnitude clipped to ``[scale_min, scale_max]``."""
        p = self.params
        mag = abs(m)
        if mag == 0.0:
            return complex(p.scale_min, 0.0)
        return m * (min(max(mag, p.scale_min), p.scale_max) / mag)


def _similarity(m: complex) -> NDArray[np.float64]:
    """The 2 x 2 matrix of multiplication by ``m``: ``s R(arg m)``."""
    return np.array([[m.real, -m.imag], [m.imag, m.real]])


class VectorParams(CorrectionParams):
    """Parameters of :class:`VectorEstimator`.

    Parameters
    ----------
    travel_px : float
        ``L``: a window of travel ``d`` multiplies the old sums by ``exp(-d / L)``, so
        the estimate remembers about the last ``L`` px of commanded travel.
    prior_px2 : float
        Weight of the initial angle, in px^2 of command (a 1 px command's worth: the
        first measurement decides).
    gain_prior_px2 : float
        Weight of the initial gain, px^2 (a 10 px command's worth: the first frames'
        flows are shrunk by the backlash and the motors' lag).
    """

    travel_px: float = Field(300.0, gt=0.0, allow_inf_nan=False)
    prior_px2: float = Field(1.0, gt=0.0, allow_inf_nan=False)
    gain_prior_px2: float = Field(100.0, gt=0.0, allow_inf_nan=False)


class VectorEstimator(CorrectionEstimator):
    r"""Weighted Procrustes similarity ``v ~ m c`` with forgetting per px of travel.

    In complex notation (``C``, ``V`` a window's summed command and flow), the
    least-squares ``m`` minimising :math:`\sum_k w_k |V_k - m C_k|^2` is

    .. math:: \hat m = \frac{S_{cv}}{S_{cc}}, \quad
              S_{cv} \leftarrow \lambda S_{cv} + \bar C V, \quad
              S_{cc} \leftarrow \lambda S_{cc} + |C|^2, \quad
              \lambda = e^{-d / L}

    (the complex ratio of the weighted sums, each window weighted by ``|C|^2``, so
    jitter-sized windows count little; ``d`` the window's travel, so nothing decays
    while nothing moves), started from ``S_cv = w_0 m_0``, ``S_cc = w_0``. The angle
    comes from these sums, the gain
    ``(|G_cv| + w_g s_0) / (G_cc + w_g)`` from a second pair without the dither's
    windows and a prior ``w_g`` (from ``gain_prior_px2``, forgotten alike) on the
    magnitude alone, so an unknown rotation does not shrink it. Then
    ``theta_hat = -arg m``, ``s_hat = |m|`` clipped to ``[scale_min, scale_max]``, and
    the controller sends ``c = R(theta_hat) u / s_hat``. Dithered windows (their gain
    is shrunk by the dead band) update a second pair of sums that sets the angle only:
    the magnitude stays the one learned from moves.
    """

    params: VectorParams

    def __init__(self, params: VectorParams | None = None) -> None:
        super().__init__(params or VectorParams())

    def _reset_state(self) -> None:
        w0 = self.params.prior_px2
        self._s_cv = w0 * self._m0()  # all windows: the angle
        self._s_cc = w0
        self._g_cv = 0j  # windows without dither: the gain, with a prior on |m| alone
        self._g_cc = 0.0
        self._g_w = self.params.gain_prior_px2

    @property
    def m_hat(self) -> complex:
        """Learned ``m = s_hat e^{-i theta_hat}`` (gain bounded)."""
        angle = cmath.phase(self._s_cv) if self._s_cv != 0 else cmath.phase(self._m0())
        gain = (abs(self._g_cv) + self._g_w * self.params.scale0) / (self._g_cc + self._g_w)
        return self._bounded(cmath.rect(gain if math.isfinite(gain) else 0.0, angle))

    @property
    def matrix(self) -> NDArray[np.float64]:
        return _similarity(self.m_hat)

    def _undo(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        return _vec(_cplx(u) / self.m_hat)

    def _fuse(self, pair: WindowPair) -> bool:
        lam = math.exp(-self._effective_travel(pair) / self.params.travel_px)
        c, v = _cplx(pair.command_px), _cplx(pair.flow_px)
        s_cv, s_cc = lam * self._s_cv + c.conjugate() * v, lam * self._s_cc + abs(c) ** 2
        g_cv, g_cc, g_w = self._g_cv, self._g_cc, self._g_w
        if not pair.dithered:
            g_cv, g_cc, g_w = lam * g_cv + c.conjugate() * v, lam * g_cc + abs(c) ** 2, lam * g_w
        new = (s_cv.real, s_cv.imag, s_cc, g_cv.real, g_cv.imag, g_cc)
        if not (all(math.isfinite(x) for x in new) and s_cc > 0 and g_cc + g_w > 0):
            return False
        self._s_cv, self._s_cc = s_cv, s_cc
        self._g_cv, self._g_cc, self._g_w = g_cv, g_cc, g_w
        return True


class AffineParams(CorrectionParams):
    """Parameters of :class:`AffineEstimator`.

    Parameters
    ----------
    travel_px : float
        ``L`` of the forgetting ``lambda = exp(-d / L)`` per window of travel ``d``.
    p0_per_px2 : float
        Prior variance of the similarity part ``(a, b)`` of ``M`` (px^-2): the prior
        weighs ``1 / p_0`` px^2 of command (1: the first measurement decides).
    anisotropy_p0_per_px2 : float
        Prior variance of the anisotropic part ``(c, d)`` (0.01: a 10 px command's
        worth), so an anisotropy is learnt only where the commands explored more than
        one direction.
    max_condition : float
        Bound on ``s_1 / s_2`` of ``M_hat`` (singular values raised to it).
    regularisation : float
        ``delta`` of the command ``c = (M^T M + delta^2 I)^-1 M^T u``.
    matrix0 : 2 x 2 nested sequence of float, optional
        Initial ``M_hat`` (a saved estimate); replaces ``theta0_rad`` and ``scale0``.
    """

    travel_px: float = Field(300.0, gt=0.0, allow_inf_nan=False)
    matrix0: tuple[tuple[FiniteFloat, FiniteFloat], tuple[FiniteFloat, FiniteFloat]] | None = None
    p0_per_px2: float = Field(1.0, gt=0.0, allow_inf_nan=False)
    anisotropy_p0_per_px2: float = Field(0.01, gt=0.0, allow_inf_nan=False)
    max_condition: float = Field(4.0, ge=1.0, le=1e6)
    regularisation: float = Field(0.02, ge=0.0, le=1.0)


def _affine_regressor(c: NDArray[np.float64]) -> NDArray[np.float64]:
    """``H`` with ``M c = H theta`` for ``M = [[a + c', d' - b], [b + d', a - c']]``, (2, 4)."""
    x, y = float(c[0]), float(c[1])
    return np.array([[x, -y, x, y], [y, x, -y, x]])


def _affine_matrix(theta: NDArray[np.float64]) -> NDArray[np.float64]:
    a, b, c, d = theta
    return np.array([[a + c, d - b], [b + d, a - c]])


def _affine_params(m: NDArray[np.float64]) -> NDArray[np.float64]:
    return 0.5 * np.array(
        [m[0, 0] + m[1, 1], m[1, 0] - m[0, 1], m[0, 0] - m[1, 1], m[0, 1] + m[1, 0]]
    )


class AffineEstimator(CorrectionEstimator):
    r"""Recursive least squares on ``V = M C`` with forgetting per px of travel.

    ``M`` is parametrised as a similarity plus an anisotropic part,
    :math:`M = egin{pmatrix} a + c & d - b \ b + d & a - c \end{pmatrix}`, so that
    the prior (``M_0 = s_0 R(-theta_0)``, ``c = d = 0``) can hold the anisotropy
    harder than the rotation and gain: a single approach excites one direction only.
    Per window (``C``, ``V`` summed command and flow, travel ``d``,
    :math:`\lambda = e^{-d/L}`, ``M C = H theta``):

    .. math::
        K = P H^\top (\lambda I + H P H^\top)^{-1}, \quad
        \theta \leftarrow \theta + K (V - H\theta), \quad
        P \leftarrow (P - K H P) / \lambda

    then ``P`` is bounded by the prior covariance ``P_0`` (``P_0^{-1/2} P P_0^{-1/2}``
    clipped to eigenvalues <= 1: an unexcited direction returns to its prior
    uncertainty, it does not wind up), and ``M``'s singular values are clipped to
    ``[scale_min, scale_max]`` and to at least ``s_1 / max_condition``. A dither
    measurement's flows are first scaled by ``s_hat / g_d`` (:class:`WindowPair`): the
    dither teaches the rotation and the anisotropy, the moves the gain. The controller
    sends ``c = (M^T M + delta^2 I)^-1 M^T u``; :attr:`theta_hat_rad`, :attr:`scale`
    and :attr:`anisotropy` come from the polar decomposition (:func:`polar_parts`).
    """

    params: AffineParams

    def __init__(self, params: AffineParams | None = None) -> None:
        super().__init__(params or AffineParams())

    def _reset_state(self) -> None:
        p = self.params
        m0 = _similarity(self._m0()) if p.matrix0 is None else np.array(p.matrix0, float)
        self._theta = _affine_params(self._bound(m0))
        self._p0_sqrt = np.sqrt(
            np.array([p.p0_per_px2, p.p0_per_px2, p.anisotropy_p0_per_px2, p.anisotropy_p0_per_px2])
        )
        self._p = np.diag(self._p0_sqrt**2)

    @property
    def matrix(self) -> NDArray[np.float64]:
        return _affine_matrix(self._theta)

    @property
    def covariance(self) -> NDArray[np.float64]:
        """RLS covariance ``P`` of ``(a, b, c, d)``, shape (4, 4), px^-2."""
        return self._p.copy()

    def _undo(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        m = self.matrix
        d2 = self.params.regularisation**2
        return np.linalg.solve(m.T @ m + d2 * np.eye(2), m.T @ u)

    def _bound(self, m: NDArray[np.float64]) -> NDArray[np.float64]:
        p = self.params
        u, s, vt = np.linalg.svd(m)
        s = np.clip(s, p.scale_min, p.scale_max)
        s[1] = max(s[1], s[0] / p.max_condition)
        return (u * s) @ vt

    def _fuse(self, pair: WindowPair) -> bool:
        c, v = pair.command_px, pair.flow_px
        if pair.dithered:  # the dither's map at the learned gain: rotation and shape only
            v = v * (self.scale / pair.gain) if pair.gain > 0 else v
        lam = math.exp(-self._effective_travel(pair) / self.params.travel_px)
        h = _affine_regressor(c)
        ph = self._p @ h.T
        gain = ph @ np.linalg.inv(lam * np.eye(2) + h @ ph)
        theta = self._theta + gain @ (v - h @ self._theta)
        p_new = (self._p - gain @ h @ self._p) / lam
        if not (np.all(np.isfinite(theta)) and np.all(np.isfinite(p_new))):
            return False
        scaled = p_new / np.outer(self._p0_sqrt, self._p0_sqrt)
        w, q = np.linalg.eigh(0.5 * (scaled + scaled.T))
        scaled = (q * np.clip(w, 1e-12, 1.0)) @ q.T
        self._p = scaled * np.outer(self._p0_sqrt, self._p0_sqrt)
        self._theta = _affine_params(self._bound(_affine_matrix(theta)))
        return True


AUTO_RELEASE_NOISE_FACTOR = 1.5
"""``auto``'s :attr:`DitherParams.release_noise_factor`: half the engaging factor, well
below the excursion ``E*`` that the dither's amplitude loop holds."""


class AutoParams(CorrectionParams):
    """Parameters of :class:`AutoEstimator` (initial values; it tunes its own noises).

    Parameters
    ----------
    p0_rad2 : float
        Initial variance of the angle (pi^2 / 3: unknown).
    gain_p0 : float
        Initial variance of the log-gain (0.05: the first frames' flows, shrunk by
        the backlash and the motors' lag, do not decide the gain alone).
    r0_px2 : float
        Initial noise variance per axis of a window's summed flow, px^2.
    q0_per_frame : float
        Initial process noise of the angle and log-gain per frame, rad^2 (the roll
        creeps in time).
    q_min_per_frame, q_max_per_frame : float
        Bounds on the tuned process noise.
    memory : int
        Windows over which the innovation statistics are averaged (exponential weight
        ``1 / memory``): a statistics horizon, not a filter gain.
    q_step : float
        Step of ``log q`` per normalised innovation product (the whiteness test).
    dither_noise : {"fit", "matched"}
        The angle noise of a dither measurement: ``fit``, from its own least-squares
        residuals with its signal power debiased (:meth:`AutoEstimator._angle_noise`);
        ``matched``, ``r_d / |V|^2`` with ``r_d`` by covariance matching, as for moves.
    gain_measure : {"projection", "length"}
        What a window of moves says of the gain (:meth:`AutoEstimator._fuse_gain`):
        the component of ``V / C`` along the learned direction, or its length.
    dither_q0_per_frame : float or None
        Initial process noise of the dither's measurements, rad^2 per frame (None:
        ``q0_per_frame``; with ``dither.shape=square``, whose measurements' angles are
        noisy by about 6 deg on the presets, 1e-6 keeps the gain from 0.2 to 0.3).
    dither_gate : float or None
        A dither measurement whose innovation exceeds this many standard deviations of
        ``p^- + R`` is not fused (an outlier: the approach's tail read as the dither's
        response, or one of the few 30 to 90 deg off that no-bend's fits make); 3 by
        default (None: no gate).
    dither_noise_memory : int or None
        Dither measurements over which the scale ``lambda`` of their fitted angle noise
        is matched to their innovations (:meth:`AutoEstimator._match_dither_noise`):
        ``R = lambda R_fit``, ``lambda >= 1``; 10 by default (about 20 s of
        measurements). None: the fit's own noise as it is (as before session 8).
    dither_noise_scale_max : float
        Upper bound of ``lambda``.
    dither_q_max_per_frame : float or None
        Upper bound of the dither measurements' tuned process noise, rad^2 per frame
        (1e-6: a random walk of 2.4 deg a minute; None: ``q_max_per_frame``). A steady
        creep is the rate's (``rate_p0_rad_per_frame``), so the whiteness test, which
        reads a measurement bias that persists as a drift, cannot raise the gain of
        measurements noisy by 5 to 15 deg each above what averages them.
    rate_p0_rad_per_frame : float or None
        Prior standard deviation of the roll's rate ``omega``, rad per frame (0.25 deg/s
        at 30 fps); None: no rate state, the random walk alone (as before session 7).
        ``omega`` is fused from every window but the take-up's (:meth:`AutoEstimator.
        _correct_angle`) and carries the angle between windows
        (:meth:`AutoEstimator._advance`).
    rate_q_per_frame : float
        Process noise of the rate, rad^2 per frame^3: its standard deviation grows by
        0.06 deg/s a minute (a creep's rate changes slowly).
    rate_max_rad_per_frame : float
        Bound on ``|omega|`` (2 deg/s at 30 fps).
    dither_rate : bool
        Whether a dither measurement updates the rate ``omega`` as well as the angle
        (False, the default since session 9: the angle only, the rate learnt from the
        windows of moves; a dither reading's noise is 1.1 to 2.3 times what its fit
        claims on the presets, and on no-bend, which does not creep, the first readings
        after convergence taught rates of 0.1 to 0.2 deg/s that carried the estimate
        away; docs/results.md, "Session 9: what biases the dither's readings").
    dither_fit, dither_axes
        ``position_play`` and ``tendons`` by default since session 9: the dither's
        measurement fitted along the tendon pairs, each pair's response the play of its
        command where the positions choose it (:class:`MeasurementWindow`,
        :func:`tendon_pair_axes`); ``position_lag`` and ``image`` as before.
    angle_weight : {"predicted", "measured"}
        The length a window of moves is weighted by, ``s_hat |C|`` or ``|V|``
        (:meth:`AutoEstimator._angle_noise`).
    min_gain : float
        As for the others, 0.2 here (0.4 for ``vector`` and ``affine``): the take-up
        windows that the gate used to drop are now recognised and down-weighted instead,
        and their shrunk gain is what paces the first approach.
    take_up_widths_px : tuple of float
        Default :data:`TAKE_UP_WIDTHS_PX`, 0 to 96 px: ``auto`` learns the dead band's
        width (:class:`PlayModel`) and measures a window's angle against its engaged
        command, the part of ``C`` that left the bands (an axis still inside its band
        does not move the tip, so the motion is that of the other axis's column).
    take_up_noise_deg : float or None
        A take-up window (:class:`PlayModel`) is fused with an angle noise of at least
        this, deg (20: its motion is bent by tens of degrees while the pairs re-engage),
        so it steers the first approach but cannot outweigh the engaged windows; its
        residual enters no noise statistic. None: take-up windows dropped.
    move_noise_floor_deg : float
        The least angle noise of a window of moves, deg (5). ``r / (s^2 |C|^2)`` says a
        16 px window is good to 0.8 deg, but the windows of an approach scatter by 3 to
        10 deg about the probe (hysteresis, the motors' lag, the perspective across the
        view); with the floor the first windows cannot set the estimate to within a
        degree and freeze it there.
    """

    p0_rad2: float = Field(math.pi**2 / 3.0, gt=0.0, allow_inf_nan=False)
    gain_p0: float = Field(0.05, gt=0.0, allow_inf_nan=False)
    r0_px2: float = Field(0.05, gt=0.0, allow_inf_nan=False)
    q0_per_frame: float = Field(1e-5, gt=0.0, allow_inf_nan=False)
    q_min_per_frame: float = Field(1e-10, gt=0.0, allow_inf_nan=False)
    q_max_per_frame: float = Field(1e-2, gt=0.0, allow_inf_nan=False)
    memory: int = Field(50, ge=2, le=100_000)
    q_step: float = Field(0.5, gt=0.0, le=10.0)
    dither_noise: Literal["fit", "matched"] = "fit"
    dither_gate: float | None = Field(3.0, gt=0.0, allow_inf_nan=False)
    dither_q0_per_frame: float | None = Field(None, gt=0.0, allow_inf_nan=False)
    dither_q_max_per_frame: float | None = Field(1e-6, gt=0.0, allow_inf_nan=False)
    dither_noise_memory: int | None = Field(10, ge=1, le=100_000)
    dither_noise_scale_max: float = Field(100.0, ge=1.0, le=1e6, allow_inf_nan=False)
    gain_measure: Literal["projection", "length"] = "projection"
    angle_weight: Literal["predicted", "measured"] = "predicted"
    min_gain: float = Field(0.2, ge=0.0, le=1.0)
    take_up_widths_px: tuple[WidthPx, ...] = Field(TAKE_UP_WIDTHS_PX, max_length=32)
    take_up_noise_deg: float | None = Field(20.0, gt=0.0, le=180.0, allow_inf_nan=False)
    move_noise_floor_deg: float = Field(5.0, ge=0.0, le=90.0)
    rate_p0_rad_per_frame: float | None = Field(
        math.radians(0.25) / 30.0, gt=0.0, le=0.1, allow_inf_nan=False
    )
    rate_q_per_frame: float = Field(
        (math.radians(0.06) / 30.0) ** 2 / 1800.0, ge=0.0, le=1e-3, allow_inf_nan=False
    )
    rate_max_rad_per_frame: float = Field(math.radians(2.0) / 30.0, gt=0.0, le=0.1)
    dither_rate: bool = False
    dither: DitherParams = DitherParams(release_noise_factor=AUTO_RELEASE_NOISE_FACTOR)
    dither_fit: Literal["flow", "position", "position_lag", "position_play"] = "position_play"
    dither_axes: Literal["image", "tendons"] = "tendons"

    @field_validator("dither", mode="before")
    @classmethod
    def _dither_release(cls, value: object) -> object:
        """A ``dither`` given as fields keeps ``auto``'s release unless it names one."""
        if isinstance(value, dict) and "release_noise_factor" not in value:
            return {**value, "release_noise_factor": AUTO_RELEASE_NOISE_FACTOR}
        return value

    @model_validator(mode="after")
    def _q_bounds(self) -> AutoParams:
        q0s = (self.q0_per_frame, self.dither_q0_per_frame or self.q0_per_frame)
        if not all(self.q_min_per_frame <= q <= self.q_max_per_frame for q in q0s):
            raise ValueError(
                "need q_min_per_frame <= q0_per_frame, dither_q0_per_frame <= q_max_per_frame"
            )
        d_max = self.dither_q_max_per_frame
        if d_max is not None and not self.q_min_per_frame <= d_max <= self.q_max_per_frame:
            raise ValueError("need q_min_per_frame <= dither_q_max_per_frame <= q_max_per_frame")
        return self


class AutoEstimator(CorrectionEstimator):
    r"""Self-tuning Kalman filters on the angle and the log-gain of ``m = e^{l + i psi}``.

    Two scalar random walks per frame (the roll creeps in time; a window of ``f``
    frames adds ``q f``), both measured from a window's
    summed command ``C`` and flow ``V`` (complex): the angle ``psi`` by
    ``z = arg(V / C)`` from every window, the log-gain ``l`` from windows without
    dither (the dead band shrinks the dither's flow) by the projection of ``V / C`` on
    the learned direction (:meth:`_fuse_gain`). A flow with noise ``r`` per axis has
    angle noise ``R = r / (s_hat^2 |C|^2)`` (the predicted length: the jitter lengthens
    the measured one), so a jitter-sized window weighs little; a dither measurement's
    ``R`` comes from its own fit (:meth:`_angle_noise`). For each filter (estimate
    ``x``, variance ``p``, innovation :math:`\epsilon`, wrapped for the angle):

    .. math::
        p^- = p + q f, \quad K = \frac{p^-}{p^- + R}, \quad
        x \leftarrow x + K \epsilon, \quad p \leftarrow (1 - K) p^-

    The noises are estimated from the angle's innovations, with an exponential average
    :math:`\langle\cdot\rangle` over ``memory`` windows:

    - ``r`` (windows of moves) by residual covariance matching (Mohamed and Schwarz,
      1999):
      :math:`\hat r = \langle |V|^2 (\epsilon^{+2} + p)\rangle` with
      :math:`\epsilon^+` the post-fit residual;
    - ``q`` by the innovations' whiteness (Mehra, 1970): an optimal filter's
      normalised innovations :math:`\tilde\epsilon_k = \epsilon_k / \sqrt{p^- + R}` are
      white; a gain too small for a drifting roll makes consecutive ones correlate
      positively, a gain too large negatively. Per window
      :math:`\log q \mathrel{+}= \rho`, :math:`\rho = \langle\tilde\epsilon_k
      \tilde\epsilon_{k-1}\rangle`, clipped to ``[q_min, q_max]``.

    No alpha and no schedule: the gain follows ``p^- / (p^- + R)``, large while the
    estimate is uncertain, small once the innovations are white and the roll still.

    The angle also carries a rate (session 7, ``rate_p0_rad_per_frame``): the state is
    ``(psi, omega)``, carried to each window's frame by :meth:`_advance` (``psi +=
    omega Delta``), and a window's innovation updates both with the gains
    ``K = (p^-, p_{psi omega}) / (p^- + R)`` (:meth:`_correct_angle`), so a roll that
    creeps at a steady rate is followed without the random walk's lag of about
    ``rate / K`` per measurement. A dither measurement fitted with its lag brings its
    own angle and variance (``WindowPair.angle_rad``, :func:`dither_direction_angle`).
    """

    params: AutoParams

    def __init__(self, params: AutoParams | None = None) -> None:
        params = params or AutoParams()
        self._fuses_take_up = params.take_up_noise_deg is not None
        super().__init__(params)

    def _reset_state(self) -> None:
        p = self.params
        m0 = self._m0()
        self._psi, self._log_gain = cmath.phase(m0), math.log(abs(m0))
        self._var_psi, self._var_gain = p.p0_rad2, p.gain_p0
        # the roll's rate (rad per frame) and its covariance with the angle
        self._omega, self._cov_pw = 0.0, 0.0
        rate0 = p.rate_p0_rad_per_frame
        self._var_w = 0.0 if rate0 is None else rate0 * rate0
        self._frame = 0  # frames seen (update calls)
        self._t_fuse = 0  # the frame the state (psi, omega) refers to
        self._r = p.r0_px2
        self._r_dither = p.r0_px2
        # per kind of measurement (key: dithered): the approach's windows and the
        # dither's see the roll through different errors, so each has its own q
        q0_dither = p.q0_per_frame if p.dither_q0_per_frame is None else p.dither_q0_per_frame
        if p.dither_q_max_per_frame is not None:
            q0_dither = min(q0_dither, p.dither_q_max_per_frame)
        self._log_q = {False: math.log(p.q0_per_frame), True: math.log(q0_dither)}
        self._rho = 0.0
        self._prev_innov: dict[bool, float | None] = {False: None, True: None}
        self._dither_scale = 1.0  # lambda: the dither measurements' R over their fit's

    @property
    def m_hat(self) -> complex:
        """Learned ``m`` (gain bounded), its angle carried to this frame by the rate."""
        psi = self._psi + self._omega * (self._frame - self._t_fuse)
        return self._bounded(cmath.rect(math.exp(self._log_gain), psi))

    @property
    def rate_rad_per_frame(self) -> float:
        """The learned rate of the roll's angle ``psi``, rad per frame (0 without)."""
        return self._omega

    def update(
        self,
        *,
        command_px: ArrayLike,
        flow_px: ArrayLike,
        valid: bool = True,
        quality: float = 1.0,
    ) -> bool:
        """As :meth:`CorrectionEstimator.update`; also counts the frame (the rate's clock)."""
        self._frame += 1
        return super().update(command_px=command_px, flow_px=flow_px, valid=valid, quality=quality)

    def _advance(self) -> None:
        r"""Carry the angle and its covariance to this frame by the rate (constant-velocity
        prediction over the ``Delta`` frames since the last fused window):

        .. math:: \psi \leftarrow \psi + \omega \Delta, \quad
                  P \leftarrow F P F^\top + \operatorname{diag}(0, q_\omega \Delta),
                  \quad F = \begin{pmatrix} 1 & \Delta \\ 0 & 1 \end{pmatrix}
        """
        delta = self._frame - self._t_fuse
        if delta <= 0:
            return
        self._psi = float(wrap_angle(self._psi + self._omega * delta))
        self._var_psi += delta * (2.0 * self._cov_pw + delta * self._var_w)
        self._cov_pw += delta * self._var_w
        if self.params.rate_p0_rad_per_frame is not None:
            self._var_w += self.params.rate_q_per_frame * delta
        self._t_fuse = self._frame

    def _correct_angle(self, innov: float, p_prior: float, r_meas: float, rate: bool) -> bool:
        """Fuse an angle innovation into ``(psi, omega)``; ``rate=False`` leaves ``omega``."""
        s = p_prior + r_meas
        k_psi = p_prior / s
        k_w = self._cov_pw / s if rate else 0.0
        psi = float(wrap_angle(self._psi + k_psi * innov))
        bound = self.params.rate_max_rad_per_frame
        omega = min(max(self._omega + k_w * innov, -bound), bound)
        var_psi = (1.0 - k_psi) * p_prior
        cov_pw = (1.0 - k_psi) * self._cov_pw
        var_w = max(self._var_w - k_w * self._cov_pw, 0.0)
        if not all(math.isfinite(x) for x in (psi, omega, var_psi, cov_pw, var_w)):
            return False
        self._psi, self._omega = psi, omega
        self._var_psi, self._cov_pw, self._var_w = var_psi, cov_pw, var_w
        return True

    @property
    def matrix(self) -> NDArray[np.float64]:
        return _similarity(self.m_hat)

    @property
    def noise(self) -> dict[str, float]:
        """Tuned noises ``r_px2``, ``q_per_px`` and the angle's variance ``p_rad2``."""
        return {
            "r_px2": self._r,
            "r_dither_px2": self._r_dither,
            "q_per_frame": math.exp(self._log_q[False]),
            "q_dither_per_frame": math.exp(self._log_q[True]),
            "p_rad2": self._var_psi,
            "dither_noise_scale": self._dither_scale,
        }

    def _undo(self, u: NDArray[np.float64]) -> NDArray[np.float64]:
        return _vec(_cplx(u) / self.m_hat)

    def _grouped(self, pairs: list[WindowPair]) -> list[WindowPair]:
        """A dither measurement's two equivalent pairs as one: their Procrustes ratio.

        ``m_d = sum conj(C_i) V_i / sum |C_i|^2``, handed over as ``C = sqrt(sum |C_i|^2)``,
        ``V = m_d C``: both pairs come from one fitted map, so their angle errors are
        one error, which the whiteness test would read as a drift if fused twice.
        """
        moves = [p for p in pairs if not p.dithered]
        dither = [p for p in pairs if p.dithered]
        if not dither:
            return moves
        cc = sum(float(p.command_px @ p.command_px) for p in dither)
        cv = sum(_cplx(p.command_px).conjugate() * _cplx(p.flow_px) for p in dither)
        if not (cc > 0.0 and math.isfinite(cc) and cmath.isfinite(cv)):
            return moves
        c = math.sqrt(cc)
        travel, frames = sum(p.travel_px for p in dither), sum(p.frames for p in dither)
        merged = WindowPair(
            np.array([c, 0.0]),
            _vec(cv / c),
            travel,
            True,
            frames,
            dither[0].gain,
            dither[0].noise_px2,
            angle_rad=dither[0].angle_rad,
            angle_var_rad2=dither[0].angle_var_rad2,
        )
        return [*moves, merged]

    def _angle_noise(self, pair: WindowPair, v2: float, r_noise: float) -> float | None:
        r"""The angle noise ``R`` of a window whose summed flow has power ``|V|^2``, rad^2;
        ``r_noise`` is the matched per-axis flow noise of the pair's kind, px^2.

        A window of moves: ``r / |V|^2`` with ``r`` matched from the residuals, and with
        ``angle_weight="predicted"`` (default) ``r / (s_hat^2 |C|^2)``: the predicted
        length, since the jitter lengthens the measured one (``E|V|^2 = |M C|^2 + 2 r``)
        and would give the windows that are mostly jitter, the few-px ones that end an
        approach, the weight of real motion. A
        dither measurement with ``dither_noise="fit"``: its own least-squares fit's,
        from the residual variance ``sigma^2`` of its ``n`` frames (``pair.noise_px2``,
        ``2 n - 4`` degrees of freedom): the fitted ``m`` has noise ``sigma^2 / S``
        per component (``S = sum |c_k|^2 = |C|^2``) and ``E|V|^2 = |m|^2 S + 2
        sigma^2``, so

        .. math:: R = \frac{\sigma^2}{|V|^2 - 2\sigma^2}

        and None (no information) where ``|V|^2 <= 2 sigma^2``. A measurement's noise is
        then measured where it is taken, over its 116 degrees of freedom, instead of by
        an average over ``memory`` dither measurements that a trial never collects
        (a few per 10 s), and the jitter that lengthens ``|V|`` does not raise its weight.
        """
        if pair.dithered and self.params.dither_noise == "fit" and pair.noise_px2 > 0.0:
            signal = v2 - 2.0 * pair.noise_px2
            return pair.noise_px2 / signal if signal > 0.0 else None
        floor = math.radians(self.params.move_noise_floor_deg) ** 2
        if not pair.dithered and self.params.angle_weight == "predicted":
            c2 = float(pair.command_px @ pair.command_px)
            return max(r_noise / (abs(self.m_hat) ** 2 * c2), floor)
        return max(r_noise / v2, 0.0 if pair.dithered else floor)

    def _fuse(self, pair: WindowPair) -> bool:
        prm = self.params
        c, v = _cplx(pair.command_px), _cplx(pair.flow_px)
        v2 = abs(v) ** 2
        if not (v2 > 0.0 and math.isfinite(v2) and abs(c) > 0.0):
            return False
        ratio = v / c
        if pair.angle_rad is not None:  # a dither measurement read from its directions
            ratio = abs(ratio) * cmath.exp(1j * pair.angle_rad)
        elif pair.engaged_px is not None and prm.take_up_widths_px:
            e = _cplx(pair.engaged_px)  # the angle against what left the dead bands
            if abs(e) > 0.0:
                ratio = abs(ratio) * cmath.exp(1j * cmath.phase(v / e))
        kind = pair.dithered
        q_d = math.exp(self._log_q[kind]) * pair.frames
        r_noise = self._r_dither if pair.dithered else self._r
        r_meas = (
            self._angle_noise(pair, v2, r_noise)
            if pair.angle_var_rad2 is None
            else pair.angle_var_rad2
        )
        if r_meas is None:
            return False  # a dither fit with no signal above its own noise
        r_fit = r_meas
        if pair.dithered and prm.dither_noise_memory is not None:
            r_meas = self._dither_scale * r_fit
        self._advance()
        if pair.taken_up:
            ok = self._fuse_take_up(ratio, q_d, r_meas)
            if ok:  # its gain, shrunk by the band, as every window's: the approach's pace
                self._fuse_gain(c, ratio, q_d, r_noise, r_meas)
            return ok
        # angle
        p_prior = self._var_psi + q_d
        innov = float(wrap_angle(cmath.phase(ratio) - self._psi))
        gate = prm.dither_gate
        if pair.dithered and gate is not None and innov * innov > gate**2 * (p_prior + r_meas):
            return False  # a dither measurement its own noise does not explain: an outlier
        if pair.dithered:
            self._match_dither_noise(innov, p_prior, r_fit)
        rate = not pair.dithered or prm.dither_rate
        if not self._correct_angle(innov, p_prior, r_meas, rate=rate):
            return False
        psi, var_psi = self._psi, self._var_psi
        resid = float(wrap_angle(cmath.phase(ratio) - psi))
        if not math.isfinite(resid):
            return False
        w = 1.0 / prm.memory
        r_new = max((1 - w) * r_noise + w * v2 * (resid * resid + var_psi), 1e-12)
        if pair.dithered:  # each kind of measurement has its own noise
            self._r_dither = r_new
        else:
            self._r = r_new
        norm = innov / math.sqrt(p_prior + r_meas)
        prev = self._prev_innov[kind]
        if prev is not None:
            product = max(min(norm * prev, 3.0), -3.0)
            self._rho = (1 - w) * self._rho + w * product
            q_max = prm.q_max_per_frame
            if kind and prm.dither_q_max_per_frame is not None:
                q_max = prm.dither_q_max_per_frame
            lo, hi = math.log(prm.q_min_per_frame), math.log(q_max)
            self._log_q[kind] = min(max(self._log_q[kind] + prm.q_step * product, lo), hi)
        self._prev_innov[kind] = norm
        if not pair.dithered:  # the log-gain, from windows without dither
            self._fuse_gain(c, ratio, q_d, r_noise, r_meas)
        return True

    def _match_dither_noise(self, innov: float, p_prior: float, r_fit: float) -> None:
        r"""Match the scale ``lambda`` of the dither's fitted angle noise to its innovations.

        A dither measurement's fit gives its angle noise ``R_fit`` from its own
        residuals (:meth:`_angle_noise`, :func:`dither_direction_angle`), but what its
        residuals cannot see, it does not count: on no-bend the normalised errors
        against the probe have an rms of 1.2 to 1.75, so the filter trusted each
        measurement two to three times too much and the last 10 s's estimate wandered
        by up to 1.8 deg. With ``R = lambda R_fit``, an innovation has ``E eps^2 = p^- +
        lambda R_fit``, so by covariance matching (Mehra, 1972; Myers and Tapley, 1976)

        .. math:: \lambda \leftarrow \operatorname{clip}\Big((1 - w) \lambda + w\,
                  \frac{\epsilon^2 - p^-}{R_\mathrm{fit}},\; 1,\; \lambda_\max\Big),
                  \qquad w = 1 / \texttt{dither\_noise\_memory},

        updated after the measurement is weighed with the ``lambda`` before it (a
        measurement does not discount itself) and only for measurements the gate
        passed. The floor 1 keeps the fit's own noise as the least: a run of lucky
        innovations cannot make the filter trust the dither more than its fit says.
        """
        memory = self.params.dither_noise_memory
        if memory is None or not r_fit > 0.0:
            return
        w = 1.0 / memory
        scale = (1.0 - w) * self._dither_scale + w * (innov * innov - p_prior) / r_fit
        if math.isfinite(scale):
            self._dither_scale = min(max(scale, 1.0), self.params.dither_noise_scale_max)

    def _fuse_take_up(self, ratio: complex, q_d: float, r_meas: float) -> bool:
        """A take-up window's angle, with noise at least ``take_up_noise_deg`` squared.

        Only the angle, and no noise statistics: its motion is bent by the pairs'
        re-engagement (tens of degrees on the presets), which is what the estimate
        knows nothing better than at the start, and nothing the engaged windows'
        noise or the roll's drift are measured by.
        """
        floor = math.radians(float(self.params.take_up_noise_deg or 0.0)) ** 2
        p_prior = self._var_psi + q_d
        innov = float(wrap_angle(cmath.phase(ratio) - self._psi))
        return self._correct_angle(innov, p_prior, max(r_meas, floor), rate=False)

    def _fuse_gain(
        self, c: complex, ratio: complex, q_d: float, r_noise: float, r_meas: float
    ) -> None:
        r"""One window's gain into the log-gain ``l`` (variance ``p_g``).

        ``gain_measure="length"``: ``y = log|V / C|`` with noise ``R``, as the angle.
        But the jitter lengthens ``V``, ``E|V|^2 = |M C|^2 + 2 r``: near the target, where
        the windows are a few px, ``|V| / |C|`` read 1.1 to 1.7 times the probed gain on
        one-bend. ``"projection"`` (default) measures instead the component of ``V / C``
        along the learned direction, ``g_m = Re(e^{-i psi} V / C)``, which isotropic noise
        leaves unbiased, in an extended Kalman step on ``g = e^l`` (``H = g``, noise
        ``r / |C|^2``, weighted by the predicted length ``g |C|``, not the measured one):

        .. math::
            S = g^2 p_g^- + r / |C|^2, \quad K = p_g^- g / S, \quad
            l \leftarrow l + K (g_m - g), \quad p_g \leftarrow (1 - K g) p_g^-
        """
        p = self.params
        pg = self._var_gain + q_d
        if p.gain_measure == "length":
            kg = pg / (pg + r_meas)
            log_gain = self._log_gain + kg * (math.log(abs(ratio)) - self._log_gain)
            var_gain = (1.0 - kg) * pg
        else:
            g = math.exp(self._log_gain)
            along = (ratio * cmath.exp(-1j * self._psi)).real
            k = pg * g / (g * g * pg + r_noise / abs(c) ** 2)
            log_gain = self._log_gain + k * (along - g)
            var_gain = (1.0 - k * g) * pg
        if math.isfinite(log_gain) and math.isfinite(var_gain):
            lo, hi = math.log(p.scale_min), math.log(p.scale_max)
            self._log_gain, self._var_gain = min(max(log_gain, lo), hi), var_gain


CorrectionName = Literal["vector", "affine", "auto"]
"""The gain-compensating estimators, by name (the one list of them)."""
CORRECTION_NAMES: tuple[str, ...] = get_args(CorrectionName)
_REGISTRY: dict[str, tuple[type[CorrectionParams], type[CorrectionEstimator]]] = {
    "vector": (VectorParams, VectorEstimator),
    "affine": (AffineParams, AffineEstimator),
    "auto": (AutoParams, AutoEstimator),
}  # keyed by CORRECTION_NAMES (tests/test_correction.py checks it)


def make_correction_estimator(name: str, **params: Any) -> CorrectionEstimator:
    """Build ``vector``, ``affine`` or ``auto`` from validated keyword parameters.

    Raises
    ------
    InputError
        One line naming the estimator and the field (unknown name, key or bad value).
    """
    try:
        params_model, cls = _REGISTRY[name]
    except KeyError:
        raise InputError(
            f"estimator: unknown name {name!r} (expected one of {', '.join(CORRECTION_NAMES)})"
        ) from None
    return cls(model_from_mapping(params_model, params, f"estimator {name!r}"))
