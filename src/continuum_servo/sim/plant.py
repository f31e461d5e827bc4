"""The true plant: motors, tendon friction in the path, and the actuation roll.

Chain per physics sub-step (docs/simulator.md, "Plant"):

1. motors: ``q_m`` follows the clipped set-point through a first-order lag with a rate
   limit (:func:`motor_substep`);
2. tendons: the distal displacement is ``q_d,i = g_i P_i(q_m,i)`` with ``P`` a
   Prandtl-Ishlinskii play operator per tendon (backlash and hysteresis,
   :class:`PlayHysteresis`) and ``g_i = exp(-mu W) (1 + a cos 2 beta_i)`` the capstan gain
   with anisotropy ``a``;
3. bending: ``b_true = R(psi(t)) A^+ q_d`` with ``psi(t) = psi_0 + psi_dot t``.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.geometry import rotation_matrix, wrap_angle
from continuum_servo.kinematics import TendonSection, bending_from_tendons

__all__ = ["PlayHysteresis", "TendonPlant", "motor_substep"]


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
    return q_mm + np.clip(frac * (target_mm - q_mm), -max_step, max_step)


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
    The operator starts centred (``y = x = 0``).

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
        self.half_widths_mm = 0.5 * backlash_mm + 0.5 * hysteresis_mm * ramp
        self._state = np.zeros((n_tendons, k))

    def reset(self) -> None:
        """Return every element to the centred state (input and output 0)."""
        self._state[:] = 0.0

    def __call__(self, x_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Advance with input ``x_mm`` (n,) and return the output (n,), mm."""
        x = x_mm[:, None]
        np.clip(self._state, x - self.half_widths_mm, x + self.half_widths_mm, out=self._state)
        return self._state.mean(axis=1)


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
    ) -> None:
        self.section = section
        self.roll_rad0 = roll_rad
        self.roll_drift_rad_per_s = roll_drift_rad_per_s
        self.tendon_gains = gain * (1.0 + anisotropy * np.cos(2.0 * section.tendon_angles_rad))
        self.q_limit_mm = q_limit_mm
        self.rate_limit_mm_s = rate_limit_mm_s
        self.motor_tau_s = motor_tau_s
        self._friction = PlayHysteresis(section.n_tendons, backlash_mm, hysteresis_mm)
        self.t_s = 0.0
        self.q_motor_mm = np.zeros(section.n_tendons)
        self.q_distal_mm = np.zeros(section.n_tendons)
        self.slack = np.zeros(section.n_tendons, dtype=bool)

    def reset(self) -> None:
        """Straight section, motors at 0, friction centred, ``t = 0``, no slack tendon."""
        self._friction.reset()
        self.t_s = 0.0
        self.q_motor_mm = np.zeros(self.section.n_tendons)
        self.q_distal_mm = np.zeros(self.section.n_tendons)
        self.slack[:] = False

    def set_slack(self, tendon: int) -> None:
        """Tendon ``tendon`` stops transmitting: its distal displacement stays where it is.

        A fault (:mod:`continuum_servo.sim.faults`): the tendon slipped at its motor-side
        termination, so the motor turns on but the sheath's friction holds the distal end.
        """
        self.slack[tendon] = True

    def clip_setpoint(self, q_setpoint_mm: ArrayLike) -> NDArray[np.float64]:
        """Check the shape and clip to the position limits, shape (n,)."""
        q = np.asarray(q_setpoint_mm, dtype=np.float64)
        if q.shape != (self.section.n_tendons,):
            raise ValueError(
                f"q_setpoint_mm must have shape ({self.section.n_tendons},), got {q.shape}"
            )
        if not np.all(np.isfinite(q)):
            raise ValueError("q_setpoint_mm must be finite")
        return np.clip(q, -self.q_limit_mm, self.q_limit_mm)

    @property
    def roll_rad(self) -> float:
        """True actuation roll ``psi(t)``, wrapped to [-pi, pi)."""
        return float(wrap_angle(self.roll_rad0 + self.roll_drift_rad_per_s * self.t_s))

    @property
    def bending_rad(self) -> NDArray[np.float64]:
        """True bending vector ``R(psi) A^+ q_d``, shape (2,)."""
        b_model = bending_from_tendons(self.q_distal_mm, self.section)
        return rotation_matrix(self.roll_rad) @ b_model

    def advance(self, q_setpoint_mm: ArrayLike, duration_s: float, substeps: int) -> None:
        """Integrate ``duration_s`` in ``substeps`` equal sub-steps toward the set-point."""
        target = self.clip_setpoint(q_setpoint_mm)
        dt = duration_s / substeps
        for _ in range(substeps):
            self.substep(target, dt)

    def substep(self, target_mm: NDArray[np.float64], dt_s: float) -> None:
        """One physics sub-step toward an already clipped set-point ``target_mm`` (n,)."""
        self.q_motor_mm = motor_substep(
            self.q_motor_mm, target_mm, dt_s, self.motor_tau_s, self.rate_limit_mm_s
        )
        q_distal = self.tendon_gains * self._friction(self.q_motor_mm)
        self.q_distal_mm = np.where(self.slack, self.q_distal_mm, q_distal)
        self.t_s += dt_s
