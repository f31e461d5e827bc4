"""The true plant: motors, tendon friction in the path, and the actuation roll.

Chain per physics sub-step (docs/simulator.md, "Plant"):

1. motors: ``q_m`` follows the clipped set-point through a first-order lag with a rate
   limit (:func:`motor_substep`);
2. tendons: the distal displacement is ``q_d,i = g_i (P_i(q_m,i) + h_i)`` with ``P`` a
   Prandtl-Ishlinskii play operator per tendon (backlash and hysteresis, each tendon's
   widths scaled by its own seeded factor, :class:`PlayHysteresis`), ``h_i`` the motor's
   hunting (:class:`MotorHunting`) and ``g_i = exp(-mu W) (1 + a cos 2 beta_i)`` the
   capstan gain with anisotropy ``a``;
3. bending: ``b_true = R(psi(t)) A^+ q_d`` with ``psi(t) = psi_0 + psi_dot t``.
"""

from __future__ import annotations

import copy
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.geometry import all_finite, rotation_matrix, wrap_angle
from continuum_servo.kinematics import TendonSection, bending_from_tendons, tip_pose_from_bending

__all__ = ["MotorHunting", "PlayHysteresis", "TendonPlant", "clip_setpoint", "motor_substep"]


def clip_setpoint(
    q_setpoint_mm: ArrayLike, n_tendons: int, q_limit_mm: float
) -> NDArray[np.float64]:
    """Check the shape ``(n_tendons,)`` and finiteness, and clip to ``+-q_limit_mm``."""
    q = np.asarray(q_setpoint_mm, dtype=np.float64)
    if q.shape != (n_tendons,):
        raise ValueError(f"q_setpoint_mm must have shape ({n_tendons},), got {q.shape}")
    if not all_finite(q):
        raise ValueError("q_setpoint_mm must be finite")
    # np.clip's arithmetic on finite values, without its per-call dispatch
    return np.minimum(np.maximum(q, -q_limit_mm), q_limit_mm)


def motor_substep(
    q_mm: NDArray[np.float64],
    target_mm: NDArray[np.float64],
    dt_s: float,
    tau_s: float,
    rate_limit_mm_s: float,
) -> NDArray[np.float64]:
    r"""One sub-step of a rate-limited first-order lag (the motors' PD loops).

    .. math::
        q \leftarrow q + \operatorname{clip}\big((1 - e^{-\Delta t/\tau})(q^* - q),
        \; -\dot q_{max}\Delta t,\; \dot q_{max}\Delta t\big)

    The exponential factor is the exact discretization of :math:`\tau \dot q = q^* - q`,
    so the response does not depend on the sub-step size while the rate limit is idle.
    ``tau_s = 0`` follows the set-point at once (still rate limited).

    Parameters
    ----------
    q_mm, target_mm : ndarray, shape (n,)
        Motor positions and their (already position-limited) set-points, mm.
    dt_s, tau_s, rate_limit_mm_s : float
        Sub-step, time constant, and the largest speed, in s, s, mm/s.

    Returns
    -------
    ndarray, shape (n,)
    """
    frac = 1.0 if tau_s == 0.0 else -math.expm1(-dt_s / tau_s)
    max_step = rate_limit_mm_s * dt_s
    # minimum(maximum()) is np.clip's own arithmetic without its per-call dispatch cost
    return q_mm + np.minimum(np.maximum(frac * (target_mm - q_mm), -max_step), max_step)


class PlayHysteresis:
    r"""Per-tendon Prandtl-Ishlinskii operator: backlash plus distributed-friction hysteresis.

    Each tendon carries ``K`` play (backlash) elements of half-widths
    :math:`r_k = w_0 + \frac{h}{2}\frac{k}{K-1}`, :math:`w_0 = \tfrac{1}{2}\text{backlash}`,
    and outputs their mean:

    .. math:: y_k \leftarrow \operatorname{clip}(y_k,\; x - r_k,\; x + r_k), \qquad
              y = \frac{1}{K}\sum_k y_k

    After a reversal the output stands still for ``backlash_mm`` of input travel, then
    follows with a slope growing linearly to 1 over a further ``hysteresis_mm``: the
    slip zone of a tendon in a sheath spreading from the motor to the tip (a parallel
    of Jenkins elements, the classical model of distributed Coulomb friction).
    The operator starts centred (``y = x = 0``). Tendon ``i``'s widths are scaled by
    ``tendon_scale[i]`` (:meth:`set_tendon_scale`): no two lumens and terminations are
    alike, so the pairs re-engage at different points after a reversal and the motion
    direction bends until both have.

    Parameters
    ----------
    n_tendons : int
    backlash_mm, hysteresis_mm : float
        Widths (input travel) of the dead band and of the hysteresis ramp, mm.
    n_elements : int
        ``K``; one element when there is no hysteresis.
    """

    def __init__(
        self, n_tendons: int, backlash_mm: float, hysteresis_mm: float, *, n_elements: int = 8
    ) -> None:
        if backlash_mm < 0 or hysteresis_mm < 0:
            raise ValueError("backlash_mm and hysteresis_mm must be >= 0")
        k = n_elements if hysteresis_mm > 0 else 1
        ramp = np.linspace(0.0, 1.0, k) if k > 1 else np.zeros(1)
        self._base_half_widths_mm = 0.5 * backlash_mm + 0.5 * hysteresis_mm * ramp
        self.half_widths_mm = np.tile(self._base_half_widths_mm, (n_tendons, 1))
        self._state = np.zeros((n_tendons, k))

    def set_tendon_scale(self, tendon_scale: ArrayLike) -> None:
        """Scale each tendon's backlash and hysteresis widths by its factor, shape (n,)."""
        scale = np.asarray(tendon_scale, dtype=np.float64)
        if scale.shape != (self._state.shape[0],) or np.any(scale < 0):
            raise ValueError(f"tendon_scale must be {self._state.shape[0]} factors >= 0")
        self.half_widths_mm = scale[:, None] * self._base_half_widths_mm

    def reset(self) -> None:
        """Return every element to the centred state (input and output 0)."""
        self._state[:] = 0.0

    def follow(self, x_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance through the inputs ``x_mm`` (T, n) in turn; the output after the last, (n,).

        The same element updates as ``T`` calls, with the bounds of all steps at once.
        When every tendon's inputs are monotone (non-decreasing or non-increasing, as
        a motor's lag toward one set-point is), only the first and the last step's
        bounds can bind: with ``lo_t = x_t - r``, ``hi_t = x_t + r`` monotone in ``t``
        (rounding is monotone too), ``clip(clip(y, lo_1, hi_1), lo_T, hi_T)`` is the
        state after all ``T`` clips. A clip selects one of its operands, so this is
        the same float, bit for bit, at two clips instead of ``T``.
        """
        state, half = self._state, self.half_widths_mm
        if len(x_mm) > 2 and all(
            col == sorted(col) or col == sorted(col, reverse=True) for col in x_mm.T.tolist()
        ):
            for row in (x_mm[0], x_mm[-1]):
                x = row[:, None]
                np.maximum(state, x - half, out=state)
                np.minimum(state, x + half, out=state)
        else:
            x = x_mm[:, :, None]
            for low, high in zip(x - half, x + half, strict=True):
                np.maximum(state, low, out=state)
                np.minimum(state, high, out=state)
        return np.add.reduce(self._state, axis=1) / self._state.shape[1]

    def copy(self) -> PlayHysteresis:
        """An independent copy (its own element states; the widths are never written)."""
        twin = copy.copy(self)
        twin._state = self._state.copy()
        return twin

    def __call__(self, x_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance with input ``x_mm`` (n,) and return the output (n,), mm."""
        x = x_mm[:, None]
        np.maximum(self._state, x - self.half_widths_mm, out=self._state)
        np.minimum(self._state, x + self.half_widths_mm, out=self._state)
        # the mean, as np.mean does it (add.reduce is what .sum calls)
        return np.add.reduce(self._state, axis=1) / self._state.shape[1]


class MotorHunting:
    r"""Hunting of the motors' PD loops about their set-points, seen at the tendons.

    A PD loop against Coulomb friction cannot hold its motor closer to the set-point than
    the friction over the proportional gain; with the amplifier's dead band and encoder
    quantization it hunts in a small limit cycle. The FPGA runs it at kHz, unsynchronized
    with the camera, so at 30 fps its phase is random. It is modelled per tendon as an
    Ornstein-Uhlenbeck process of stationary std ``sigma`` and correlation time ``tau``,
    exactly discretized over a sub-step ``dt``:

    .. math:: h \leftarrow a h + \sigma \sqrt{1 - a^2}\,\xi, \qquad
              a = e^{-\Delta t/\tau}, \quad \xi \sim \mathcal{N}(0, 1)

    so ``Var h = sigma^2`` and ``Corr(h(t), h(t + s)) = exp(-|s| / tau)`` at any sub-step.
    It is independent of the commands (the controller cannot cancel it).

    Parameters
    ----------
    n_tendons : int
    sigma_mm, tau_s : float
        Stationary std (mm) and correlation time (s, > 0).
    rng : numpy.random.Generator
        Draws the initial (stationary) state and every increment.
    """

    _BLOCK = 256  # sub-steps of normal draws fetched at once (one Generator call)

    def __init__(
        self, n_tendons: int, sigma_mm: float, tau_s: float, rng: np.random.Generator
    ) -> None:
        if sigma_mm < 0 or not tau_s > 0:
            raise ValueError("sigma_mm must be >= 0 and tau_s > 0")
        self.sigma_mm = sigma_mm
        self.tau_s = tau_s
        self._rng = rng
        self._draws = np.empty((0, n_tendons))
        self._next = 0
        self._coeffs: tuple[float, float, float] | None = None
        self.h_mm = sigma_mm * rng.standard_normal(n_tendons)

    def advance(self, dt_s: float, steps: int = 1) -> NDArray[np.float64]:
        """Advance ``steps`` times ``dt_s``; return the hunting offsets, shape (n,), mm."""
        if self._coeffs is None or self._coeffs[0] != dt_s:
            a = math.exp(-dt_s / self.tau_s)
            b = self.sigma_mm * math.sqrt(-math.expm1(-2.0 * dt_s / self.tau_s))
            self._coeffs = (dt_s, a, b)
        _, a, b = self._coeffs
        h = self.h_mm.tolist()
        left = steps
        while left > 0:  # on floats: the same products and sums as on arrays
            if self._next == len(self._draws):
                self._draws = self._rng.standard_normal((self._BLOCK, len(h)))
                self._next = 0
            take = min(left, len(self._draws) - self._next)
            # tendon by tendon (each its own recursion): no list per sub-step
            columns = self._draws[self._next : self._next + take].T.tolist()
            for i, column in enumerate(columns):
                hi = h[i]
                for x in column:
                    hi = a * hi + b * x
                h[i] = hi
            self._next += take
            left -= take
        self.h_mm = np.array(h)
        return self.h_mm


class TendonPlant:
    """Motors, friction and roll: tendon set-points in, true bending vector out.

    Parameters
    ----------
    section : TendonSection
    roll_rad, roll_drift_rad_per_s : float
        Actuation roll ``psi_0`` and its creep rate.
    gain : float
        Capstan gain ``exp(-mu W)`` of the distal displacement.
    anisotropy : float
        ``a`` in the per-tendon gain ``g (1 + a cos 2 beta_i)``.
    backlash_mm, hysteresis_mm : float
        See :class:`PlayHysteresis`.
    q_limit_mm, rate_limit_mm_s, motor_tau_s : float
        Motor position limit (symmetric), speed limit and lag time constant.
    backlash_spread : float
        Half-range ``s``: each reset draws tendon ``i``'s factor on backlash and
        hysteresis from ``U[1 - s, 1 + s]``.
    hunting_mm, hunting_tau_s : float
        Motor hunting (:class:`MotorHunting`); ``hunting_mm = 0`` turns it off.

    Notes
    -----
    :meth:`reset` takes the generator behind the per-tendon factors and the hunting;
    without one (or with both effects off) the plant is deterministic and every tendon
    has the nominal widths.
    """

    def __init__(
        self,
        section: TendonSection,
        *,
        roll_rad: float,
        roll_drift_rad_per_s: float,
        gain: float,
        anisotropy: float,
        backlash_mm: float,
        hysteresis_mm: float,
        q_limit_mm: float,
        rate_limit_mm_s: float,
        motor_tau_s: float,
        backlash_spread: float = 0.0,
        hunting_mm: float = 0.0,
        hunting_tau_s: float = 0.01,
    ) -> None:
        if not 0.0 <= backlash_spread < 1.0:
            raise ValueError("backlash_spread must be in [0, 1)")
        self.section = section
        self.roll_rad0 = roll_rad
        self.roll_drift_rad_per_s = roll_drift_rad_per_s
        self.tendon_gains = gain * (1.0 + anisotropy * np.cos(2.0 * section.tendon_angles_rad))
        self.q_limit_mm = q_limit_mm
        self.rate_limit_mm_s = rate_limit_mm_s
        self.motor_tau_s = motor_tau_s
        self._friction = PlayHysteresis(section.n_tendons, backlash_mm, hysteresis_mm)
        self.backlash_spread = backlash_spread
        self.hunting_mm = hunting_mm
        self.hunting_tau_s = hunting_tau_s
        self._hunting: MotorHunting | None = None
        self.tendon_scale = np.ones(section.n_tendons)
        self.t_s = 0.0
        self.q_motor_mm = np.zeros(section.n_tendons)
        self.q_distal_mm = np.zeros(section.n_tendons)
        self.slack = np.zeros(section.n_tendons, dtype=bool)
        self._any_slack = False
        self._pose_cache: tuple[NDArray[np.float64], float, NDArray[np.float64]] | None = None

    def reset(self, rng: np.random.Generator | None = None) -> None:
        """Straight section, motors at 0, friction centred, ``t = 0``, no slack tendon.

        ``rng`` draws the per-tendon backlash factors, then seeds the hunting.
        """
        n = self.section.n_tendons
        s = self.backlash_spread
        if rng is not None and s > 0:
            self.tendon_scale = rng.uniform(1.0 - s, 1.0 + s, n)
        else:
            self.tendon_scale = np.ones(n)
        self._friction.set_tendon_scale(self.tendon_scale)
        if rng is not None and self.hunting_mm > 0:
            self._hunting = MotorHunting(n, self.hunting_mm, self.hunting_tau_s, rng)
        else:
            self._hunting = None
        self._friction.reset()
        self.t_s = 0.0
        self.q_motor_mm = np.zeros(self.section.n_tendons)
        self.q_distal_mm = np.zeros(self.section.n_tendons)
        self.slack[:] = False
        self._any_slack = False

    def set_slack(self, tendon: int) -> None:
        """Tendon ``tendon`` stops transmitting: its distal displacement stays where it is.

        A fault (:mod:`continuum_servo.sim.faults`): the tendon slipped at its motor-side
        termination, so the motor turns on but the sheath's friction holds the distal end.
        """
        self.slack[tendon] = True
        self._any_slack = True

    def clip_setpoint(self, q_setpoint_mm: ArrayLike) -> NDArray[np.float64]:
        """Check the shape and clip to the position limits, shape (n,)."""
        return clip_setpoint(q_setpoint_mm, self.section.n_tendons, self.q_limit_mm)

    @property
    def roll_rad(self) -> float:
        """True actuation roll ``psi(t)``, wrapped to [-pi, pi)."""
        return float(wrap_angle(self.roll_rad0 + self.roll_drift_rad_per_s * self.t_s))

    @property
    def bending_rad(self) -> NDArray[np.float64]:
        """True bending vector ``R(psi) A^+ q_d``, shape (2,)."""
        b_model = bending_from_tendons(self.q_distal_mm, self.section)
        return rotation_matrix(self.roll_rad) @ b_model

    @property
    def bending_tendon_rad(self) -> NDArray[np.float64]:
        """Bending vector in the tendons' frame (before the roll), ``A^+ q_d``, shape (2,)."""
        return bending_from_tendons(self.q_distal_mm, self.section)

    @property
    def tip2base(self) -> NDArray[np.float64]:
        """Tip (camera) pose of the constant-curvature section, shape (4, 4), mm (a copy).

        Kept until the state moves: a frame asks for it several times (render, ground
        truth, patch truth), and every sub-step or reset assigns a new ``q_distal_mm``.
        """
        key = (self.q_distal_mm, self.t_s)
        cached = self._pose_cache
        if cached is None or cached[0] is not key[0] or cached[1] != key[1]:
            pose = tip_pose_from_bending(self.bending_rad, self.section.length_mm)
            self._pose_cache = cached = (key[0], key[1], pose)
        return cached[2].copy()

    def advance(self, q_setpoint_mm: ArrayLike, duration_s: float, substeps: int) -> None:
        """Integrate ``duration_s`` in ``substeps`` equal sub-steps toward the set-point."""
        target = self.clip_setpoint(q_setpoint_mm)
        dt = duration_s / substeps
        for _ in range(substeps):
            self.substep(target, dt)

    def substeps(self, target_mm: NDArray[np.float64], dt_s: float, count: int) -> None:
        """``count`` sub-steps toward ``target_mm``: exactly ``count`` :meth:`substep` calls.

        The motors and the hunting advance on floats and the play operator on its
        element states sub-step by sub-step, in the same operations; the distal
        displacement, which no sub-step reads, is formed once at the end. A camera
        frame's ten sub-steps cost about a third of ten calls.
        """
        if count <= 0:
            return
        frac = 1.0 if self.motor_tau_s == 0.0 else -math.expm1(-dt_s / self.motor_tau_s)
        max_step = self.rate_limit_mm_s * dt_s
        lo = -max_step
        columns = []  # each motor's positions after each sub-step
        for x, g in zip(self.q_motor_mm.tolist(), target_mm.tolist(), strict=True):
            column = []
            for _ in range(count):  # motor_substep's arithmetic on floats
                d = frac * (g - x)
                if d < lo:  # np.maximum(d, lo), then np.minimum(., max_step)
                    d = lo
                elif d > max_step:
                    d = max_step
                x += d
                column.append(x)
            columns.append(column)
        for _ in range(count):  # the same sums of the same increments as sub-step by sub-step
            self.t_s += dt_s
        path = np.array(columns).T  # (count, n)
        self.q_motor_mm = path[-1].copy()
        q_tendon = self._friction.follow(path)
        if self._hunting is not None:
            q_tendon = q_tendon + self._hunting.advance(dt_s, count)
        self._set_distal(self.tendon_gains * q_tendon)

    def substep(self, target_mm: NDArray[np.float64], dt_s: float) -> None:
        """One physics sub-step toward an already clipped set-point ``target_mm`` (n,)."""
        self.q_motor_mm = motor_substep(
            self.q_motor_mm, target_mm, dt_s, self.motor_tau_s, self.rate_limit_mm_s
        )
        q_tendon = self._friction(self.q_motor_mm)
        if self._hunting is not None:
            # The hunting bypasses the play: it is far smaller than the tendon's elastic
            # pre-sliding range, so the taut tendon passes it on as a spring would.
            q_tendon = q_tendon + self._hunting.advance(dt_s)
        self._set_distal(self.tendon_gains * q_tendon)
        self.t_s += dt_s

    def _set_distal(self, q_distal: NDArray[np.float64]) -> None:
        """The new distal displacements; a slack tendon's stays where it was."""
        self.q_distal_mm = (
            np.where(self.slack, self.q_distal_mm, q_distal) if self._any_slack else q_distal
        )
