r"""Ground truth of the correction: the plant's small-signal ``M`` at its current state.

The controller commands an image motion ``c`` through its model Jacobian,
``dq = J^+ c``; the tip's true image motion is ``v = M c``. :func:`probe_true_matrix`
measures ``M`` on a copy of the plant (the running simulation is not touched), column
by column: for each image direction ``e_j`` and each sign ``sigma``, the copy first
moves ``sigma T_j`` to take up the backlash and hysteresis in that direction, then a
further ``sigma dq_j`` (``dq_j = J^+ (delta e_j)``), and the marker's image motion over
that last step, divided by ``sigma delta``, is the column's slope in that direction:

.. math:: M e_j = \frac{1}{2} \sum_{\sigma = \pm 1}
          \frac{p(q + \sigma (T_j + dq_j)) - p(q + \sigma T_j)}{\sigma \delta}

The copy has no hunting, no motor lag and no roll creep (frozen at its current roll);
the image has no noise (positions are projected, not rendered). ``T_j`` is ``dq_j``
scaled so that its largest tendon moves the widest play element's full width, so
every tendon that ``dq_j`` moves appreciably has its slack taken up.

:func:`polar_summary` reduces ``M`` to what an estimator should learn: the rotation
of its polar decomposition (``true_rotation_deg``; the correction is its negative),
its scale and its anisotropy (:func:`continuum_servo.geometry.polar_parts`).
"""

from __future__ import annotations

import copy
import math

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.geometry import polar_parts
from continuum_servo.sim.catheter import SimulatedCatheter, project_from_pose
from continuum_servo.sim.plant import TendonPlant

__all__ = ["polar_summary", "probe_true_matrix"]


def _probe_copy(plant: TendonPlant) -> TendonPlant:
    """A copy that follows set-points at once, without hunting or roll creep."""
    probe = copy.copy(plant)
    probe._friction = plant._friction.copy()
    probe._hunting = None
    probe.roll_rad0 = plant.roll_rad
    probe.roll_drift_rad_per_s = 0.0
    probe.motor_tau_s = 0.0
    probe.rate_limit_mm_s = math.inf
    probe.t_s = 0.0
    return probe


def probe_true_matrix(
    sim: SimulatedCatheter,
    command_jacobian: ArrayLike,
    *,
    point_base_mm: ArrayLike | None = None,
    step_px: float = 2.0,
) -> NDArray[np.float64] | None:
    """The plant's small-signal ``M`` (command px -> true image px) at its current state.

    Parameters
    ----------
    sim : SimulatedCatheter
        Probed through a copy of its plant; left unchanged.
    command_jacobian : array_like, shape (2, n)
        The controller's ``J`` (px/mm) through which a command becomes ``dq``.
    point_base_mm : array_like, shape (3,), optional
        Scene point whose image motion is measured; default the marker centre.
    step_px : float
        ``delta``, the commanded image step, px.

    Returns
    -------
    ndarray, shape (2, 2), or None
        None for a plant other than :class:`~continuum_servo.sim.plant.TendonPlant`
        (the physics plant is not probed).
    """
    if not isinstance(sim._plant, TendonPlant):
        return None
    jac = np.asarray(command_jacobian, dtype=np.float64)
    pinv = np.linalg.pinv(jac)
    point = sim.marker_base_mm if point_base_mm is None else np.asarray(point_base_mm, float)
    plant = sim._plant
    widest = float(np.max(plant._friction.half_widths_mm, initial=0.0)) * 2.0
    q0 = plant.q_motor_mm.copy()

    def image_after(probe: TendonPlant, q: NDArray[np.float64]) -> NDArray[np.float64]:
        probe.substep(probe.clip_setpoint(q), 1.0)
        return project_from_pose(probe.tip2base, point, sim.camera)

    m = np.zeros((2, 2))
    for j in range(2):
        dq = pinv @ (step_px * np.eye(2)[j])
        peak = float(np.max(np.abs(dq)))
        if peak == 0.0:
            continue
        take_up = dq * ((widest + 1e-6) / peak)
        for sign in (1.0, -1.0):
            probe = _probe_copy(plant)
            before = image_after(probe, q0 + sign * take_up)
            after = image_after(probe, q0 + sign * (take_up + dq))
            m[:, j] += 0.5 * (after - before) / (sign * step_px)
    return m


def polar_summary(matrix: ArrayLike) -> dict[str, float]:
    """``true_rotation_deg``, ``true_scale`` and ``true_anisotropy`` of a true ``M``."""
    phi, scale, aniso = polar_parts(matrix)
    return {
        "true_rotation_deg": math.degrees(phi),
        "true_scale": scale,
        "true_anisotropy": aniso,
    }
