"""The application layer beside the CLI: sessions that open devices from user options.

``servo`` and ``teleop`` need a camera (or the robot's frames), a robot link and a
recorder opened from what the user typed, closed again whatever happens (the link sends
HOLD), and the run stopped cleanly by SIGINT/SIGTERM. That lives here, not in the
library: :func:`~continuum_servo.hardware.servo.run_servo` takes opened objects.
Errors name the CLI options, since this layer is what the options map onto.
"""

from __future__ import annotations

import sys
import time
from collections.abc import Callable
from contextlib import ExitStack
from typing import TYPE_CHECKING, Any

from continuum_servo.adaptation import OrientationEstimator
from continuum_servo.errors import InputError
from continuum_servo.hardware.dynamixel import open_dynamixel_link
from continuum_servo.hardware.frames import FrameGetter, link_frames, source_frames
from continuum_servo.hardware.link import NetworkRobotLink, RobotLink, open_channel
from continuum_servo.hardware.rig import RigConfig
from continuum_servo.hardware.servo import ServoStep, ServoSummary, run_servo, step_event
from continuum_servo.hardware.transport import parse_endpoint
from continuum_servo.loop import TargetProvider, make_target
from continuum_servo.recording import Recorder
from continuum_servo.signals import stop_on_signals
from continuum_servo.teleop import KeyboardOperator, OperatorTarget
from continuum_servo.vision.patch import TargetSpec, parse_target
from continuum_servo.vision.sources import open_source

if TYPE_CHECKING:
    from continuum_servo.export.rerun_view import RerunOptions, RerunView

__all__ = ["servo_session", "teleop_session"]

Emit = Callable[[dict[str, Any]], None]


def _check_servo_options(
    camera: str, robot: str | None, dry_run: bool, seconds: float | None
) -> None:
    if seconds is not None and not seconds > 0:
        raise InputError(f"--seconds: must be > 0, got {seconds}")
    if robot is None and not dry_run:
        raise InputError("--robot: required unless --dry-run")
    if camera == "robot" and robot is None:
        raise InputError("--camera: 'robot' needs --robot (the frames come over the link)")
    if camera == "robot" and _is_dynamixel(robot):
        raise InputError("--camera: 'robot' needs a link with frames; a Dynamixel bus has none")


def _is_dynamixel(robot: str | None) -> bool:
    return robot is not None and robot.strip().startswith("dynamixel://")


def _open_link(
    stack: ExitStack,
    robot: str | None,
    rig: RigConfig,
    *,
    allow_remote: bool,
    key_file: str | None,
    max_age_s: float | None,
    state_timeout_s: float,
) -> RobotLink | None:
    """The link of ``--robot``, closed (the robot holding) when ``stack`` closes.

    ``dynamixel://`` is a Dynamixel bus (:mod:`continuum_servo.hardware.dynamixel`, the
    rig's ``[dynamixel]`` table and limits); anything else is the package's protocol
    over UDP or serial.
    """
    if robot is None:
        return None
    link: RobotLink
    if _is_dynamixel(robot):
        link = open_dynamixel_link(
            robot,
            rig.dynamixel,
            n_tendons=rig.n_tendons,
            q_limit_mm=rig.controller.q_limit_mm,
            rate_limit_mm_s=rig.controller.rate_limit_mm_s,
            state_timeout_s=state_timeout_s,
        )
    else:
        endpoint = parse_endpoint(robot, field="robot", allow_remote=allow_remote)
        link = NetworkRobotLink(
            open_channel(endpoint, server=False, key_file=key_file, max_age_s=max_age_s),
            state_timeout_s=state_timeout_s,
            name=f"--robot {robot}",
        )
    stack.callback(link.close)  # holds the robot
    return link


def _frames(stack: ExitStack, camera: str, link: RobotLink | None) -> FrameGetter:
    """The frame getter of ``--camera`` (the link's FRAME messages for ``robot``)."""
    if camera == "robot":
        assert link is not None
        return link_frames(link)
    source = stack.enter_context(open_source(camera))
    return source_frames(iter(source), lambda: source.last_frame)


def _step_sink(emit: Emit | None, view: RerunView | None) -> Callable[[ServoStep], None] | None:
    """The per-period callback: a ``step`` event and/or the live view's sample."""
    if emit is None and view is None:
        return None

    def on_step(step: ServoStep) -> None:
        if emit is not None:
            emit(step_event(step))
        if view is not None:
            from continuum_servo.export.rerun_view import sample_from_step

            view.log(sample_from_step(step.step, frame=step.frame, q_motor_mm=step.q_motor_mm))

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
    max_age_s: float | None = 0.5,
    key_file: str | None = None,
    verbose: bool = False,
    target: TargetProvider | None = None,
    jacobian_at_target: bool = True,
    meta: dict[str, Any] | None = None,
    stop: Callable[[], bool] | None = None,
    rerun: RerunOptions | None = None,
    emit: Emit,
) -> ServoSummary:
    """What ``continuum-servo servo`` does: open the camera, the link and the recorder, run.

    Parameters
    ----------
    camera : str
        Camera index, stream URL, video file, image folder, or ``"robot"`` for the
        frames the robot streams over the link.
    robot : str or None
        Robot URL (``udp://127.0.0.1:9870``, ``serial:///dev/ttyUSB0``,
        ``dynamixel:///dev/ttyUSB0?ids=1,2,3,4&mm_per_rev=31.4``); may be None only with
        ``dry_run``.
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
    target, jacobian_at_target : optional
        As in :func:`~continuum_servo.hardware.servo.run_servo` (teleop passes the
        operator's).
    meta : dict, optional
        Further entries for the recording's ``meta.json``.
    stop : callable, optional
        Checked besides SIGINT/SIGTERM.
    rerun : RerunOptions, optional
        Show every period in Rerun (:mod:`continuum_servo.export.rerun_view`).
    emit : callable
        Receives the events (``hold`` and ``resume`` as they happen, ``step``,
        ``summary``).

    Returns
    -------
    ServoSummary
    """
    _check_servo_options(camera, robot, dry_run, seconds)
    with ExitStack() as stack:
        link = _open_link(
            stack,
            robot,
            rig,
            allow_remote=allow_remote,
            key_file=key_file,
            max_age_s=max_age_s,
            state_timeout_s=state_timeout_s,
        )
        next_frame = _frames(stack, camera, link)
        recorder = None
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
                    **(meta or {}),
                },
            )
            stack.callback(recorder.close)
        view = None
        if rerun is not None:
            view = rerun.open(start_unix_ns=time.time_ns(), name=f"servo {camera}")
            stack.callback(view.close)
        stopped = stack.enter_context(stop_on_signals())
        summary = run_servo(
            rig,
            estimator,
            next_frame,
            link,
            dry_run=dry_run,
            seconds=seconds,
            recorder=recorder,
            on_step=_step_sink(emit if verbose or dry_run else None, view),
            stop=lambda: stopped() or (stop is not None and stop()),
            target=target,
            jacobian_at_target=jacobian_at_target,
            on_event=emit,  # hold / resume as they happen, whatever the verbosity
        )
    emit(summary.as_dict())
    return summary


def teleop_session(
    *,
    camera: str,
    robot: str | None,
    rig: RigConfig,
    estimator: OrientationEstimator,
    estimator_meta: dict[str, Any],
    speed_px: float = 3.0,
    look: bool = False,
    dry_run: bool = False,
    seconds: float | None = None,
    record: str | None = None,
    allow_remote: bool = False,
    rerun: RerunOptions | None = None,
    key_file: str | None = None,
    target: str | None = None,
    emit: Emit,
) -> ServoSummary:
    """What ``continuum-servo teleop`` does live: arrow keys drive the view.

    The servo session (:func:`servo_session`: camera, link, holds, recording) runs with
    the keyboard operator's virtual target (:class:`~continuum_servo.teleop.
    OperatorTarget`, the model Jacobian linearized at the image centre); ``q`` quits,
    space stops pushing (the controller then holds). ``rerun`` (RerunOptions) shows
    every period in Rerun. ``c`` takes the patch at the image centre as the held target:
    with no arrow held the servo keeps that feature at the centre; ``target`` (a
    ``--target``, optional) is held from the start; an arrow releases either (a
    ``target`` event reports a centre patch too featureless to take).
    """
    if not speed_px > 0:
        raise InputError(f"--speed: must be > 0 px/frame, got {speed_px}")
    hold = None if target is None else make_target(target, rig.marker)
    size = parse_target(target).size_px if target is not None else TargetSpec().size_px
    if not sys.stdin.isatty():
        raise InputError("teleop: stdin is not a terminal (arrow keys need one)")
    operator = KeyboardOperator(speed_px, look=look)
    provider = OperatorTarget(
        operator.poll,
        rig.controller.gain_per_frame,
        centre=operator.take_centre,
        hold=hold,
        size_px=size,
        on_error=lambda message: emit({"event": "target", "error": message}),
    )
    with operator.terminal():
        return servo_session(
            camera=camera,
            robot=robot,
            rig=rig,
            estimator=estimator,
            estimator_meta=estimator_meta,
            meta={"teleop": True, "look": look, "target": target},
            dry_run=dry_run,
            seconds=seconds,
            record=record,
            allow_remote=allow_remote,
            key_file=key_file,
            rerun=rerun,
            target=provider,
            jacobian_at_target=False,
            stop=lambda: operator.quit,
            emit=emit,
        )
