"""The physics plant: a Cosserat rod in the tube, tendons with capstan friction (docs/physics.md).

Selected by ``plant = "physics"`` in an environment file or ``--plant physics``; needs the
``physics`` extra (numba; PyElastica is the reference the fused step is checked against).
The solver modules (``rod``, ``mechanics``, ``plant``) import numba: import them lazily.
"""

from continuum_servo.sim.physics.config import SHAFT_PRESETS, PhysicsConfig

__all__ = ["SHAFT_PRESETS", "PhysicsConfig"]
