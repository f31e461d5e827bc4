"""Teleoperation in image directions, corrected by the learnt orientation R(theta_hat).

The operator pushes the view in an image direction ``d`` (arrow keys, or a scripted
operator in simulation). Without correction the tendons are commanded by ``J^+ u``
and, inside a tortuous path, the view moves along ``M u`` with ``M ~ s R(psi)``: rotated
by the path's roll. With the paper's correction the command is ``J^+ R(theta_hat) u``
and, once ``theta_hat = -psi``, the view moves where the operator pushes.

The push reuses the visual servo unchanged (the project's one loop,
:class:`~continuum_servo.loop.ServoLoop`, with :class:`OperatorTarget` as its target): a
push ``u`` (px/frame) becomes a *virtual target* at

.. math:: t = c - u / K_p

so that the controller's proportional step ``K_p (c - t)`` is exactly ``u`` (saturated
at ``max_step_px`` like any command); the estimator, the Jacobian (linearized at the
image centre), the limits and every hold are the servo's. A push moves the image
*content* (drag semantics: "right" slides the picture right); with ``look=True`` it
turns the view instead (the content moves the other way).

:func:`measure_teleop` measures, in simulation, the angle between the pushed direction
and the seen motion of the view (ground truth from the simulator), with and without
correction (docs/hardware.md reports the numbers).
"""

from __future__ import annotations

import math
import os
import select
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.adaptation import DEFAULT_ALPHA, OrientationEstimator, make_estimator
from continuum_servo.camera import PinholeCamera
from continuum_servo.control import ControllerConfig, ServoController
from continuum_servo.errors import InputError
from continuum_servo.geometry import signed_angle
from continuum_servo.jacobians import ModelJacobian
from continuum_servo.loop import LoopConfig, ServoLoop, TargetFix, TargetProvider
from continuum_servo.sim import SimulatedCatheter, load_environment
from continuum_servo.vision import TrackerConfig
from continuum_servo.vision.patch import PatchTracker, TargetSpec

# The measurement's loop: the tracker's own defaults, as the rig (RIG_LOOP_CONFIG).
_MEASURE_LOOP = LoopConfig(tracker=TrackerConfig())

__all__ = [
    "KEY_DIRECTIONS",
    "KeyboardOperator",
    "OperatorTarget",
    "ScriptedOperator",
    "TeleopMeasurement",
    "measure_teleop",
    "measure_teleop_table",
    "parse_keys",
    "view_motion_px",
    "virtual_target",
]

# Image directions (x right, y down) of the arrow keys.
KEY_DIRECTIONS: dict[str, tuple[float, float]] = {
    "up": (0.0, -1.0),
    "down": (0.0, 1.0),
    "right": (1.0, 0.0),
    "left": (-1.0, 0.0),
}
_ESCAPES = {b"\x1b[A": "up", b"\x1b[B": "down", b"\x1b[C": "right", b"\x1b[D": "left"}


def virtual_target(
    push_px: ArrayLike, centre_px: ArrayLike, gain_per_frame: float
) -> NDArray[np.float64]:
    r"""The target whose proportional step is the push: :math:`t = c - u / K_p`.

    Parameters
    ----------
    push_px : array_like, shape (2,)
        Wanted image motion ``u`` per frame, px (x right, y down).
    centre_px : array_like, shape (2,)
        Image centre ``c`` (the controller's set-point).
    gain_per_frame : float
        The controller's ``K_p``.

    Returns
    -------
    ndarray, shape (2,)
    """
    return np.asarray(centre_px, dtype=np.float64) - np.asarray(push_px, dtype=np.float64) / (
        gain_per_frame
    )


def parse_keys(data: bytes) -> list[str]:
    """Key names in terminal input: ``up``/``down``/``left``/``right`` (ANSI escapes),
    ``stop`` (space), ``centre`` (``c``: hold the feature at the image centre), ``quit``
    (``q`` or Ctrl-C); other bytes are ignored."""
    keys = []
    i = 0
    while i < len(data):
        seq = data[i : i + 3]
        if seq in _ESCAPES:
            keys.append(_ESCAPES[seq])
            i += 3
            continue
        byte = data[i : i + 1]
        if byte == b" ":
            keys.append("stop")
        elif byte in (b"c", b"C"):
            keys.append("centre")
        elif byte in (b"q", b"Q", b"\x03"):
            keys.append("quit")
        i += 1
    return keys


class KeyboardOperator:
    """Arrow keys in a terminal: the last arrow is held until space (stop) or ``q`` (quit).

    ``c`` stops pushing and asks for the patch at the image centre to be held there
    (:meth:`take_centre`, read by :class:`OperatorTarget`).

    Keys latch because a terminal sends key repeats only after a delay, which would
    stutter a held key. Use as a context manager: it puts the terminal in cbreak mode
    and restores it.

    Parameters
    ----------
    speed_px : float
        Push length per frame, px.
    look : bool
        Turn the view toward the arrow (the content moves the other way).
    """

    def __init__(self, speed_px: float = 3.0, *, look: bool = False) -> None:
        self.speed_px = speed_px
        self.sign = -1.0 if look else 1.0
        self.direction: NDArray[np.float64] | None = None
        self.quit = False
        self.centre_requested = False

    @contextmanager
    def terminal(self) -> Iterator[KeyboardOperator]:
        """cbreak mode on stdin for the duration (restored on exit)."""
        import termios
        import tty

        fd = sys.stdin.fileno()
        saved = termios.tcgetattr(fd)
        try:
            tty.setcbreak(fd)
            yield self
        finally:
            termios.tcsetattr(fd, termios.TCSADRAIN, saved)

    def poll(self) -> NDArray[np.float64] | None:
        """Read pending keys (non-blocking); return the push ``u`` (px) or None."""
        fd = sys.stdin.fileno()
        while select.select([fd], [], [], 0.0)[0]:
            data = os.read(fd, 64)
            if not data:
                break
            for key in parse_keys(data):
                if key == "quit":
                    self.quit = True
                elif key == "stop":
                    self.direction = None
                elif key == "centre":
                    self.direction = None
                    self.centre_requested = True
                else:
                    self.direction = self.sign * np.array(KEY_DIRECTIONS[key])
        return None if self.direction is None else self.speed_px * self.direction

    def take_centre(self) -> bool:
        """Whether ``c`` was pressed since the last call (the request is consumed)."""
        requested, self.centre_requested = self.centre_requested, False
        return requested


class OperatorTarget:
    """An operator's push as the loop's :class:`~continuum_servo.loop.TargetProvider`.

    Each frame asks ``push()`` for the wanted image motion ``u`` (px/frame) and returns
    the virtual target :func:`virtual_target` ``c - u / K_p`` around the frame's centre
    ``c``. Without a push the held target, if any, is servoed (a patch or the marker: the
    servo keeps it where the controller drives it, the image centre); with neither, a
    lost target, so the controller holds. ``centre()`` returning True takes the patch at
    the frame's centre as the held target (the operator steered a feature into view);
    a push releases the held target.

    Parameters
    ----------
    push : callable
        ``push() -> (2,) px or None``, e.g. :meth:`KeyboardOperator.poll`.
    gain_per_frame : float
        The controller's ``K_p``.
    centre : callable, optional
        ``centre() -> bool``, e.g. :meth:`KeyboardOperator.take_centre`.
    hold : TargetProvider, optional
        Held from the start (``teleop --target``).
    size_px : int
        Side of the patch the centre key takes.
    on_error : callable, optional
        Receives the one-line reason when the centre patch cannot be tracked
        (featureless): the request is dropped and the operator keeps control.
    """

    def __init__(
        self,
        push: Callable[[], NDArray[np.float64] | None],
        gain_per_frame: float,
        *,
        centre: Callable[[], bool] | None = None,
        hold: TargetProvider | None = None,
        size_px: int = 48,
        on_error: Callable[[str], None] | None = None,
    ):
        self.push = push
        self.gain_per_frame = gain_per_frame
        self.centre = centre
        self.hold = hold
        self.size_px = size_px
        self.on_error = on_error
        self._keyed = False  # the held target came from the centre key (not the CLI)

    def locate(self, frame: NDArray[np.uint8], t_s: float) -> TargetFix:
        """The virtual target for this frame's push, else the held target's fix."""
        u = self.push()
        h, w = frame.shape[:2]
        centre_px = PinholeCamera(w, h).centre_px
        if u is not None:
            self.hold, self._keyed = None, False
            return TargetFix(virtual_target(u, centre_px, self.gain_per_frame))
        if self.centre is not None and self.centre():
            spec = TargetSpec("patch", (float(centre_px[0]), float(centre_px[1])), self.size_px)
            self.hold, self._keyed = PatchTracker(spec), True
        if self.hold is None:
            return TargetFix.lost()
        try:
            return self.hold.locate(frame, t_s)
        except InputError as exc:
            if not self._keyed:
                raise  # the command line's --target: the user's input, exit 2
            # A featureless centre: drop the request, the operator keeps control.
            self.hold = None
            if self.on_error is not None:
                self.on_error(str(exc))
            return TargetFix.lost()

    def reset(self) -> None:
        """Restart the held target's tracking (the operator's keys latch by themselves)."""
        if self.hold is not None:
            self.hold.reset()


@dataclass(frozen=True)
class ScriptedOperator:
    """An operator in simulation: pushes ``speed_px`` per frame along a fixed tour.

    The tour visits the directions in ``directions_deg`` (image angles, 0 = +x right,
    90 = +y down), ``frames_per_leg`` frames each, and repeats; the default tour's legs
    cancel, so the view comes back instead of running into the tendon limits.
    """

    speed_px: float = 3.0
    frames_per_leg: int = 20
    directions_deg: tuple[float, ...] = (0.0, 90.0, 180.0, 270.0, 45.0, 135.0, 225.0, 315.0)

    def push(self, k: int) -> NDArray[np.float64]:
        """Push ``u`` (px/frame), shape (2,), on frame ``k``."""
        leg = (k // self.frames_per_leg) % len(self.directions_deg)
        a = math.radians(self.directions_deg[leg])
        return self.speed_px * np.array([math.cos(a), math.sin(a)])


def view_motion_px(sim: SimulatedCatheter, centre_point_base_mm: ArrayLike) -> NDArray[np.float64]:
    """Ground-truth image motion at the centre: where the scene point that was on the
    optical axis is now, minus the centre, px (shape (2,))."""
    return sim.project_px(centre_point_base_mm) - sim.camera.centre_px


def _axis_point_base_mm(sim: SimulatedCatheter) -> NDArray[np.float64]:
    """The fixture point on the optical axis: the tip ray ``o + s z`` meets ``z = plane``."""
    pose = sim.tip2base
    origin, axis = pose[:3, 3], pose[:3, 2]
    s = (sim.plane_z_mm - origin[2]) / axis[2]
    return origin + s * axis


@dataclass(frozen=True)
class TeleopMeasurement:
    """Angles between pushed and seen motion over one scripted session.

    Attributes
    ----------
    env_name, estimator : str
    angle_rad : ndarray, shape (M,)
        Signed angle from the push ``u_k`` to the seen motion over the next frame, for
        the frames after the warm-up where the view moved more than ``min_motion_px``.
    theta_hat_rad, true_roll_rad : float
        Final estimate and the simulator's roll (the correction should reach ``-psi``).
    frames : int
        Frames run.
    """

    env_name: str
    estimator: str
    angle_rad: NDArray[np.float64]
    theta_hat_rad: float
    true_roll_rad: float
    frames: int

    def row(self) -> dict[str, Any]:
        """Summary in degrees, for a table."""
        a = np.degrees(np.abs(self.angle_rad))
        return {
            "env": self.env_name,
            "estimator": self.estimator,
            "median_abs_deg": float(np.median(a)) if a.size else None,
            "p90_abs_deg": float(np.percentile(a, 90)) if a.size else None,
            "mean_signed_deg": float(np.degrees(np.mean(self.angle_rad))) if a.size else None,
            "frames_used": int(a.size),
            "theta_hat_deg": math.degrees(self.theta_hat_rad),
            "true_roll_deg": math.degrees(self.true_roll_rad),
        }


def measure_teleop(
    env: str,
    estimator: OrientationEstimator,
    *,
    label: str,
    seconds: float = 12.0,
    warmup_s: float = 3.0,
    seed: int = 0,
    operator: ScriptedOperator | None = None,
    min_motion_px: float = 0.5,
) -> TeleopMeasurement:
    """Teleoperate the simulated catheter with a scripted operator; measure the angles.

    Per frame ``k``: the tracker measures the flow on the rendered frame (the estimator
    learns from it exactly as online), the controller turns the push ``u_k`` into
    set-points, the simulator steps, and the seen motion ``v_k`` of the view over that
    frame is taken from the simulator's ground truth (the scene point on the optical
    axis, reprojected). The error is ``signed_angle(u_k, v_k)``.

    Parameters
    ----------
    env : str
        Preset name or environment TOML file.
    estimator : OrientationEstimator
        Fresh estimator (``make_estimator("none")`` for no correction).
    label : str
        Name of the estimator in the result.
    seconds, warmup_s : float
        Session length and the initial part left out of the statistics.
    seed : int
        Simulator seed.
    operator : ScriptedOperator, optional
    min_motion_px : float
        Frames where the view moved less (reversals through the tendon deadband) carry no
        direction and are left out.

    Returns
    -------
    TeleopMeasurement
    """
    environment = load_environment(env)
    sim = SimulatedCatheter(environment, seed=seed)
    operator = operator or ScriptedOperator()
    camera = environment.pinhole_camera
    config = ControllerConfig(
        q_limit_mm=environment.robot.q_limit_mm,
        rate_limit_mm_s=environment.robot.rate_limit_mm_s,
        dt_s=1.0 / environment.camera.fps,
    )
    jac = ModelJacobian(
        environment.section, camera, environment.fixture_distance_mm, at_target=False
    )
    frame_index = [0]
    target = OperatorTarget(lambda: operator.push(frame_index[0]), config.gain_per_frame)
    loop = ServoLoop(ServoController(config, jac, estimator, camera=camera), target, _MEASURE_LOOP)
    n_frames = max(1, round(seconds * environment.camera.fps))
    n_warmup = round(warmup_s * environment.camera.fps)
    q = np.zeros(environment.section.n_tendons)
    angles = []
    frame = sim.reset(seed=seed)
    for k in range(n_frames):
        frame_index[0] = k
        step = loop.step(sim.t_s, (sim.t_s, frame), q)
        q = step.q_setpoint_mm
        point = _axis_point_base_mm(sim)
        frame = sim.step(q)
        seen = view_motion_px(sim, point)
        if k >= n_warmup and not step.held and float(np.hypot(*seen)) > min_motion_px:
            angles.append(float(signed_angle(operator.push(k), seen)))
    return TeleopMeasurement(
        env_name=environment.name,
        estimator=label,
        angle_rad=np.asarray(angles),
        theta_hat_rad=estimator.theta_hat_rad,
        true_roll_rad=sim.true_roll_rad,
        frames=n_frames,
    )


def measure_teleop_table(
    envs: Sequence[str], *, alpha: float = DEFAULT_ALPHA, seconds: float = 12.0, seed: int = 0
) -> list[dict[str, Any]]:
    """:meth:`TeleopMeasurement.row` for each environment, without and with correction."""
    rows = []
    for env in envs:
        for label, est in (
            ("none", make_estimator("none")),
            (f"iir alpha={alpha:g}", make_estimator("iir", alpha=alpha)),
        ):
            rows.append(measure_teleop(env, est, label=label, seconds=seconds, seed=seed).row())
    return rows
