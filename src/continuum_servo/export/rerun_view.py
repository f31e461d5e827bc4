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
import re
import socket
from collections import Counter
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError
from continuum_servo.export import check_new_output
from continuum_servo.export.source import RigLog, log_of_recording
from continuum_servo.geometry import wrap_angle

__all__ = [
    "ARROW_SCALE",
    "TIMELINE",
    "RerunOptions",
    "RerunView",
    "ViewSample",
    "log_to_view",
    "rerun_options",
    "sample_from_row",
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


def ensure_viewer() -> None:
    """Spawn a Rerun viewer on 127.0.0.1:VIEWER_PORT unless one listens there already.

    Raises
    ------
    InputError
        None listens and none could be started (no display, no ``rerun`` executable).
    """
    if _viewer_listening():
        return
    import rerun as rr

    rr.spawn(port=VIEWER_PORT, connect=False, recording=rr.RecordingStream(APPLICATION_ID))
    if not _viewer_listening():
        raise InputError(
            f"--rerun: no Rerun viewer on 127.0.0.1:{VIEWER_PORT} and none could be "
            "started (no display?); use --rerun-save FILE.rrd"
        )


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
            check_new_output(Path(self.save), ".rrd", option="--rerun-save")
        if self.live:
            ensure_viewer()  # before the run starts: a missing viewer is a bad option

    def open(self, *, start_unix_ns: int, name: str = APPLICATION_ID) -> RerunView:
        """Start the view; ``t_s = 0`` is at ``start_unix_ns``."""
        save = None if self.save is None else Path(self.save)
        return RerunView(live=self.live, save=save, start_unix_ns=start_unix_ns, name=name)


def rerun_options(live: bool, save: str | Path | None) -> RerunOptions | None:
    """The options of the command line, or None when neither is given."""
    return None if not live and save is None else RerunOptions(live, save)


def _opt(value: Any) -> NDArray[np.float64] | None:
    return None if value is None else np.asarray(value, dtype=np.float64)


def sample_from_row(
    row: dict[str, Any],
    n_tendons: int,
    frame: NDArray[np.uint8] | None = None,
    points_px: NDArray[np.float64] | None = None,
) -> ViewSample:
    """A view sample from a per-frame log row (degrees, None for missing: the trial's
    :data:`~continuum_servo.experiments.trial.FrameCallback` row)."""

    def rad(name: str) -> float | None:
        return None if row.get(name) is None else math.radians(row[name])

    def pair(prefix: str) -> NDArray[np.float64] | None:
        x, y = row.get(f"{prefix}_x_px"), row.get(f"{prefix}_y_px")
        return None if x is None or y is None else np.array([x, y], dtype=np.float64)

    motors = [row.get(f"q{i}_motor_mm") for i in range(n_tendons)]
    return ViewSample(
        t_s=float(row["t_s"]),
        frame=frame,
        points_px=points_px,
        target_px=pair("target"),
        flow_px=pair("flow"),
        command_px=pair("cmd"),
        distance_px=row.get("distance_px"),
        theta_hat_rad=rad("theta_hat_deg"),
        theta_meas_rad=rad("theta_meas_deg"),
        true_roll_rad=rad("true_roll_deg"),
        q_setpoint_mm=np.array([row[f"q{i}_mm"] for i in range(n_tendons)], dtype=np.float64),
        q_motor_mm=None if None in motors else np.array(motors, dtype=np.float64),
    )


def sample_from_step(step: Any) -> ViewSample:
    """A view sample from a :class:`~continuum_servo.hardware.servo.ServoStep`."""
    out, motion = step.output, step.motion
    target = _opt(step.target_px)
    distance = None
    if target is not None and step.frame is not None:
        h, w = step.frame.shape[:2]  # distance to PinholeCamera.centre_px
        distance = float(np.hypot(target[0] - (w - 1) / 2.0, target[1] - (h - 1) / 2.0))
    return ViewSample(
        t_s=step.t_s,
        frame=step.frame,
        points_px=None if motion is None else _opt(motion.points_curr),
        target_px=target,
        flow_px=None if motion is None or not motion.valid else _opt(motion.flow),
        command_px=None if out is None else _opt(out.command_px),
        distance_px=distance,
        theta_hat_rad=None if out is None else out.theta_hat_rad,
        theta_meas_rad=None if out is None else out.theta_meas_rad,
        q_setpoint_mm=None if out is None else _opt(out.q_setpoint_mm),
        q_motor_mm=_opt(step.q_motor_mm),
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
