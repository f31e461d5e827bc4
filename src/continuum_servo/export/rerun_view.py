"""The Rerun view of a run: live (``--rerun``, ``--rerun-save``) or from a log (``export``).

One timeline, ``time`` (absolute, UTC), carries every entity (docs/integrations.md)::

    camera/image              the frame (gray, or BGR for a dot marker)
    camera/image/centre       the set-point, static
    camera/image/points       tracked feature points (live only: they are not recorded)
    camera/image/target       the detected marker
    camera/image/flow         arrow from the centre: measured image motion, x ARROW_SCALE
    camera/image/command      arrow from the centre: command c, x ARROW_SCALE
    plots/distance_px         |target - centre|, px
    plots/theta_hat_deg       the estimate used on the frame
    plots/theta_meas_deg      the measurement accepted on the frame
    plots/true_correction_deg -psi, what theta_hat should reach (simulation only)
    tendons/setpoint/q<i>     set-points, mm
    tendons/position/q<i>     measured motor positions, mm

Angles are degrees and lengths mm here: the view is the user boundary.
"""

from __future__ import annotations

import logging
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError, mention
from continuum_servo.export import check_new_output
from continuum_servo.export.source import RigLog, log_of_recording
from continuum_servo.geometry import wrap_angle

if TYPE_CHECKING:
    from continuum_servo.logs import FrameTruth
    from continuum_servo.loop import LoopStep

__all__ = [
    "ARROW_SCALE",
    "TIMELINE",
    "RerunOptions",
    "RerunView",
    "ViewSample",
    "log_to_view",
    "rerun_options",
    "sample_from_step",
    "show_replay",
    "write_rrd",
]

TIMELINE = "time"
VIEWER_PORT = 9876  # Rerun's default viewer port, on loopback
ARROW_SCALE = 10.0  # a 3 px/frame step drawn 30 px long, visible on a 400 px image
APPLICATION_ID = "continuum-servo"
_log = logging.getLogger(__name__)


def _viewer_listening(timeout_s: float = 0.5) -> bool:
    """Whether something accepts TCP connections on 127.0.0.1:VIEWER_PORT."""
    try:
        with socket.create_connection(("127.0.0.1", VIEWER_PORT), timeout=timeout_s):
            return True
    except OSError:
        return False


def _viewer_executable() -> str:
    """The Rerun viewer binary that ships with rerun-sdk (else ``rerun`` on the PATH)."""
    try:
        import rerun_cli

        binary = Path(rerun_cli.__file__).parent / "rerun"
        if binary.is_file():
            return str(binary)
    except ImportError:
        pass
    found = shutil.which("rerun")
    if found is None:
        raise InputError("no Rerun viewer executable (pip install rerun-sdk)", field="rerun")
    return found


def ensure_viewer(timeout_s: float = 10.0) -> None:
    """Start a Rerun viewer on 127.0.0.1:VIEWER_PORT unless one listens there already.

    The viewer is bound to loopback (Rerun's own spawn listens on every interface) and
    detached, so it stays open after the run.

    Raises
    ------
    InputError
        None listens and none could be started (no display, no executable).
    """
    if _viewer_listening():
        return
    no_viewer = InputError(
        f"no Rerun viewer on 127.0.0.1:{VIEWER_PORT} and none could be "
        f"started (no display?); use {mention('rerun_save')} FILE.rrd",
        field="rerun",
    )
    if _no_display():
        raise no_viewer  # the native viewer would listen for a moment, then die
    argv = [_viewer_executable(), "--bind", "127.0.0.1", "--port", str(VIEWER_PORT)]
    dev = subprocess.DEVNULL
    viewer = subprocess.Popen(argv, stdin=dev, stdout=dev, stderr=dev, start_new_session=True)
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline and viewer.poll() is None:
        if _viewer_listening(0.2) and _stays_up(viewer):
            return
        time.sleep(0.1)
    if viewer.poll() is None:
        viewer.kill()  # started but never listened: do not leave it behind
    viewer.wait()
    raise no_viewer


def _no_display() -> bool:
    """Whether a native window cannot open here (Linux without X11 or Wayland)."""
    if not sys.platform.startswith("linux"):
        return False
    return not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


def _stays_up(viewer: subprocess.Popen[bytes], settle_s: float = 1.0) -> bool:
    """Whether a viewer that listens is still running ``settle_s`` later.

    A viewer that cannot open its window starts its server first and exits after; a
    check that returned on the first accepted connection let the run start without one.
    """
    time.sleep(settle_s)
    return viewer.poll() is None and _viewer_listening(0.2)


@dataclass(frozen=True)
class ViewSample:
    """One frame's signals for the view (internal units; None where there is none).

    Attributes
    ----------
    t_s : float
        Frame time from the start, s.
    frame : ndarray of uint8, shape (H, W) or (H, W, 3), optional
    points_px : ndarray, shape (M, 2), optional
        Tracked feature points on the frame.
    target_px, flow_px, command_px : ndarray, shape (2,), optional
        Marker, measured motion (px/frame), command (px/frame).
    distance_px, theta_hat_rad, theta_meas_rad, true_roll_rad : float, optional
    q_setpoint_mm, q_motor_mm : ndarray, shape (n,), optional
    """

    t_s: float
    frame: NDArray[np.uint8] | None = None
    points_px: NDArray[np.float64] | None = None
    target_px: NDArray[np.float64] | None = None
    flow_px: NDArray[np.float64] | None = None
    command_px: NDArray[np.float64] | None = None
    distance_px: float | None = None
    theta_hat_rad: float | None = None
    theta_meas_rad: float | None = None
    true_roll_rad: float | None = None
    q_setpoint_mm: NDArray[np.float64] | None = None
    q_motor_mm: NDArray[np.float64] | None = None


def _finite(value: ArrayLike | None) -> NDArray[np.float64] | None:
    """The value as a float array, or None when absent or not all finite."""
    if value is None:
        return None
    arr = np.asarray(value, dtype=np.float64)
    return arr if arr.size and np.isfinite(arr).all() else None


def _deg(angle_rad: float | None) -> float | None:
    return None if angle_rad is None else math.degrees(angle_rad)


class RerunView:
    """Log frames to a Rerun viewer (spawned, or the one already listening) and/or a file.

    Parameters
    ----------
    live : bool
        Connect to the viewer listening on 127.0.0.1:9876, or spawn one there first.
    save : Path, optional
        Also stream everything to this new ``.rrd`` file.

    Raises
    ------
    InputError
        ``live`` but no viewer listens and none could be started.
    start_unix_ns : int
        Wall clock of ``t_s = 0``, ns since the Unix epoch.
    name : str
        Recording name shown in the viewer.
    """

    def __init__(
        self,
        *,
        live: bool = False,
        save: Path | None = None,
        start_unix_ns: int,
        name: str = APPLICATION_ID,
    ) -> None:
        import rerun as rr

        self._rr = rr
        self.rec = rr.RecordingStream(APPLICATION_ID, recording_id=f"{name}-{start_unix_ns}")
        sinks: list[Any] = []
        if live:
            ensure_viewer()
            sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{VIEWER_PORT}/proxy"))
        if save is not None:
            sinks.append(rr.FileSink(str(save)))
        self.rec.set_sinks(*sinks)
        self.rec.send_recording_name(name)
        self.start_unix_ns = int(start_unix_ns)
        self.rows: Counter[str] = Counter()
        self._centre_logged = False

    def _log(self, entity: str, archetype: Any, *, static: bool = False) -> None:
        self.rec.log(entity, archetype, static=static)
        if not static:
            self.rows[entity] += 1

    def _image(self, frame: NDArray[np.uint8]) -> None:
        rr = self._rr
        colour = frame.ndim == 3
        self._log("camera/image", rr.Image(frame, color_model="BGR" if colour else "L"))
        if not self._centre_logged:
            h, w = frame.shape[:2]
            centre = [[(w - 1) / 2.0, (h - 1) / 2.0]]  # PinholeCamera.centre_px
            self._log("camera/image/centre", rr.Points2D(centre, radii=4.0), static=True)
            self._centre = np.asarray(centre[0])
            self._centre_logged = True

    def _arrow(self, entity: str, vector: NDArray[np.float64] | None) -> None:
        if vector is not None and self._centre_logged:
            self._log(
                entity,
                self._rr.Arrows2D(origins=[self._centre], vectors=[ARROW_SCALE * vector]),
            )

    def _scalar(self, entity: str, value: float | None) -> None:
        if value is not None and math.isfinite(value):
            self._log(entity, self._rr.Scalars(float(value)))

    def _tendons(self, entity: str, q_mm: NDArray[np.float64] | None) -> None:
        if q_mm is not None:
            for i, qi in enumerate(q_mm):
                self._log(f"{entity}/q{i}", self._rr.Scalars(float(qi)))

    def log(self, s: ViewSample) -> None:
        """Log one frame's signals at ``start + t_s`` on the ``time`` timeline."""
        rr = self._rr
        stamp = np.datetime64(self.start_unix_ns + round(s.t_s * 1e9), "ns")
        self.rec.set_time(TIMELINE, timestamp=stamp)
        if s.frame is not None:
            self._image(np.asarray(s.frame))
        if (points := _finite(s.points_px)) is not None:
            self._log("camera/image/points", rr.Points2D(points.reshape(-1, 2), radii=1.5))
        if (target := _finite(s.target_px)) is not None:
            self._log("camera/image/target", rr.Points2D([target], radii=5.0))
        self._arrow("camera/image/flow", _finite(s.flow_px))
        self._arrow("camera/image/command", _finite(s.command_px))
        self._scalar("plots/distance_px", s.distance_px)
        self._scalar("plots/theta_hat_deg", _deg(s.theta_hat_rad))
        self._scalar("plots/theta_meas_deg", _deg(s.theta_meas_rad))
        if s.true_roll_rad is not None and math.isfinite(s.true_roll_rad):
            self._scalar("plots/true_correction_deg", _deg(float(wrap_angle(-s.true_roll_rad))))
        self._tendons("tendons/setpoint", _finite(s.q_setpoint_mm))
        self._tendons("tendons/position", _finite(s.q_motor_mm))

    def scalar(self, t_s: float, entity: str, value: float) -> None:
        """Log one more scalar (e.g. a replayed estimate) at ``start + t_s``."""
        stamp = np.datetime64(self.start_unix_ns + round(t_s * 1e9), "ns")
        self.rec.set_time(TIMELINE, timestamp=stamp)
        self._scalar(entity, value)

    def close(self) -> None:
        """Flush and close the sinks (the file gets its footer); never raises, so that
        a viewer closed mid-run cannot cost the run's own files."""
        try:
            self.rec.flush()
        except RuntimeError as exc:  # the viewer went away: the view is lost, not the run
            _log.warning("--rerun: the view was not delivered: %s", exc)
        self.rec.disconnect()

    def __enter__(self) -> RerunView:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class RerunOptions:
    """What ``--rerun`` and ``--rerun-save FILE.rrd`` ask for (checked when made).

    Parameters
    ----------
    live : bool
        Spawn a viewer or connect to the one listening on 127.0.0.1:9876.
    save : str or Path, optional
        New ``.rrd`` file; one that exists is refused (nothing is overwritten).
    """

    live: bool = False
    save: str | Path | None = None

    def __post_init__(self) -> None:
        if self.save is not None:
            check_new_output(Path(self.save), ".rrd", field="rerun_save")
        if self.live:
            ensure_viewer()  # before the run starts: a missing viewer is a bad option

    def open(self, *, start_unix_ns: int, name: str = APPLICATION_ID) -> RerunView:
        """Start the view; ``t_s = 0`` is at ``start_unix_ns``."""
        save = None if self.save is None else Path(self.save)
        return RerunView(live=self.live, save=save, start_unix_ns=start_unix_ns, name=name)


def rerun_options(live: bool, save: str | Path | None) -> RerunOptions | None:
    """The options of the command line, or None when neither is given."""
    return None if not live and save is None else RerunOptions(live, save)


def sample_from_step(
    step: LoopStep,
    *,
    frame: NDArray[np.uint8] | None = None,
    truth: FrameTruth | None = None,
    q_motor_mm: ArrayLike | None = None,
) -> ViewSample:
    """A view sample from one period of the loop (:class:`~continuum_servo.loop.LoopStep`).

    Parameters
    ----------
    step : LoopStep
    frame : ndarray of uint8, optional
        The camera image of the period (default: the step's frame, if it is one).
    truth : FrameTruth, optional
        The simulator's ground truth: the true roll and the motors.
    q_motor_mm : array_like, shape (n,), optional
        Measured motor positions (the rig's STATE); default the truth's.
    """
    if frame is None and isinstance(step.frame, np.ndarray) and step.frame.ndim in (2, 3):
        frame = step.frame
    motion = step.motion
    if q_motor_mm is None and truth is not None:
        q_motor_mm = truth.q_motor_mm
    return ViewSample(
        t_s=step.t_s,
        frame=frame,
        points_px=np.asarray(motion.points_curr, dtype=np.float64),
        target_px=step.target_px,
        flow_px=np.asarray(motion.flow, dtype=np.float64) if motion.valid else None,
        command_px=step.command_px,
        distance_px=step.distance_px,
        theta_hat_rad=step.theta_hat_rad,
        theta_meas_rad=step.theta_meas_rad,
        true_roll_rad=None if truth is None else truth.true_roll_rad,
        q_setpoint_mm=step.q_setpoint_mm,
        q_motor_mm=None if q_motor_mm is None else np.asarray(q_motor_mm, dtype=np.float64),
    )


def log_samples(log: RigLog) -> Iterator[ViewSample]:
    """The view samples of every frame of a loaded log (its frames read one by one)."""
    frames = log.frames()
    for k in range(len(log)):
        yield ViewSample(
            t_s=float(log.t_ns[k]) * 1e-9,
            frame=next(frames) if log.has_frames else None,
            target_px=log.target_px[k],
            flow_px=log.flow_px[k],
            command_px=log.command_px[k],
            distance_px=float(log.distance_px[k]),
            theta_hat_rad=float(log.theta_hat_rad[k]),
            theta_meas_rad=float(log.theta_meas_rad[k]),
            true_roll_rad=float(log.true_roll_rad[k]),
            q_setpoint_mm=log.q_setpoint_mm[k],
            q_motor_mm=log.q_motor_mm[k],
        )


def log_to_view(view: RerunView, log: RigLog) -> None:
    """Log every frame of ``log`` to ``view``."""
    for sample in log_samples(log):
        view.log(sample)


def show_replay(options: RerunOptions, recording: Any, result: Any) -> None:
    """``replay --rerun``: the recording, plus each replayed estimate as
    ``plots/replay_theta_hat_deg/<label>``.

    Parameters
    ----------
    options : RerunOptions
    recording : Recording
    result : ReplayResult
        :func:`~continuum_servo.replay.replay_recording` of ``recording``.
    """
    log = log_of_recording(recording)
    with options.open(start_unix_ns=log.start_unix_ns, name=log.source.name) as view:
        log_to_view(view, log)
        for label, theta in result.theta_hat_rad.items():
            entity = "plots/replay_theta_hat_deg/" + re.sub(r"[^A-Za-z0-9_.-]", "_", label)
            for t_s, theta_rad in zip(result.t_s, theta, strict=True):
                view.scalar(float(t_s), entity, math.degrees(theta_rad))


def write_rrd(log: RigLog, out: Path) -> dict[str, int]:
    """``export --format rerun``: the whole log as a new ``.rrd`` file; rows per entity."""
    check_new_output(out, ".rrd")
    with RerunView(save=out, start_unix_ns=log.start_unix_ns, name=log.source.name) as view:
        log_to_view(view, log)
    return dict(view.rows)
