"""Policies for ``ContinuumServo-v0``: the built-in visual servo, and a random baseline.

:class:`ServoPolicy` is the project's controller (:class:`~continuum_servo.control.
ServoController` with an orientation estimator) reading the environment's observation:
the target (when this frame saw it), the measured flow with its validity and quality,
exactly what it reads in a trial. It sends its tendon step (action ``"tendons"``) or
its image-space command ``c = J dq`` (action ``"image"``, which the environment maps back
through ``J^+``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from continuum_servo.adaptation import make_estimator
from continuum_servo.control import ServoController

__all__ = ["RandomPolicy", "ServoPolicy", "run_episode"]


@dataclass(frozen=True)
class _Motion:
    """The image motion of an observation (what the controller reads)."""

    flow: NDArray[np.float64]
    valid: bool
    quality: float


class ServoPolicy:
    """The built-in servo as a policy of a :class:`~continuum_servo.gym.ContinuumServoEnv`.

    Parameters
    ----------
    env : gymnasium.Env
        The environment (wrapped or not); its limits and model Jacobian are used.
    estimator : str
        ``"iir"``, ``"none"`` or ``"kalman"`` (:func:`~continuum_servo.adaptation.make_estimator`).
    alpha : float
        The IIR's alpha.
    """

    def __init__(self, env: Any, estimator: str = "iir", alpha: float = 0.95) -> None:
        self.env = env.unwrapped
        self.estimator, self.alpha = estimator, alpha
        self.reset()

    def reset(self) -> None:
        """Forget everything learnt (call at each episode's reset)."""
        params = {"alpha": self.alpha} if self.estimator == "iir" else {}
        base = self.env
        self.controller = ServoController(
            base.config, base.jacobian, make_estimator(self.estimator, **params), base.centre_px
        )
        self.q_mm = np.zeros(base.environment.section.n_tendons)

    def __call__(self, observation: Any) -> NDArray[np.float32]:
        """The action for an observation (features or the ``"image"`` dict)."""
        f = np.asarray(observation["features"] if isinstance(observation, dict) else observation)
        target = f[0:2].astype(np.float64) if f[2] > 0.5 else None
        motion = _Motion(f[3:5].astype(np.float64), bool(f[5] > 0.5), float(f[6]))
        out = self.controller.step(target, motion, self.q_mm)
        self.q_mm = out.q_setpoint_mm
        action = out.dq_mm if self.env.action == "tendons" else out.command_px
        space = self.env.action_space
        return np.clip(action, space.low, space.high).astype(np.float32)


class RandomPolicy:
    """Uniform random actions from the environment's action space (seeded)."""

    def __init__(self, env: Any, seed: int = 0) -> None:
        self.space = env.action_space
        self.space.seed(seed)

    def reset(self) -> None:
        """Nothing to forget."""

    def __call__(self, observation: Any) -> NDArray[np.float32]:
        """A random action."""
        return self.space.sample()


def run_episode(env: Any, policy: Any, seed: int) -> dict[str, float]:
    """One episode: ``{"return", "steps", "terminated", "final_distance_px"}``."""
    obs, info = env.reset(seed=seed)
    policy.reset()
    total, steps, terminated, truncated = 0.0, 0, False, False
    while not (terminated or truncated):
        obs, reward, terminated, truncated, info = env.step(policy(obs))
        total += reward
        steps += 1
    return {
        "return": total,
        "steps": float(steps),
        "terminated": float(terminated),
        "final_distance_px": float(info["distance_px"]),
    }
