"""Persistent excitation: a small circular dither of the command once the target is reached.

Near the set-point the controller's commands shrink to the size of the tip's jitter, so
an estimator that learns from commands and flows stops learning, and a roll that creeps
after convergence is never followed. :class:`Dither` adds, while the wanted step ``|u|``
is below ``on_below_px``, a command offset that runs around a circle of radius ``A``
centred on the set-point (it steps out to the circle when the dither starts and back
when it stops):

.. math:: d_n(\\varphi) = A\\,\\big(\\cos\\varphi,\\; \\sigma_n \\sin\\varphi\\big),
          \\qquad \\varphi = 2\\pi k / N, \\quad \\sigma_n = (-1)^n

(``N`` frames a cycle, ``k`` the frame in cycle ``n``). The sense ``sigma`` alternates
from one cycle to the next: the tendons' backlash and the motors' lag make the tip's
circle lag the command's by a phase ``phi``, which would read as a rotation of ``-phi``
in the flow of one sense and ``+phi`` in the other, so over a pair of cycles it cancels.

What is bounded is the tip's true motion, not the command: the backlash's dead band
(5 to 28 px of command on the presets) has to be taken up before the tip moves at all.
Each tendon pair has its own dead band, so the circle is an ellipse with one amplitude
per command axis (the model Jacobian's pair directions), each adapted once per cycle
from the tip's excursion ``E_j`` along that axis: the tip's fundamental at the dither's
frequency in the integrated flow, by lock-in detection (:func:`fundamental_px`; a slow
approach of the target does not count), taken back to the command axes through the
estimator's ``M_hat``. ``A_j`` starts at ``E* / s_j`` (the radius that gives ``E*``
without a dead band), grows by ``min(A_j / 5, step_px)`` a cycle while ``E_j`` is below
``E* / 3`` (inside the dead band, where ``E_j`` is tracking noise), by a Newton step
``(E* - E_j) / (2 s_j)`` between (past the dead band the tip's radius grows as
``s_j (A_j - r_j)``), and by a Newton step back, at most half of ``A_j``, above ``E*``,
within ``[A_min, A_max]``. Crossing the dead band's edge the tip's circle overshoots by
at most ``s_j step_px`` for one cycle (with ``bound_px``, by at most ``bound_px - E*``:
the step inside the band is also at most ``(bound_px - E*) / s_j``, an option, measured
in docs/results.md, "Session 10"); a dead band of ``2 r`` px of command is reached
after about ``r / step_px`` cycles (28 s for the presets' widest, once: the amplitude is
kept from one run of the dither to the next); :attr:`Dither.engaged` says when both axes
move the tip clear of the tracker's noise.
Options (off by default, docs/method.md): ``centre_circle`` centres each run's circle
on the dead bands' middles as a play model of the command places them (the square's
``centre_play``), ``start_band_fraction`` starts the first run's amplitude that far into
the take-up model's band instead of at ``E* / s_j``, ``debias_noise`` adapts the
amplitude from the excursion less the lock-in's noise, and ``warm_up_cycles`` keeps the
estimators from fusing a measurement over the first run's first cycles
(:attr:`Dither.steady`).
``E*`` = ``target_px`` (0.5 px by default, so the tip's circle about where it rested
stays within 1 px: measured in docs/method.md).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import Field, model_validator

from continuum_servo.config import FrozenModel

__all__ = ["Dither", "DitherParams", "SquareMeasurement", "fundamental_px"]


class DitherParams(FrozenModel):
    """Parameters of :class:`Dither`.

    Parameters
    ----------
    period_frames : int
        ``N``, frames per cycle (30: 1 s at 30 fps).
    target_px : float
        ``E*``, the wanted radius of the tip's circle in the image, px.
    start_px : float or None
        Initial amplitude ``A``, px of command; None: ``E* / s_hat`` when the dither
        first runs.
    min_px, max_px : float
        Bounds on ``A``, px of command.
    step_px : float
        Largest growth of ``A`` per cycle, px of command.
    bound_px : float or None
        The tip's radius in the image, px, that one growth step inside the dead band may
        carry the circle to: the step is at most ``(bound_px - E*) / s_j`` as well, so
        the cycle that leaves the band adds at most ``bound_px - E*`` to the tip's
        excursion (a play passes a change of its input's amplitude at most one for one).
        None: ``min(A / 5, step_px)`` alone, whose overshoot is ``s_j step_px``.
    on_below_px : float
        The dither runs while the wanted step ``|u|`` (px/frame) is below this (0.25:
        within 5 px of the target at the default gain 0.05 per frame).
    engage_noise_factor : float
        :attr:`Dither.engaged` needs each axis's excursion to clear this many times the
        lock-in's noise floor over a measurement's two cycles (``square``: this many
        times the noise of its hold-averaged excursion).
    release_noise_factor : float or None
        ``circle``: once engaged, :attr:`Dither.engaged` stays true until an axis's
        excursion falls below this many times the noise floor (or below ``E* / 3``);
        None: no hysteresis, the test is ``engage_noise_factor``'s alone. The amplitude
        loop holds each excursion at ``E*``, which is only 1.1 to 1.6 times
        ``engage_noise_factor``'s floor on the presets (lock-in noise 0.12 to 0.28 px):
        without a lower release the test reads the amplitude loop's own regulation
        noise and flickers.
    shape : {"circle", "square"}
        ``circle``: the ellipse above. ``square``: the offset visits the corners
        ``(+-A_x, +-A_y)`` of a rectangle in turn, one axis flipping at a time, and holds
        each for ``period_frames / 4`` frames (:meth:`Dither.take_measurement`).
    settle_frames : int
        ``square``: frames of a hold not averaged after its corner is reached (the
        motors' lag and the frame's exposure).
    max_step_px : float
        ``square``: largest change of the offset in one frame, px of command (a flip is
        spread over frames so that the rig's rate limit does not cut it: 4 mm/s is 46 px
        a frame of command on the presets' model).
    centre_play : bool
        ``square``: centre the rectangle on the dead band's middle as a play model of
        the command along each axis predicts it (half-width ``A_j - E* / s_j``), so a
        run that starts with a kept amplitude does not swing the tip by the dead band.
    centre_circle : bool
        ``circle``: the same for the circle: each run's circle is centred on the dead
        band's middle as the play model places it (``centre_play``'s model, run on
        every frame), so a run does not start by pushing a play that the approach left
        at one edge of its band by the circle's radius (False: centred on the set-point).
    start_band_fraction : float or None
        ``f``: the first run's amplitude starts at ``E* / s_j + f w / 2``, ``w`` the
        take-up model's dead-band width (``band_px`` of :meth:`Dither.offset_step`),
        and until then the play model's half-width is ``f w / 2``: the search through
        the band starts that far in. The take-up model's ``w / 2`` read 1.08 to 2.33
        times the half-band the amplitude settles at on the presets (docs/results.md,
        "Session 10"), so ``f`` below ``1 / 2.33`` starts inside the band. None: ``E* /
        s_j`` (the whole band searched).
    debias_noise : bool
        ``circle``: the amplitude is adapted from each axis's excursion less the
        lock-in's noise, ``sqrt(max(E_j^2 - n^2, 0))`` (``n = 2 sigma / sqrt(N)``, the
        rms of ``|a_j|`` for white noise of rms ``sigma``, which adds ``n^2`` to
        ``|a_j|^2`` on average): inside a band the tracker's noise and the motors'
        hunting (``n`` 0.12 to 0.28 px on the presets) read as an excursion of ``E* / 3``
        to ``E*`` in many cycles, where the amplitude takes the Newton step
        ``(E* - E_j) / (2 s_j)`` (0.2 px a cycle) instead of the growth step.
        False: the excursion as read.
    warm_up_cycles : int
        ``circle``: :attr:`Dither.steady` is false until the dither has completed this
        many cycles more than a measurement's two since its amplitude was first set, and
        the estimators fuse a dither measurement only while it holds, so no measurement
        spans the first run's first ``warm_up_cycles`` cycles: an amplitude not adapted
        yet (wide, with ``start_band_fraction``) stepping out from the set-point and
        the plays' first take-up, which the position fit's periodic plays
        (:func:`~continuum_servo.correction.periodic_play`) do not model (read 10 deg
        off on a play per tendon, docs/results.md, "Session 12"). Later runs start
        with the adapted amplitude. 0 (default): every engaged measurement is fused.
    max_chi2 : float
        ``square``: a measurement whose fit's ``chi^2`` (two degrees of freedom) exceeds
        this is dropped (13.8: 0.1 % of consistent fits).
    noise_floor_px : float
        ``square``: the least per-frame noise a hold's mean is weighted by, px (the
        tracker's own error when the tip does not jitter).
    """

    period_frames: int = Field(30, ge=4, le=10_000)
    target_px: float = Field(0.5, gt=0.0, le=10.0)
    start_px: float | None = Field(None, gt=0.0, allow_inf_nan=False)
    min_px: float = Field(0.2, gt=0.0, allow_inf_nan=False)
    max_px: float = Field(40.0, gt=0.0, le=1000.0)
    step_px: float = Field(1.0, gt=0.0, allow_inf_nan=False)
    bound_px: float | None = Field(None, gt=0.0, le=100.0, allow_inf_nan=False)
    on_below_px: float = Field(0.25, ge=0.0, allow_inf_nan=False)
    engage_noise_factor: float = Field(3.0, ge=0.0, le=100.0)
    release_noise_factor: float | None = Field(None, ge=0.0, le=100.0)
    shape: Literal["circle", "square"] = "circle"
    settle_frames: int = Field(4, ge=0, le=1000)
    max_step_px: float = Field(20.0, gt=0.0, allow_inf_nan=False)
    centre_play: bool = True
    centre_circle: bool = False
    start_band_fraction: float | None = Field(None, gt=0.0, le=1.0, allow_inf_nan=False)
    debias_noise: bool = False
    warm_up_cycles: int = Field(0, ge=0, le=1000)
    max_chi2: float = Field(13.8, gt=0.0, allow_inf_nan=False)
    noise_floor_px: float = Field(0.1, gt=0.0, allow_inf_nan=False)

    @model_validator(mode="after")
    def _ordered(self) -> DitherParams:
        start = self.min_px if self.start_px is None else self.start_px
        if not self.min_px <= start <= self.max_px:
            raise ValueError("need min_px <= start_px <= max_px")
        if self.bound_px is not None and self.bound_px <= self.target_px:
            raise ValueError("need bound_px > target_px")
        release = self.release_noise_factor
        if release is not None and release > self.engage_noise_factor:
            raise ValueError("need release_noise_factor <= engage_noise_factor")
        if self.shape == "square" and self.settle_frames + 2 > self.period_frames // 4:
            raise ValueError("need settle_frames + 2 <= period_frames / 4 for shape 'square'")
        return self


class Dither:
    """Circular, sense-alternating dither of the command with an adaptive amplitude.

    Call :meth:`offset_step` once per command (it returns the change of the dither
    offset to add to this frame's command), and :meth:`observe` with the flow that
    answers the previous command.

    Parameters
    ----------
    params : DitherParams
    """

    def __init__(self, params: DitherParams | None = None) -> None:
        self.params = params or DitherParams()
        self.reset()

    def reset(self) -> None:
        """Amplitude back to ``start_px``, offset and cycle back to zero."""
        start = self.params.start_px
        self.amplitude_px: NDArray[np.float64] | None = (
            None if start is None else np.full(2, float(start))
        )
        self.last_excursion_px: float | None = None
        self.last_axis_excursion_px: NDArray[np.float64] | None = None
        self.last_noise_px: float | None = None
        self._recent: list[tuple[NDArray[np.float64], float]] = []
        self._cycles_adapted = 0  # cycles completed since the amplitude was first set
        self._circle_engaged = False
        self.active = False
        self._offset = np.zeros(2)
        self._cycle = 0
        self._matrix = np.eye(2)
        # square: a play model of the command along each axis (x: the summed command,
        # y: where its dead band's middle is), the holds' averages, the measurement
        self._play_x = np.zeros(2)
        self._play_y = np.zeros(2)
        self._centre = np.zeros(2)
        self._holds: list[_Hold] = []
        self._holds_since = 0
        self._square_engaged = False
        self._measurement: SquareMeasurement | None = None
        self._pos = np.zeros(2)  # square: the tip from the run's start (integrated flow)
        self._band_px = 0.0  # the take-up model's width (start_band_fraction)
        self._start_cycle()

    @property
    def engaged(self) -> bool:
        """Whether the last two cycles moved the tip along both axes (past both dead bands).

        True when each axis's excursion, averaged over the last two cycles (the span of
        one dither measurement), was at least ``E* / 3`` and three times the lock-in's
        noise floor over two cycles, ``n / sqrt 2`` with ``n = 2 sigma / sqrt(N)``
        (``sigma`` the rms of a cycle's path about its line and fundamental: the
        jitter): below that it is tracking noise, and a dither measurement of a circle
        that one pair's dead band still swallows is a noisy, biased line, not a map.
        With ``release_noise_factor``, once true it stays true until an axis falls
        below that factor's floor (or ``E* / 3``); it is decided once per cycle
        (:meth:`_end_cycle`).
        """
        if self.params.shape == "square":
            return self._square_engaged
        return self._circle_engaged

    @property
    def steady(self) -> bool:
        """Whether ``warm_up_cycles`` + 2 cycles (:class:`DitherParams`) have been completed
        since the amplitude was first set, so that the last measurement's two cycles
        follow the warm-up; True for ``square``."""
        warm_up = self.params.warm_up_cycles
        if self.params.shape == "square" or warm_up == 0:
            return True
        return self._cycles_adapted >= warm_up + 2

    def _engagement(self) -> bool:
        """The circle's engagement after a cycle (see :attr:`engaged`)."""
        if len(self._recent) < 2:
            return False
        prm = self.params
        e = np.mean([r[0] for r in self._recent], axis=0)
        noise = float(np.mean([r[1] for r in self._recent])) / math.sqrt(2.0)
        factor = prm.engage_noise_factor
        if self._circle_engaged and prm.release_noise_factor is not None:
            factor = prm.release_noise_factor
        return bool(np.min(e) >= max(prm.target_px / 3.0, factor * noise))

    def _start_cycle(self) -> None:
        self._k = 0
        self._positions: list[NDArray[np.float64]] = [np.zeros(2)]
        self._start_hold()

    def _start_hold(self) -> None:
        self._hold_k = 0
        self._reached = -1  # commands since the hold's corner was reached (-1: not yet)
        self._sample_next = False
        self._acc_n = 0
        self._acc_sum = np.zeros(2)
        self._acc_sq = np.zeros(2)

    def _offset_at(self, k: int) -> NDArray[np.float64]:
        phi = 2.0 * math.pi * k / self.params.period_frames
        sense = 1.0 if self._cycle % 2 == 0 else -1.0
        return self.amplitude_px * np.array([math.cos(phi), sense * math.sin(phi)])

    def offset_step(
        self,
        u_px: ArrayLike,
        gain: float = 1.0,
        matrix: ArrayLike | None = None,
        command_px: ArrayLike | None = None,
        band_px: float = 0.0,
    ) -> NDArray[np.float64]:
        """Change of the dither offset for this frame's command, shape (2,) px.

        Parameters
        ----------
        u_px : array_like, shape (2,)
            The wanted image step; the dither runs while ``|u| < on_below_px``. When it
            stops, the step takes the offset back to zero.
        gain : float
            The estimator's learned gain ``s_hat`` (tip px per command px), which
            limits how far one amplitude step can push the tip (:meth:`_adapted`).
        matrix : array_like, shape (2, 2), optional
            The estimator's ``M_hat`` (None: ``gain I``): it takes the tip's circle back
            to the command axes, so that each axis's amplitude is adapted to its own
            dead band (:meth:`_end_cycle`).
        command_px : array_like, shape (2,), optional
            This frame's command without the dither (``square``, ``centre_circle``: it
            drives the play model that centres the offset); None: zero.
        band_px : float
            The take-up model's dead-band width, px of command (read only with
            ``start_band_fraction``).
        """
        g = gain if math.isfinite(gain) and gain > 0 else 1.0
        m = g * np.eye(2) if matrix is None else np.asarray(matrix, dtype=np.float64)
        ok = m.shape == (2, 2) and bool(np.all(np.isfinite(m)))
        self._matrix = m if ok and abs(float(np.linalg.det(m))) > 1e-12 else g * np.eye(2)
        u = np.asarray(u_px, dtype=np.float64).reshape(2)
        on = bool(np.all(np.isfinite(u))) and math.hypot(u[0], u[1]) < self.params.on_below_px
        prm = self.params
        square = prm.shape == "square"
        play = square or prm.centre_circle
        self._band_px = band_px if math.isfinite(band_px) and band_px > 0 else 0.0
        if not on:
            step = -self._offset
            self._offset = np.zeros(2)
            if self.active:  # interrupted: the next run starts a fresh cycle
                self._start_cycle()
                self._holds, self._holds_since = [], 0
            self.active = False
            if play:
                self._follow_play(command_px, step)
            return step
        started = not self.active
        self.active = True
        if self.amplitude_px is None:
            gains = np.linalg.norm(self._matrix, axis=0)
            start = prm.target_px / gains
            if prm.start_band_fraction is not None:
                start = start + prm.start_band_fraction * 0.5 * self._band_px
            self.amplitude_px = np.clip(start, prm.min_px, prm.max_px)
        if square:
            step = self._square_step(started)
            self._follow_play(command_px, step)
            return step
        if started and play:
            self._centre = self._play_centre()
        self._k += 1
        new = self._offset_at(self._k)
        if play:
            new = new + self._centre
        step = new - self._offset
        self._offset = new
        if play:
            self._follow_play(command_px, step)
        if self._k >= prm.period_frames:
            self._end_cycle()
        return step

    def observe(self, flow_px: ArrayLike) -> None:
        """Integrate the flow answering the last dithered command (the tip's motion, px)."""
        if not self.active:
            return
        v = np.asarray(flow_px, dtype=np.float64).reshape(2)
        if not (np.all(np.isfinite(v)) and math.hypot(v[0], v[1]) < 1e3):
            return
        if self.params.shape == "square":
            self._pos = self._pos + v
            if self._sample_next:
                self._acc_n += 1
                self._acc_sum += self._pos
                self._acc_sq += self._pos**2
            return
        self._positions.append(self._positions[-1] + v)

    # -- square ---------------------------------------------------------------------------
    def _half_widths(self) -> NDArray[np.float64]:
        """The play model's half-widths ``A_j - E* / s_j``, px.

        Before an amplitude: ``f w / 2`` with ``start_band_fraction`` (:class:`DitherParams`),
        else 0.
        """
        if self.amplitude_px is None:
            f = self.params.start_band_fraction
            return np.full(2, 0.0 if f is None else 0.5 * f * self._band_px)
        gains = np.maximum(np.linalg.norm(self._matrix, axis=0), 1e-6)
        return np.maximum(self.amplitude_px - self.params.target_px / gains, 0.0)

    def _follow_play(self, command_px: ArrayLike | None, step: NDArray[np.float64]) -> None:
        """Advance the play model by this frame's whole command (its own plus ``step``)."""
        c = np.zeros(2) if command_px is None else np.asarray(command_px, dtype=np.float64)
        c = c.reshape(2) + step
        if not np.all(np.isfinite(c)):
            return
        w = self._half_widths()
        self._play_x = self._play_x + c
        self._play_y = np.minimum(np.maximum(self._play_y, self._play_x - w), self._play_x + w)

    def _play_centre(self) -> NDArray[np.float64]:
        """Offset of the dead bands' middles from the command, as the play model has them."""
        w = self._half_widths()
        return np.clip(self._play_y - self._play_x, -w, w)

    def _corner(self, hold: int) -> NDArray[np.float64]:
        sx, sy = _SQUARE_CORNERS[hold % 4]
        return self._centre + self.amplitude_px * np.array([sx, sy])

    def _square_step(self, started: bool) -> NDArray[np.float64]:
        """The offset's change toward the current hold's corner, at most ``max_step_px``."""
        prm = self.params
        if started:
            self._pos = np.zeros(2)
            self._hold = 0
            self._start_hold()
            self._centre = self._play_centre() if prm.centre_play else np.zeros(2)
        hold_frames = prm.period_frames // 4
        if self._hold_k >= hold_frames:
            self._end_hold()
            self._hold += 1
            self._start_hold()
        self._hold_k += 1
        target = self._corner(self._hold)
        step = np.clip(target - self._offset, -prm.max_step_px, prm.max_step_px)
        self._offset = self._offset + step
        if self._reached < 0 and np.all(np.abs(target - self._offset) < 1e-9):
            self._reached = 0
        if self._reached >= 0:
            self._reached += 1
        # the flow observed next answers this command: average it once settled
        self._sample_next = self._reached > prm.settle_frames
        return step

    def _end_hold(self) -> None:
        """Close a hold: its mean position and the variance of that mean."""
        if self._acc_n >= 2:
            mean = self._acc_sum / self._acc_n
            var = np.maximum(self._acc_sq / self._acc_n - mean**2, 0.0) * (
                self._acc_n / (self._acc_n - 1)
            )
            corner = self._offset.copy()
            hold = _Hold(mean, var, self._acc_n, corner)
            self._holds = [*self._holds[-4:], hold]
            if len(self._holds) >= 2:
                self._adapt_flip(self._holds[-2], self._holds[-1])
        else:
            self._holds = []  # a hold without samples breaks the chain of transitions
        self._holds_since += 1
        if len(self._holds) == 5 and self._holds_since >= 4:
            self._holds_since = 0
            self._square_measure()

    def _square_measure(self) -> None:
        r"""A map from the last five holds' means, by weighted least squares with a drift.

        Between consecutive holds one axis flips; over five holds each axis flips twice,
        once each way. Each axis ``d`` of the tip's hold means is fitted as

        .. math:: p_{h,d} = b_d + \delta_d\, h + m_{d x}\, o_{h,x} + m_{d y}\, o_{h,y}

        (``o_h`` the offset held, ``h`` the hold's index), each mean weighted by the inverse
        of its variance ``sigma_h^2 / n_h``: the drift ``delta`` takes up the loop's own
        slow motion (a creeping roll re-centred), and ``m_j = M_d e_j`` is the plant's
        column ``M e_j`` shrunk by axis ``j``'s dead band, its direction the plant's (a
        command along one axis moves one tendon pair), its length not. One degree of
        freedom per axis is left, and its residual is a test: a fit whose ``chi^2`` (two
        degrees of freedom) exceeds ``max_chi2`` is dropped (the approach's decaying tail,
        a drift that is not linear, or a jolt the jitter does not explain).
        """
        holds = self._holds
        prm = self.params
        h = np.arange(len(holds), dtype=np.float64)
        x = np.column_stack([np.ones_like(h), h - h.mean(), [o.corner for o in holds]])
        cols, var, chi2 = np.zeros((2, 2)), np.zeros(2), 0.0
        for d in range(2):
            floor = prm.noise_floor_px**2
            w = np.array([o.n / max(float(o.var[d]), floor) for o in holds])
            xtw = x.T * w
            try:
                cov = np.linalg.inv(xtw @ x)
            except np.linalg.LinAlgError:
                return
            y = np.array([o.mean[d] for o in holds])
            coef = cov @ (xtw @ y)
            resid = y - x @ coef
            chi2 += float(resid @ (w * resid))
            cols[d] = coef[2:]
            var += np.diag(cov)[2:] / 2.0
        if not (np.all(np.isfinite(cols)) and np.all(np.isfinite(var)) and np.all(var > 0)):
            return
        if chi2 > prm.max_chi2:
            self._square_engaged = False
            return
        amp = self.amplitude_px
        length2 = np.sum(cols**2, axis=0)
        excursion = amp * np.sqrt(np.maximum(length2 - 2.0 * var, 0.0))
        noise = amp * np.sqrt(var)
        self.last_axis_excursion_px = excursion
        self.last_excursion_px = float(math.sqrt(0.5 * float(np.sum(excursion**2))))
        self.last_noise_px = float(np.max(noise))
        floor = np.maximum(prm.target_px / 3.0, prm.engage_noise_factor * noise)
        self._square_engaged = bool(np.all(excursion >= floor))
        sigma2 = float(np.mean([np.mean(h.var) for h in holds]))
        frames = float(np.mean([h.n for h in holds]))
        travel = sum(
            float(np.sum(np.abs(holds[i].corner - holds[i - 1].corner))) for i in range(1, 5)
        )
        self._measurement = SquareMeasurement(
            cols, var, sigma2, frames, 5 * (prm.period_frames // 4), travel
        )

    def _adapt_flip(self, before: _Hold, after: _Hold) -> None:
        """Adapt the flipped axis's amplitude from the tip's move across the flip.

        The tip's excursion ``E_j`` is half its move between the two holds' means,
        debiased by their variances (``E|t|^2 = |t_true|^2 + sum var``), and axis ``j``'s
        amplitude takes one step of :meth:`_adapted`: one per flip, so the dead band is
        searched at ``step_px`` per two holds, not per measurement.
        """
        d = after.corner - before.corner
        j = int(np.argmax(np.abs(d)))
        if abs(d[j]) <= 0.0:
            return
        move = after.mean - before.mean
        noise = float(np.sum(before.var / before.n + after.var / after.n))
        excursion = 0.5 * math.sqrt(max(float(move @ move) - noise, 0.0))
        gain = max(float(np.linalg.norm(self._matrix[:, j])), 1e-6)
        amp = self.amplitude_px.copy()
        amp[j] = self._adapted(float(amp[j]), excursion, gain)
        self.amplitude_px = amp

    def take_measurement(self) -> SquareMeasurement | None:
        """The ``square`` dither's last measurement, once (None if there is no new one)."""
        m, self._measurement = self._measurement, None
        return m

    def _end_cycle(self) -> None:
        """Adapt each axis's amplitude to the tip's response to that axis.

        The tip's fundamental ``a_P`` is taken back to the command axes,
        ``b = M_hat^-1 a_P``, and axis ``j``'s excursion is
        ``E_j = |b_j| |M_hat e_j|``: each tendon pair takes up its own dead band, so
        one radius for both would leave the pair with the wider band unexcited.
        """
        p = np.asarray(self._positions)
        n = self.params.period_frames
        if len(p) > n // 2:
            self.last_excursion_px = self.excursion_px(p, n)
            a = fundamental_px(p, n)
            self.last_noise_px = _lock_in_noise_px(p, a, n)
            b = np.linalg.solve(self._matrix, a)
            gains = np.linalg.norm(self._matrix, axis=0)
            self.last_axis_excursion_px = np.abs(b) * gains
            self._recent = [*self._recent[-1:], (self.last_axis_excursion_px, self.last_noise_px)]
            self._circle_engaged = self._engagement()
            self._cycles_adapted += 1
            e_adapt = self.last_axis_excursion_px
            if self.params.debias_noise:  # white noise adds n^2 to |a_j|^2 on average
                e_adapt = np.sqrt(np.maximum(e_adapt**2 - self.last_noise_px**2, 0.0))
            self.amplitude_px = np.array(
                [
                    self._adapted(float(a), float(e), float(g))
                    for a, e, g in zip(self.amplitude_px, e_adapt, gains, strict=True)
                ]
            )
        self._cycle += 1
        self._start_cycle()

    def _adapted(self, amplitude_px: float, excursion_px: float, gain: float) -> float:
        """One axis's next amplitude from its excursion ``E`` (see the module docstring).

        Inside the dead band ``E`` is tracking noise (below ``E* / 3``) and ``A`` grows
        by ``min(A / 5, step_px)`` per cycle (and at most ``(bound_px - E*) / s`` with
        ``bound_px``); past it the tip's radius grows as
        ``s (A - r)``, so a Newton step ``(E* - E) / (2 s)`` (no larger) closes half the
        gap; above ``E*`` a Newton step ``(E* - E) / s`` back, at most half of ``A``
        (``s`` the axis's learned gain).
        """
        prm = self.params
        a = amplitude_px
        if excursion_px > prm.target_px:
            a -= min(0.5 * a, (excursion_px - prm.target_px) / gain)
        elif excursion_px < prm.target_px / 3.0:
            grow = min(0.2 * a, prm.step_px)
            if prm.bound_px is not None:  # the cycle that leaves the band stays within it
                grow = min(grow, (prm.bound_px - prm.target_px) / gain)
            a += grow
        else:
            a += min(0.2 * a, prm.step_px, 0.5 * (prm.target_px - excursion_px) / gain)
        return min(max(a, prm.min_px), prm.max_px)

    @staticmethod
    def excursion_px(positions_px: ArrayLike, period_frames: int) -> float:
        r"""Radius of the tip's circle at the dither's frequency, from integrated flow.

        Lock-in detection (:func:`fundamental_px`): the positions, detrended, projected
        on the fundamental ``a``, and :math:`E = \sqrt{(|a_x|^2 + |a_y|^2) / 2}`, so
        tracking noise and the tip's jitter average out (by ``sqrt(N)``) instead of
        setting a floor, as the largest distance from the line would. A circle of
        radius ``rho`` traced over ``N`` frames gives ``E = rho``.

        Parameters
        ----------
        positions_px : array_like, shape (K, 2)
            Integrated flow from the cycle's start, px.
        period_frames : int
            ``N``.
        """
        a = fundamental_px(positions_px, period_frames)
        return float(math.sqrt(0.5 * float(np.sum(np.abs(a) ** 2))))


_SQUARE_CORNERS = ((1.0, 1.0), (-1.0, 1.0), (-1.0, -1.0), (1.0, -1.0))
"""The rectangle's corners in the order visited: one axis flips at each."""


@dataclass(frozen=True)
class _Hold:
    mean: NDArray[np.float64]  # mean tip position over the hold's settled frames, px
    var: NDArray[np.float64]  # per axis variance of one frame's position about it, px^2
    n: int  # frames averaged
    corner: NDArray[np.float64]  # the offset held, px of command


@dataclass(frozen=True)
class SquareMeasurement:
    """One measurement of the ``square`` dither (:meth:`Dither.take_measurement`).

    Attributes
    ----------
    columns : ndarray, shape (2, 2)
        ``[m_x, m_y]``: the tip's motion per px of command along each axis, the plant's
        columns shrunk by the dead bands.
    variance : ndarray, shape (2,)
        Variance per component of each column, px^2 per px^2 of command.
    jitter_px2 : float
        The tip's variance per axis about a hold's mean, one frame, px^2.
    frames_per_hold : float
        Frames averaged per hold.
    frames : int
        Frames the measurement spans.
    travel_px : float
        Commanded travel of its four flips, px.
    """

    columns: NDArray[np.float64]
    variance: NDArray[np.float64]
    jitter_px2: float
    frames_per_hold: float
    frames: int
    travel_px: float


def _lock_in_noise_px(p: NDArray[np.float64], a: NDArray[np.complex128], n: int) -> float:
    """Noise floor ``2 sigma / sqrt(N)`` of one axis's lock-in amplitude, px.

    ``sigma`` is the rms per axis of the path ``p`` (shape (K, 2)) about its line and
    its fundamental ``a``: white noise of that rms gives ``|a_j|`` an rms of ``2 sigma /
    sqrt(N)``.
    """
    s = np.linspace(0.0, 1.0, len(p))[:, None]
    resid = p - (p[0] + s * (p[-1] - p[0]))
    resid = resid - np.real(np.outer(np.exp(2j * np.pi * np.arange(len(p)) / n), a))
    sigma = float(np.sqrt(np.mean(resid**2)))
    return 2.0 * sigma / math.sqrt(n)


def fundamental_px(positions_px: ArrayLike, period_frames: int) -> NDArray[np.complex128]:
    r"""Complex amplitude of a path's component at one cycle per ``N`` frames.

    The positions ``p_k`` (``k`` frames into the cycle), detrended by the line from the
    first to the last (a slow approach does not count), projected on the fundamental:

    .. math:: a = \frac{2}{N} \sum_k (p_k - \ell_k)\, e^{-2\pi i k / N}

    so that ``p_k = Re(a e^{2 pi i k / N})`` for a pure cycle. Measured in positions,
    not per-frame flows: the tip's jitter is white in position, so it differences into
    the flows at twice its variance while the dither's flow is ``2 pi / N`` of its
    excursion.

    Parameters
    ----------
    positions_px : array_like, shape (K, 2)
        A path, px (integrated flow or command), ``K`` about ``N + 1``.
    period_frames : int
        ``N``.

    Returns
    -------
    ndarray of complex, shape (2,)
        ``(a_x, a_y)``, px.
    """
    p = np.asarray(positions_px, dtype=np.float64)
    s = np.linspace(0.0, 1.0, len(p))[:, None]
    resid = p - (p[0] + s * (p[-1] - p[0]))
    phase = np.exp(-2j * np.pi * np.arange(len(p)) / period_frames)
    return (2.0 / period_frames) * (phase @ resid)
