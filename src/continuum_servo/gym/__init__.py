"""A Gymnasium environment on the simulator: ``ContinuumServo-v0`` (docs/robustness.md).

Importing this package registers the id::

    import gymnasium
    import continuum_servo.gym  # noqa: F401  (registers ContinuumServo-v0)

    env = gymnasium.make("ContinuumServo-v0", env="one-bend", observation="features",
                         action="image")

Needs the ``gym`` extra (``pip install continuum-servo[gym]``).
"""

from __future__ import annotations

import gymnasium

from continuum_servo.gym.env import ContinuumServoEnv

__all__ = ["ENV_ID", "ContinuumServoEnv"]

ENV_ID = "ContinuumServo-v0"

if ENV_ID not in gymnasium.registry:
    gymnasium.register(id=ENV_ID, entry_point="continuum_servo.gym.env:ContinuumServoEnv")
