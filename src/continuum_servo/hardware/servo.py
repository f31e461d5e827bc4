"""The controller on real frames against a robot link: ``continuum-servo servo``.

Per frame (from a camera, a video, an image folder, or FRAME messages from the robot):
detect the marker, track features, let :class:`~continuum_servo.control.ServoController`
step, and send the set-points over the link. Safety, in order:

- no frame within ``frame_timeout_s``: hold (nothing is sent but heartbeats);
- a frame the safety gate rejects (frozen, out of order, blank, saturated, malformed;
  :class:`~continuum_servo.safety.SafetyMonitor`): hold, the tracker keeps its last good
  frame, and it restarts after a gap longer than ``frame_timeout_s``;
- robot lost (no valid STATE within the link's timeout): hold, and forget the last
  command so that no stale command is paired with the next flow;
- the robot reports HOLDING or ESTOP: continue from the positions it holds;
- ``dry_run``: everything is computed, logged and recorded, but no SETPOINT is sent
  (heartbeats still are, so a robot on the link stays alive and holds still).

Every hold is counted by reason in the :class:`ServoSummary`.
"""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field

from continuum_servo.adaptation import OrientationEstimator
from continuum_servo.camera import PinholeCamera
from continuum_servo.config import FrozenModel, load_toml, model_from_mapping
from continuum_servo.control import ControllerConfig, ControlOutput, ServoController
from continuum_servo.errors import InputError
from continuum_servo.hardware.dynamixel import DynamixelRig
from continuum_servo.hardware.link import NetworkRobotLink, RobotLink, open_channel
from continuum_servo.hardware.protocol import StateFlags
from continuum_servo.hardware.signals import stop_on_signals
from continuum_servo.hardware.transport import parse_endpoint
from continuum_servo.jacobians import ModelJacobian
from continuum_servo.kinematics import TendonSection
from continuum_servo.recording import Recorder
from continuum_servo.safety import SafetyConfig, SafetyMonitor
from continuum_servo.vision import FeatureTracker, ImageMotion, TrackerConfig
from continuum_servo.vision.markers import make_marker_detector
from continuum_servo.vision.sources import FrameSource, open_source

if TYPE_CHECKING:
    from continuum_servo.export.rerun_view import RerunOptions, RerunView

__all__ = [
    "Aim",
    "RigConfig",
    "ServoStep",
    "ServoSummary",
    "link_frames",
    "load_rig",
    "marker_aim",
    "run_servo",
    "servo_session",
    "source_frames",
]

Frame = tuple[float, NDArray[np.uint8]]


class RigConfig(FrozenModel):
    """The nominal model of a rig: what the controller assumes (loadable from TOML).

    The defaults are the simulator's default robot and camera, so ``servo`` against
    ``fake-robot`` needs no file.

    Parameters
    ----------
    length_mm, tendon_radius_mm, n_tendons : float, float, int
        Bending section (constant-curvature model).
    hfov_deg : float
        Endoscope horizontal field of view; the image size comes from the frames.
    depth_mm : float
        Nominal distance of the scene along the optical axis, mm.
    marker : {"aruco", "dot"}
        Target marker detector.
    controller : ControllerConfig
        Gains and tendon limits (mm, mm/s) of the controller; ``dt_s`` is the frame period.
    tracker : TrackerConfig
    dynamixel : DynamixelRig or None
        Which Dynamixel motor drives which tendon (``--robot dynamixel://...``);
        None: tendon ``i`` on the URL's ``ids[i]``.
    """

    length_mm: float = Field(20.0, gt=0.0, allow_inf_nan=False)
    tendon_radius_mm: float = Field(0.8, gt=0.0, allow_inf_nan=False)
    n_tendons: int = Field(4, ge=3, le=16)
    hfov_deg: float = Field(100.0, gt=1.0, lt=170.0)
    depth_mm: float = Field(15.0, gt=0.0, allow_inf_nan=False)
    marker: Literal["aruco", "dot"] = "aruco"
    controller: ControllerConfig = ControllerConfig(q_limit_mm=1.0, rate_limit_mm_s=4.0)
    tracker: TrackerConfig = TrackerConfig()
    dynamixel: DynamixelRig | None = None

    @property
    def section(self) -> TendonSection:
        """The nominal :class:`TendonSection`."""
        return TendonSection(self.length_mm, self.tendon_radius_mm, self.n_tendons)


def load_rig(path: str | None) -> RigConfig:
    """The rig file's :class:`RigConfig`, or the defaults for ``None``; errors name the file."""
    if path is None:
        return RigConfig()
    return model_from_mapping(RigConfig, load_toml(path), str(path))


@dataclass(frozen=True)
class ServoStep:
    """What one frame did, for logs (and the dry-run printout).

    ``output`` is None when the step was skipped (robot lost); ``reason`` then says why.
    ``frame`` is the controlled frame and ``q_motor_mm`` the motor positions of the
    robot's last STATE (mm), for a live view; None on skipped steps.
    """

    k: int
    t_s: float
    target_px: NDArray[np.float64] | None
    motion: ImageMotion | None
    output: ControlOutput | None
    sent: bool
    reason: str
    frame: NDArray[np.uint8] | None = None
    q_motor_mm: NDArray[np.float64] | None = None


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


def link_frames(link: RobotLink) -> Callable[[float], Frame | None]:
    """A frame getter reading FRAME messages from ``link`` (the ``--camera robot`` case).

    The getter waits at most ``timeout_s`` for the next complete frame; frames that
    arrived together are served in order, the time is the robot's capture time.
    """
    queue: list[tuple[NDArray[np.uint8], float]] = []
    t0: list[float] = []

    def get(timeout_s: float) -> Frame | None:
        deadline = time.monotonic() + timeout_s
        while not queue:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            queue.extend(link.poll(min(left, 0.01)))
            link.keepalive()
        image, capture_t_s = queue.pop(0)
        if not t0:
            t0.append(capture_t_s)
        return capture_t_s - t0[0], image

    return get


def source_frames(
    frames: Iterator[Frame], raw: Callable[[], NDArray[np.uint8] | None]
) -> Callable[[float], Frame | None]:
    """A frame getter over a :class:`~continuum_servo.vision.sources.FrameSource` iterator.

    ``raw()`` returns the source's raw (BGR or gray) last frame, which the marker
    detector needs for a coloured dot. The end of a file source ends the run.
    """

    def get(timeout_s: float) -> Frame | None:
        t_s, gray = next(frames)
        image = raw()
        return t_s, gray if image is None else image

    return get


Aim = Callable[[NDArray[np.uint8], NDArray[np.float64]], NDArray[np.float64] | None]
"""``aim(frame, centre_px) -> target_px`` (2,) or None: the pixel driven to the centre."""


def marker_aim(kind: str) -> Aim:
    """Aim at the detected marker, searching around the last detection first."""
    detector = make_marker_detector(kind)
    last_seen: list[NDArray[np.float64]] = []

    def aim(frame: NDArray[np.uint8], centre_px: NDArray[np.float64]) -> NDArray[np.float64] | None:
        found = detector.detect(frame, roi_hint=last_seen[-1] if last_seen else None)
        if found is not None:
            last_seen[:] = [found]
        return found

    return aim


def run_servo(
    rig: RigConfig,
    estimator: OrientationEstimator,
    next_frame: Callable[[float], Frame | None],
    link: RobotLink | None,
    *,
    dry_run: bool = False,
    seconds: float | None = None,
    frame_timeout_s: float = 0.5,
    recorder: Recorder | None = None,
    on_step: Callable[[ServoStep], None] | None = None,
    stop: Callable[[], bool] | None = None,
    aim: Aim | None = None,
) -> ServoSummary:
    """Run the visual servo until ``seconds``, the end of the frames, or ``stop()``.

    Parameters
    ----------
    rig : RigConfig
    estimator : OrientationEstimator
    next_frame : callable
        ``next_frame(timeout_s) -> (t_s, frame) or None`` (:func:`link_frames`,
        :func:`source_frames`); raising StopIteration ends the run.
    link : RobotLink or None
        None: no robot (``dry_run`` on a camera or a file).
    dry_run : bool
        Compute and log, never send a SETPOINT.
    seconds : float, optional
        Wall-clock duration.
    frame_timeout_s : float
        Hold when no frame arrived for this long.
    recorder : Recorder, optional
        Receives every controlled frame.
    on_step : callable, optional
        Called with a :class:`ServoStep` per frame.
    stop : callable, optional
        Checked every frame; True ends the run.
    aim : callable, optional
        ``aim(frame, centre_px) -> target_px or None``: where the controller should
        drive from. Default: the rig's marker detector (the visual servo task). Teleop
        passes a virtual target instead (:mod:`continuum_servo.teleop`), and the model
        Jacobian is then linearized at the image centre.

    Returns
    -------
    ServoSummary
    """
    if link is None and not dry_run:
        raise ValueError("run_servo needs a robot link unless dry_run")
    summary = ServoSummary()
    tracker = FeatureTracker(rig.tracker)
    aim_is_marker = aim is None
    if aim is None:
        aim = marker_aim(rig.marker)
    controller: ServoController | None = None
    monitor = SafetyMonitor(SafetyConfig(frame_timeout_s=frame_timeout_s))
    q_mm = np.zeros(rig.n_tendons)
    start = time.monotonic()
    k = 0
    try:
        while seconds is None or time.monotonic() - start < seconds:
            if stop is not None and stop():
                break
            try:
                got = next_frame(frame_timeout_s)
            except StopIteration:
                break
            if link is not None:
                link.poll(0.0)
                link.keepalive()
            lost = link is not None and not link.robot_alive()
            if got is None or lost:
                # No frame, or robot lost (no valid STATE in time): hold, and forget the
                # last command so that no later flow is paired with it.
                summary.holds["robot_lost" if lost else "no_frame"] += 1
                if controller is not None:
                    controller.reset()
                if got is not None:
                    tracker.update(got[1])  # keep tracking, so the next flow is fresh
                    summary.frames += 1
                    if on_step is not None:
                        on_step(ServoStep(k, got[0], None, None, None, False, "robot_lost"))
                    k += 1
                continue
            t_s, frame = got
            verdict = monitor.admit(time.monotonic(), got)
            if not verdict.accepted:
                summary.holds[verdict.reason] += 1
                summary.frames += 1
                if controller is not None:
                    controller.reset()
                if on_step is not None:
                    on_step(ServoStep(k, t_s, None, None, None, False, verdict.reason))
                k += 1
                continue
            if verdict.resumed:
                tracker.reset()  # the last accepted frame is too old to track from
            if controller is None:
                h, w = frame.shape[:2]
                camera = PinholeCamera(w, h, rig.hfov_deg)
                jac = ModelJacobian(rig.section, camera, rig.depth_mm, at_target=aim_is_marker)
                controller = ServoController(rig.controller, jac, estimator, camera.centre_px)
            target = aim(frame, controller.centre_px)
            motion = tracker.update(frame)
            if target is not None:
                dist = float(np.linalg.norm(target - controller.centre_px))
                if summary.first_distance_px is None:
                    summary.first_distance_px = dist
                summary.last_distance_px = dist
            summary.frames += 1
            state = link.state if link is not None else None
            if state is not None and state.flags & (StateFlags.HOLDING | StateFlags.ESTOP):
                # The robot holds where its motors are: continue from there.
                q_mm = np.asarray(state.q_applied_mm, dtype=np.float64).copy()
            out = controller.step(target, motion, q_mm)
            sent = False
            if out.held:
                summary.holds[out.reason] += 1
            elif link is not None and not dry_run:
                link.send_setpoints(out.q_setpoint_mm)
                summary.setpoints_sent += 1
                sent = True
            q_mm = out.q_setpoint_mm
            summary.max_abs_setpoint_mm = max(
                summary.max_abs_setpoint_mm, float(np.max(np.abs(q_mm)))
            )
            summary.theta_hat_rad = out.theta_hat_rad
            measured = None if state is None else state.q_motor_mm  # the robot's STATE
            if recorder is not None:
                recorder.write_step(t_s, frame, out, motion, target, q_motor_mm=measured)
            if on_step is not None:
                on_step(ServoStep(k, t_s, target, motion, out, sent, out.reason, frame, measured))
            k += 1
    finally:
        summary.wall_s = time.monotonic() - start
        if link is not None:
            summary.link = link.counters()
    return summary


def _step_event(step: ServoStep) -> dict[str, Any]:
    out = step.output
    event: dict[str, Any] = {
        "event": "step",
        "k": step.k,
        "t_s": round(step.t_s, 6),
        "target_px": None if step.target_px is None else [float(v) for v in step.target_px],
        "sent": step.sent,
        "reason": step.reason,
    }
    if out is not None:
        event["command_px"] = [float(v) for v in out.command_px]
        event["q_setpoint_mm"] = [float(v) for v in out.q_setpoint_mm]
        event["theta_hat_deg"] = float(np.degrees(out.theta_hat_rad))
    return event


def _step_sink(
    emit: Callable[[dict[str, Any]], None] | None, view: RerunView | None
) -> Callable[[ServoStep], None] | None:
    """The per-step callback: a ``step`` event and/or the live view's frame."""
    if emit is None and view is None:
        return None
    from continuum_servo.export.rerun_view import sample_from_step

    def on_step(step: ServoStep) -> None:
        if emit is not None:
            emit(_step_event(step))
        if view is not None and step.output is not None:
            view.log(sample_from_step(step))

    return on_step


def servo_session(
    *,
    camera: str,
    robot: str | None,
    rig: RigConfig,
    estimator: OrientationEstimator,
    estimator_meta: dict[str, Any],
    dry_run: bool = False,
    seconds: float | None = None,
    record: str | None = None,
    allow_remote: bool = False,
    state_timeout_s: float = 0.5,
    frame_timeout_s: float = 0.5,
    max_age_s: float | None = 0.5,
    key_file: str | None = None,
    verbose: bool = False,
    aim: Aim | None = None,
    stop: Callable[[], bool] | None = None,
    rerun: RerunOptions | None = None,
    emit: Callable[[dict[str, Any]], None],
) -> ServoSummary:
    """What ``continuum-servo servo`` does: open the camera, the link and the recorder, run.

    Parameters
    ----------
    camera : str
        Camera index, stream URL, video file, image folder, or ``"robot"`` for the
        frames the robot streams over the link.
    robot : str or None
        Robot URL (``udp://127.0.0.1:9870``, ``serial:///dev/ttyUSB0``); may be None
        only with ``dry_run``.
    estimator_meta : dict
        Name and parameters of the estimator, for the recording's ``meta.json``.
    max_age_s : float or None
        Reject robot packets older than this (clocks must agree); None: no clock
        check, for a motor controller without a synchronized clock.
    key_file : str, optional
        Pre-shared key file (authenticated link); required for a link that leaves the
        machine.
    verbose : bool
        Emit a ``step`` event per frame (always on with ``dry_run``: the log is the
        point of a dry run).
    aim, stop : callable, optional
        As in :func:`run_servo` (teleop passes the operator's); ``stop`` is checked
        besides SIGINT/SIGTERM.
    rerun : RerunOptions, optional
        Show every controlled frame in Rerun (:mod:`continuum_servo.export.rerun_view`).
    emit : callable
        Receives the events (``step``, ``summary``).

    Returns
    -------
    ServoSummary
    """
    if seconds is not None and not seconds > 0:
        raise InputError(f"--seconds: must be > 0, got {seconds}")
    if robot is None and not dry_run:
        raise InputError("--robot: required unless --dry-run")
    if camera == "robot" and robot is None:
        raise InputError("--camera: 'robot' needs --robot (the frames come over the link)")
    endpoint = (
        None
        if robot is None
        else parse_endpoint(robot, option="--robot", allow_remote=allow_remote)
    )
    link: NetworkRobotLink | None = None
    source: FrameSource | None = None
    recorder: Recorder | None = None
    view: RerunView | None = None
    try:
        if endpoint is not None:
            link = NetworkRobotLink(
                open_channel(endpoint, server=False, key_file=key_file, max_age_s=max_age_s),
                state_timeout_s=state_timeout_s,
                name=f"--robot {robot}",
            )
        if camera == "robot":
            assert link is not None
            next_frame = link_frames(link)
        else:
            source = open_source(camera)
            frames = iter(source)
            opened = source
            next_frame = source_frames(frames, lambda: opened.last_frame)
        if record is not None:
            recorder = Recorder(
                record,
                n_tendons=rig.n_tendons,
                meta={
                    "command": "servo",
                    "camera": camera,
                    "robot": robot,
                    "dry_run": dry_run,
                    "rig": rig.model_dump(mode="json"),
                    **estimator_meta,
                },
            )
        log_steps = verbose or dry_run
        if rerun is not None:
            view = rerun.open(start_unix_ns=time.time_ns(), name=f"servo {camera}")
        with stop_on_signals() as stopped:
            summary = run_servo(
                rig,
                estimator,
                next_frame,
                link,
                dry_run=dry_run,
                seconds=seconds,
                frame_timeout_s=frame_timeout_s,
                recorder=recorder,
                on_step=_step_sink(emit if log_steps else None, view),
                stop=lambda: stopped() or (stop is not None and stop()),
                aim=aim,
            )
    finally:
        if link is not None:
            link.close()  # sends HOLD
        if recorder is not None:
            recorder.close()
        if view is not None:
            view.close()
        if source is not None:
            source.close()
    emit(summary.as_dict())
    return summary
