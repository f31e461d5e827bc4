"""``ContinuumServo-v0``: the simulated catheter as a Gymnasium environment.

One step is one camera period (1/30 s). The policy takes the controller's place: each
frame goes through the project's one per-frame pipeline, :class:`~continuum_servo.loop.
ServoLoop` (safety gate, target provider, feature tracker), exactly as in a trial, with
a controller that only reports what it saw (the policy decides at the next step), and
the action becomes tendon set-points through the rig's limits.

Observation ``"features"``: float32 ``(9,)``, ``[target_x_px, target_y_px, target_visible,
flow_x_px, flow_y_px, flow_valid, flow_quality, command_x_px, command_y_px]``: the last
detected target (the image centre until one is seen), whether this frame saw it, the
image motion measured between the last two frames, and the image-space command sent
last (``c = J dq``). ``"image"`` adds the frame: ``{"features": (9,), "frame": (380, 400)
uint8}`` (``(H, W, 3)`` for a dot marker).

Action ``"image"``: an image-space command ``c`` in px per frame, ``|c_i| <= c_max``
(``c_max``: the rate limit's step through the model Jacobian's largest singular value at
rest), turned into ``dq = J^+ c`` (damped, model Jacobian at the current set-points);
``"tendons"``: increments ``dq`` in mm per frame, ``|dq_i| <= rate_limit / fps``. Both
then pass the rig's rate and position limits (:func:`~continuum_servo.control.limit_step`).

Reward per step: ``-d / d_0``, the true target's distance to the centre over its
distance at reset (the image's half-diagonal while it is out of view), plus ``bonus``
on the step that terminates. ``terminated``: the true target stayed within ``tol_px``
(10 px) for ``hold_s`` (1 s); ``truncated``: ``seconds`` of simulated time passed.
``info``: ``true_roll_deg``, ``true_target_px`` (``(2,)``, NaN out of view),
``distance_px``, ``t_s``, ``reason`` (the safety gate's or ``"ok"``).
"""

from __future__ import annotations

import math
from typing import Any, ClassVar

import gymnasium
import numpy as np
from gymnasium import spaces
from numpy.typing import NDArray

from continuum_servo.control import (
    ControllerConfig,
    ControlOutput,
    damped_pseudo_inverse,
    limit_step,
)
from continuum_servo.jacobians import ModelJacobian
from continuum_servo.loop import ServoLoop, make_target
from continuum_servo.sim import (
    FaultyCatheter,
    SimulatedCatheter,
    environment_with_faults,
    faults_from_spec,
    load_environment,
)
from continuum_servo.tasks import DEFAULT_MOTION, parse_motion

__all__ = ["ACTIONS", "OBSERVATIONS", "TASKS", "ContinuumServoEnv"]

TASKS = ("target", "track")  # one marker to centre (sequence: several, not here)
OBSERVATIONS = ("features", "image")
ACTIONS = ("image", "tendons")
N_FEATURES = 9


class ContinuumServoEnv(gymnasium.Env):
    """The visual-servo task on the simulator (module docstring).

    Parameters
    ----------
    env : str
        Simulator preset or environment TOML file.
    task : {"target", "track"}
        ``"target"``: centre the marker; ``"track"``: the same with the scene moving by
        :data:`continuum_servo.tasks.DEFAULT_MOTION`.
    observation : {"features", "image"}
    action : {"image", "tendons"}
    faults : str, optional
        Fault injection, a TOML file or an inline spec (docs/faults.md).
    seconds : float
        Time limit of an episode (truncation), s.
    tol_px, hold_s, bonus : float
        Convergence: within ``tol_px`` for ``hold_s``; the reward's bonus for it.
    render_mode : {"rgb_array"}, optional
        :meth:`render` returns the last frame as RGB.
    """

    metadata: ClassVar[dict[str, Any]] = {"render_modes": ["rgb_array"], "render_fps": 30}

    def __init__(
        self,
        env: str = "one-bend",
        task: str = "target",
        observation: str = "features",
        action: str = "image",
        faults: str | None = None,
        seconds: float = 15.0,
        tol_px: float = 10.0,
        hold_s: float = 1.0,
        bonus: float = 10.0,
        render_mode: str | None = None,
    ) -> None:
        for name, value, choices in (
            ("task", task, TASKS),
            ("observation", observation, OBSERVATIONS),
            ("action", action, ACTIONS),
        ):
            if value not in choices:
                raise ValueError(f"{name}: expected one of {', '.join(choices)}, got {value!r}")
        environment = load_environment(env)
        if faults is not None:
            environment = environment_with_faults(
                environment, faults_from_spec(faults, environment.faults)
            )
        self.environment = environment
        self.task, self.observation, self.action = task, observation, action
        self.seconds, self.tol_px, self.hold_s, self.bonus = seconds, tol_px, hold_s, bonus
        self.render_mode = render_mode
        robot, camera = environment.robot, environment.pinhole_camera
        self.config = ControllerConfig(
            q_limit_mm=robot.q_limit_mm,
            rate_limit_mm_s=robot.rate_limit_mm_s,
            dt_s=1.0 / environment.camera.fps,
        )
        self.jacobian = ModelJacobian(environment.section, camera, environment.fixture_distance_mm)
        self.centre_px = camera.centre_px
        n = environment.section.n_tendons
        max_dq = self.config.rate_limit_mm_s * self.config.dt_s
        j0 = self.jacobian.matrix(np.zeros(n), self.centre_px)
        self.max_command_px = float(max_dq * np.linalg.norm(j0, 2))
        w, h = camera.width_px, camera.height_px
        self._half_diagonal = 0.5 * math.hypot(w, h)
        big = float(max(w, h))
        low = np.array([0, 0, 0, -big, -big, 0, 0, -big, -big], dtype=np.float32)
        high = np.array([w, h, 1, big, big, 1, 1, big, big], dtype=np.float32)
        features = spaces.Box(low, high, dtype=np.float32)
        frame_shape = (h, w, 3) if environment.scene.marker == "dot" else (h, w)
        self.observation_space = (
            features
            if observation == "features"
            else spaces.Dict(
                {
                    "features": features,
                    "frame": spaces.Box(0, 255, frame_shape, dtype=np.uint8),
                }
            )
        )
        bound = self.max_command_px if action == "image" else max_dq
        size = 2 if action == "image" else n
        self.action_space = spaces.Box(-bound, bound, (size,), dtype=np.float32)
        self._sim: FaultyCatheter | None = None

    # ------------------------------------------------------------------ episode
    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[Any, dict[str, Any]]:
        """Start an episode: a new scene and marker placement from ``seed``."""
        super().reset(seed=seed)
        sim_seed = int(self.np_random.integers(0, 2**31 - 1))
        env = self.environment
        if self._sim is None:  # one simulator: it keeps the last seed's scene
            motion = parse_motion(DEFAULT_MOTION).offset_px if self.task == "track" else None
            sim = SimulatedCatheter(env, seed=sim_seed, motion=motion)
            self._sim = FaultyCatheter(sim, env.faults, sim_seed)
        self._loop = ServoLoop(_PolicySlot(self.centre_px), make_target("marker", env.scene.marker))
        self._q = np.zeros(env.section.n_tendons)
        self._command = np.zeros(2)
        self._target: NDArray[np.float64] = self.centre_px.copy()
        self._within_s = 0.0
        delivery = self._sim.reset_delivery(seed=sim_seed)
        obs, info = self._perceive(delivery)
        self._d0 = max(info["distance_px"], 1.0)
        return obs, info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        """Apply the action for one camera period; observe the next frame."""
        if self._sim is None:
            raise RuntimeError("call reset() before step()")
        a = np.clip(np.asarray(action, dtype=np.float64).reshape(-1), -1e9, 1e9)
        a = np.nan_to_num(a, nan=0.0)
        jac = self.jacobian.matrix(self._q, self._target)
        if self.action == "image":
            c = np.clip(a, -self.max_command_px, self.max_command_px)
            dq = damped_pseudo_inverse(jac, self.config.damping_px_per_mm) @ c
        else:
            dq = a
        self._q, dq = limit_step(self._q, dq, self.config)
        self._command = jac @ dq
        obs, info = self._perceive(self._sim.step_delivery(self._q))
        d = info["distance_px"]
        self._within_s = self._within_s + self.config.dt_s if d <= self.tol_px else 0.0
        terminated = self._within_s >= self.hold_s - 1e-9
        truncated = not terminated and info["t_s"] >= self.seconds - 1e-9
        reward = -d / self._d0 + (self.bonus if terminated else 0.0)
        return obs, float(reward), bool(terminated), bool(truncated), info

    def render(self) -> NDArray[np.uint8] | None:
        """The last frame as RGB (``render_mode="rgb_array"``)."""
        if self.render_mode != "rgb_array":
            return None
        import cv2

        frame = self._frame
        code = cv2.COLOR_GRAY2RGB if frame.ndim == 2 else cv2.COLOR_BGR2RGB
        return cv2.cvtColor(frame, code)

    # ------------------------------------------------------------------ helpers
    def _perceive(self, delivery: Any) -> tuple[Any, dict[str, Any]]:
        """The loop's safety gate, target provider and tracker on what arrived."""
        sim = self._sim
        assert sim is not None
        step = self._loop.step(sim.t_s, delivery, self._q)
        motion, detected = step.motion, step.target_px
        # What arrived (also when the gate rejected it), or a black frame when nothing did.
        self._frame = np.zeros(sim.frame_shape, np.uint8) if delivery is None else delivery[1]
        if detected is not None:
            self._target = np.asarray(detected, dtype=np.float64)
        features = np.array(
            [
                *self._target,
                detected is not None,
                *np.nan_to_num(np.asarray(motion.flow, dtype=np.float64)),
                bool(motion.valid),
                float(np.nan_to_num(motion.quality)),
                *self._command,
            ],
            dtype=np.float64,
        )
        space = (
            self.observation_space
            if self.observation == "features"
            else self.observation_space["features"]
        )
        features = np.clip(features, space.low, space.high).astype(np.float32)
        truth = sim.marker_px()
        true_px = np.full(2, np.nan) if truth is None else np.asarray(truth, dtype=np.float64)
        distance = (
            self._half_diagonal if truth is None else float(np.hypot(*(true_px - self.centre_px)))
        )
        info = {
            "true_roll_deg": math.degrees(sim.true_roll_rad),
            "true_target_px": true_px,
            "distance_px": distance,
            "t_s": float(sim.t_s),
            "reason": "ok" if step.admission.accepted else str(step.admission.reason),
        }
        if self.observation == "features":
            return features, info
        return {"features": features, "frame": np.array(self._frame, copy=True)}, info


class _PolicySlot:
    """The loop's controller while a policy drives: it reports a hold, moves nothing.

    The policy's action for a frame comes with the next :meth:`ContinuumServoEnv.step`,
    after the observation, so the loop's own output is a hold (``reason="policy"``).
    """

    def __init__(self, centre_px: NDArray[np.float64]) -> None:
        self.centre_px = centre_px

    def step(self, target_px: Any, motion: Any, q_setpoint_now_mm: Any) -> ControlOutput:
        q = np.asarray(q_setpoint_now_mm, dtype=np.float64)
        error = np.zeros(2) if target_px is None else self.centre_px - np.asarray(target_px)
        zeros = np.zeros(2)
        return ControlOutput(
            q.copy(), np.zeros_like(q), zeros, zeros, error, 0.0, None, True, "policy"
        )
