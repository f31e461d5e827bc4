r"""Ground truth of a simulated plant: its small-signal map ``M`` and its hysteresis loop.

Both work on a *copy* of a :class:`~continuum_servo.sim.catheter.SimulatedCatheter`
(effect or physics plant alike), with the motors' hunting off, stepping the plant frame
by frame without rendering; the original is untouched.

``M`` maps the image motion the controller's model predicts for a tendon step,
``c = J dq`` (:func:`~continuum_servo.kinematics.image_jacobian` at the straight pose,
image centre, nominal depth), to the motion ``v`` the scene point under the image centre
really makes. For each sign ``s``, the probe first steps each antagonistic pair by
``s take_up`` (taking up the play and the friction's dead band in that direction), then
by ``s delta`` more and measures ``v``; with the two pairs' columns
``M_s = [v_a\ v_b][c_a\ c_b]^{-1}``. Its polar decomposition ``M = R(\theta) S`` gives
the rotation ``theta``, the scale ``sqrt(det M)`` and the anisotropy ``sigma_1 / sigma_2``.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from continuum_servo.kinematics import image_jacobian
from continuum_servo.sim.catheter import SimulatedCatheter

__all__ = ["SmallSignal", "hysteresis_sweep", "quiet_copy", "small_signal_map", "step_frames"]


@dataclass(frozen=True)
class SmallSignal:
    """The small-signal map of one probe direction.

    Attributes
    ----------
    matrix : ndarray, shape (2, 2)
        ``M`` with ``v = M c``.
    rotation_deg, scale, anisotropy : float
        Polar decomposition: the rotation of ``M``, ``sqrt |det M|``, ``sigma_1 / sigma_2``.
    """

    matrix: NDArray[np.float64]
    rotation_deg: float
    scale: float
    anisotropy: float

    @classmethod
    def of(cls, m: NDArray[np.float64]) -> SmallSignal:
        """Decompose ``m`` (2, 2)."""
        sv = np.linalg.svd(m, compute_uv=False)
        rot = math.degrees(math.atan2(m[1, 0] - m[0, 1], m[0, 0] + m[1, 1]))
        return cls(m, rot, math.sqrt(abs(np.linalg.det(m))), float(sv[0] / max(sv[1], 1e-12)))


def quiet_copy(sim: SimulatedCatheter) -> SimulatedCatheter:
    """A deep copy of ``sim`` with the motors' hunting switched off."""
    twin = copy.deepcopy(sim)
    twin._plant._hunting = None
    return twin


def step_frames(sim: SimulatedCatheter, q_mm: NDArray[np.float64], frames: int) -> None:
    """Advance the plant ``frames`` camera frames toward ``q_mm`` without rendering."""
    plant = sim._plant
    target = plant.clip_setpoint(q_mm)
    n_sub = sim.env.robot.substeps
    for _ in range(frames):
        for _ in range(n_sub):
            plant.substep(target, sim.dt_s / n_sub)


def _centre_point_base(sim: SimulatedCatheter) -> NDArray[np.float64]:
    """Where the optical axis meets the fixture plane, base frame (3,) mm."""
    pose = sim.tip2base
    origin, axis = pose[:3, 3], pose[:3, 2]
    t = (sim.plane_z_mm - origin[2]) / axis[2]
    return origin + t * axis


def small_signal_map(
    sim: SimulatedCatheter,
    *,
    delta_mm: float = 0.05,
    take_up_mm: float = 0.25,
    settle_frames: int = 8,
) -> dict[str, SmallSignal]:
    """``M`` at the plant's current state for positive and negative steps (``"+"``, ``"-"``).

    Parameters
    ----------
    sim : SimulatedCatheter
        Probed on a quiet copy, from its current motor positions.
    delta_mm : float
        Tendon step of each pair (pull one, release its antagonist), mm.
    take_up_mm : float
        The step first made in the same direction, to take up the play and the
        friction's dead band (they reach 0.1 mm of motor travel on the presets).
    settle_frames : int
        Frames after each step before the image is read (motors and rod at rest).
    """
    n = sim.section.n_tendons
    q0 = sim.q_motor_mm
    jac = image_jacobian(np.zeros(n), sim.section, sim.camera, depth_mm=sim.fixture_distance_mm)
    axes = []
    for pair in (0, 1):
        e = np.zeros(n)
        e[pair], e[(pair + n // 2) % n] = 1.0, -1.0
        axes.append(e)
    out = {}
    for sign, label in ((1.0, "+"), (-1.0, "-")):
        cols_v, cols_c = [], []
        for e in axes:
            twin = quiet_copy(sim)
            step_frames(twin, q0 + sign * take_up_mm * e, settle_frames)
            point = _centre_point_base(twin)
            before = twin.project_px(point)
            step_frames(twin, q0 + sign * (take_up_mm + delta_mm) * e, settle_frames)
            cols_v.append(twin.project_px(point) - before)
            cols_c.append(jac @ (sign * delta_mm * e))
        out[label] = SmallSignal.of(
            np.column_stack(cols_v) @ np.linalg.inv(np.column_stack(cols_c))
        )
    return out


def hysteresis_sweep(
    sim: SimulatedCatheter, *, amplitude_mm: float, rate_mm_s: float, pair: int = 0
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """A triangle ``0 -> +A -> -A -> +A`` on one tendon pair; motor input and tip angle.

    Returns
    -------
    q_mm, bend_deg : ndarray, shape (T,)
        The pair's motor displacement and the tip's bending toward that pair's tendon,
        every frame (a quiet copy of ``sim``).
    """
    twin = quiet_copy(sim)
    n = sim.section.n_tendons
    e = np.zeros(n)
    e[pair], e[(pair + n // 2) % n] = 1.0, -1.0
    step = rate_mm_s * sim.dt_s
    legs = [amplitude_mm, -amplitude_mm, amplitude_mm]
    q, qs, bends = 0.0, [], []
    angle = sim.section.tendon_angles_rad[pair]
    towards = np.array([math.cos(angle), math.sin(angle)])  # in the tendons' frame
    for end in legs:
        while abs(end - q) > 1e-12:
            q += float(np.clip(end - q, -step, step))
            step_frames(twin, q * e, 1)
            b_tendon = twin._plant.bending_tendon_rad
            qs.append(twin.q_motor_mm @ e / 2.0)
            bends.append(math.degrees(float(b_tendon @ towards)))
    return np.array(qs), np.array(bends)
