"""The visual servo on real frames against a robot link: :func:`run_servo`.

Per frame (from a camera, a video, an image folder, or FRAME messages from the robot)
the rig runs the project's one per-frame pipeline, :class:`~continuum_servo.loop.
ServoLoop` (safety gate, target, tracking, controller), and sends the set-points over
the link. Safety, in order:

- no frame within the watchdog's timeout (``RigConfig.safety.frame_timeout_s``): the
  period holds as ``no_frame``, or ``watchdog`` once the timeout passed, as in a
  simulated trial (nothing is sent but heartbeats);
- a frame the safety gate rejects (frozen, out of order, blank, saturated, malformed;
  :class:`~continuum_servo.safety.SafetyMonitor`): hold, the tracker keeps its last good
  frame, and it restarts after a gap longer than the timeout;
- robot lost (no valid STATE within the link's timeout): hold as ``robot_lost`` and
  forget the last command so that no stale command is paired with the next flow; the
  frame is still tracked;
- the robot reports HOLDING or ESTOP: continue from the positions it holds;
- ``dry_run``: everything is computed, logged and recorded, but no SETPOINT is sent
  (heartbeats still are, so a robot on the link stays alive and holds still).

Every hold is counted by reason in the :class:`ServoSummary`, and each change between
holding and moving is reported as it happens (``on_event``: ``hold`` with its reason,
``resume``; the CLI prints them as JSON lines, as ``fake-robot`` does). With ``lockstep`` (a
simulator behind the link that advances one frame per set-point, ``fake-robot
--lockstep``) the set-points go out on every period, held ones too, and the loop's
clock is the frames' timestamps: the rig path then computes exactly what
:func:`~continuum_servo.experiments.trial.run_trial` computes (tests/test_lockstep.py).
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import NDArray

from continuum_servo.adaptation import OrientationEstimator
from continuum_servo.control import ControlOutput, ServoController
from continuum_servo.hardware.frames import Frame, FrameGetter
from continuum_servo.hardware.link import RobotLink
from continuum_servo.hardware.protocol import StateFlags
from continuum_servo.hardware.rig import RigConfig
from continuum_servo.jacobians import ModelJacobian
from continuum_servo.logs import step_row
from continuum_servo.loop import LoopStep, MarkerTarget, ServoLoop, TargetProvider
from continuum_servo.recording import Recorder
from continuum_servo.vision import ImageMotion

__all__ = ["HoldEvents", "ServoStep", "ServoSummary", "run_servo", "step_event"]


@dataclass(frozen=True)
class ServoStep:
    """One period of the rig's loop: its :class:`~continuum_servo.loop.LoopStep`,
    whether its set-points went out, and the motor positions of the robot's last STATE
    (mm; None without a robot)."""

    step: LoopStep
    sent: bool
    q_motor_mm: NDArray[np.float64] | None = None

    @property
    def frame(self) -> NDArray[np.uint8] | None:
        """The period's frame, None when none (or no image) arrived."""
        frame = self.step.frame
        return frame if isinstance(frame, np.ndarray) and frame.ndim in (2, 3) else None

    @property
    def k(self) -> int:
        """Period index."""
        return self.step.k

    @property
    def t_s(self) -> float:
        """Time of the period, s (the frame's)."""
        return self.step.t_s

    @property
    def target_px(self) -> NDArray[np.float64] | None:
        """The target, (2,) px, or None."""
        return self.step.target_px

    @property
    def motion(self) -> ImageMotion:
        """The tracker's measurement."""
        return self.step.motion

    @property
    def output(self) -> ControlOutput:
        """What the controller decided (a hold when the period held)."""
        return self.step.output

    @property
    def reason(self) -> str:
        """``moving`` or the hold's reason."""
        return self.step.reason


@dataclass
class ServoSummary:
    """Counts of a servo run."""

    frames: int = 0
    setpoints_sent: int = 0
    holds: Counter[str] = field(default_factory=Counter)
    theta_hat_rad: float = 0.0
    max_abs_setpoint_mm: float = 0.0
    first_distance_px: float | None = None
    last_distance_px: float | None = None
    wall_s: float = 0.0
    link: dict[str, Any] = field(default_factory=dict)

    def add(self, step: LoopStep, sent: bool) -> None:
        """Count one period (a period without a frame counts as a hold, not a frame)."""
        self.frames += step.frame is not None
        self.setpoints_sent += sent
        if step.held:
            self.holds[step.reason] += 1
        self.theta_hat_rad = step.theta_hat_rad
        q_peak = float(np.max(np.abs(step.q_setpoint_mm)))
        self.max_abs_setpoint_mm = max(self.max_abs_setpoint_mm, q_peak)
        if (dist := step.distance_px) is not None:
            if self.first_distance_px is None:
                self.first_distance_px = dist
            self.last_distance_px = dist

    def as_dict(self) -> dict[str, Any]:
        """JSON-friendly form, angles in degrees."""
        return {
            "event": "summary",
            "frames": self.frames,
            "setpoints_sent": self.setpoints_sent,
            "holds": dict(self.holds),
            "theta_hat_deg": float(np.degrees(self.theta_hat_rad)),
            "max_abs_setpoint_mm": self.max_abs_setpoint_mm,
            "first_distance_px": self.first_distance_px,
            "last_distance_px": self.last_distance_px,
            "wall_s": self.wall_s,
            "link": self.link,
        }


def step_event(servo_step: ServoStep) -> dict[str, Any]:
    """The ``step`` event of ``servo --verbose`` (and every dry run), from the log row."""
    step = servo_step.step
    row = step_row(step)
    target = None if row["target_x_px"] is None else [row["target_x_px"], row["target_y_px"]]
    return {
        "event": "step",
        "k": step.k,
        "t_s": round(row["t_s"], 6),
        "target_px": target,
        "sent": servo_step.sent,
        "reason": row["reason"],
        "command_px": [row["cmd_x_px"], row["cmd_y_px"]],
        "q_setpoint_mm": [row[f"q{i}_mm"] for i in range(step.q_setpoint_mm.size)],
        "theta_hat_deg": row["theta_hat_deg"],
    }


class HoldEvents:
    """Turn the periods' hold status into ``hold`` / ``resume`` events on transitions.

    Parameters
    ----------
    sink : callable
        Receives ``{"event": "hold", "reason": ..., "t_s": ...}`` when a hold begins,
        ``{"event": "resume", "t_s": ...}`` when the loop moves again.
    """

    def __init__(self, sink: Callable[[dict[str, Any]], None]) -> None:
        self.sink = sink
        self.holding = False

    def period(self, t_s: float, held: bool, reason: str) -> None:
        """Report the period at ``t_s`` (s): held or moving, and why."""
        if held and not self.holding:
            self.sink({"event": "hold", "reason": reason, "t_s": round(t_s, 6)})
        elif self.holding and not held:
            self.sink({"event": "resume", "t_s": round(t_s, 6)})
        self.holding = held


class _RigClock:
    """The rig loop's two times per period: the log's ``t_s`` and the watchdog's.

    ``t_s`` is the frame's timestamp; a period without a readable one takes the last
    timestamp plus the monotonic time since it arrived. The watchdog runs on the
    monotonic clock, or on the frame times in lockstep (where wall time means nothing).
    """

    def __init__(self, lockstep: bool) -> None:
        self.lockstep = lockstep
        self._start = time.monotonic()
        self._last: tuple[float, float] | None = None  # (frame time, monotonic at arrival)

    def times(self, got: Frame | None) -> tuple[float, float]:
        mono = time.monotonic() - self._start
        stamp = _stamp(got)
        if stamp is not None:
            self._last = (stamp, mono)
            t_s = stamp
        elif self._last is None:
            t_s = mono
        else:
            t_s = self._last[0] + (0.0 if self.lockstep else mono - self._last[1])
        return t_s, (t_s if self.lockstep else mono)


def _stamp(got: Frame | None) -> float | None:
    if got is None:
        return None
    try:
        stamp = float(got[0])
    except (TypeError, ValueError):
        return None
    return stamp if math.isfinite(stamp) else None


def _rig_loop(
    rig: RigConfig,
    estimator: OrientationEstimator,
    frame: NDArray[np.uint8],
    target: TargetProvider | None,
    at_target: bool,
) -> ServoLoop:
    """The loop for frames of ``frame``'s size (the camera model needs the image size)."""
    h, w = frame.shape[:2]
    camera = rig.camera(w, h)
    jac = ModelJacobian(rig.section, camera, rig.depth_mm, at_target=at_target)
    controller = ServoController(rig.controller, jac, estimator, camera=camera)
    return ServoLoop(controller, MarkerTarget(rig.marker) if target is None else target, rig.loop)


def _robot_q(link: RobotLink | None, q_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """The set-points to continue from: the robot's own while it holds or is stopped."""
    state = None if link is None else link.state
    if state is not None and state.flags & (StateFlags.HOLDING | StateFlags.ESTOP):
        return np.asarray(state.q_applied_mm, dtype=np.float64).copy()
    return q_mm


def run_servo(
    rig: RigConfig,
    estimator: OrientationEstimator,
    next_frame: FrameGetter,
    link: RobotLink | None,
    *,
    dry_run: bool = False,
    seconds: float | None = None,
    recorder: Recorder | None = None,
    on_step: Callable[[ServoStep], None] | None = None,
    stop: Callable[[], bool] | None = None,
    target: TargetProvider | None = None,
    jacobian_at_target: bool = True,
    lockstep: bool = False,
    on_event: Callable[[dict[str, Any]], None] | None = None,
) -> ServoSummary:
    """Run the visual servo until ``seconds``, the end of the frames, or ``stop()``.

    Parameters
    ----------
    rig : RigConfig
        Nominal model, controller gains, tracker and safety (``rig.loop``).
    estimator : OrientationEstimator
    next_frame : callable
        ``next_frame(timeout_s) -> (t_s, frame) or None``
        (:func:`~continuum_servo.hardware.frames.link_frames`, :func:`~continuum_servo.
        hardware.frames.source_frames`); raising StopIteration ends the run. It is
        called with the watchdog's timeout.
    link : RobotLink or None
        None: no robot (``dry_run`` on a camera or a file).
    dry_run : bool
        Compute and log, never send a SETPOINT.
    seconds : float, optional
        Wall-clock duration.
    recorder : Recorder, optional
        Receives every period (:meth:`~continuum_servo.recording.Recorder.write_step`).
    on_step : callable, optional
        Called with a :class:`ServoStep` per period.
    stop : callable, optional
        Checked every period; True ends the run.
    target : TargetProvider, optional
        Where the controller should drive from. Default: the rig's marker
        (:class:`~continuum_servo.loop.MarkerTarget`, the visual servo task). Teleop
        passes an operator's virtual target (:mod:`continuum_servo.teleop`).
    jacobian_at_target : bool
        Linearize the model Jacobian at the target (the servo task) or at the image
        centre (teleop).
    lockstep : bool
        Send the set-points on every period (held ones too) and run the watchdog on the
        frames' timestamps: for a simulator that advances one frame per set-point.
    on_event : callable, optional
        Receives the ``hold`` and ``resume`` events (:class:`HoldEvents`).

    Returns
    -------
    ServoSummary
    """
    if link is None and not dry_run:
        raise ValueError("run_servo needs a robot link unless dry_run")
    summary = ServoSummary()
    loop: ServoLoop | None = None
    q_mm = np.zeros(rig.n_tendons)
    clock = _RigClock(lockstep)
    events = HoldEvents(on_event) if on_event is not None else None
    start = time.monotonic()
    try:
        while seconds is None or time.monotonic() - start < seconds:
            if stop is not None and stop():
                break
            try:
                got = next_frame(rig.safety.frame_timeout_s)
            except StopIteration:
                break
            lost = _service_link(link)
            if loop is None and (got is None or np.ndim(got[1]) < 2):
                reason = "robot_lost" if lost else "no_frame"
                summary.holds[reason] += 1
                if events is not None:
                    events.period(clock.times(got)[0], True, reason)
                continue  # nothing to size the camera model by yet
            if loop is None:
                loop = _rig_loop(rig, estimator, got[1], target, jacobian_at_target)  # type: ignore[index]
            t_s, now_s = clock.times(got)
            q_mm = _robot_q(link, q_mm)
            step = loop.step(t_s, got, q_mm, now_s=now_s, hold="robot_lost" if lost else None)
            sent = _send(link, step, dry_run=dry_run, lockstep=lockstep)
            q_mm = step.q_setpoint_mm
            summary.add(step, sent)
            if events is not None:
                events.period(step.t_s, step.held, step.reason)
            measured = _measured_motors(link)
            if recorder is not None:
                recorder.write_step(step, q_motor_mm=measured)
            if on_step is not None:
                on_step(ServoStep(step, sent, measured))
    finally:
        summary.wall_s = time.monotonic() - start
        if link is not None:
            summary.link = link.counters()
    return summary


def _measured_motors(link: RobotLink | None) -> NDArray[np.float64] | None:
    """The motor positions of the robot's last STATE, mm (None before any)."""
    state = None if link is None else link.state
    return None if state is None else np.asarray(state.q_motor_mm, dtype=np.float64)


def _service_link(link: RobotLink | None) -> bool:
    """Take in what the robot sent, keep it alive; whether the robot is lost."""
    if link is None:
        return False
    link.poll(0.0)
    link.keepalive()
    return not link.robot_alive()


def _send(link: RobotLink | None, step: LoopStep, *, dry_run: bool, lockstep: bool) -> bool:
    """Send the step's set-points unless held (lockstep: always), dry, or the robot lost."""
    if link is None or dry_run or step.reason == "robot_lost" or (step.held and not lockstep):
        return False
    link.send_setpoints(step.q_setpoint_mm)
    return True
