"""Recording a servo run (frames, commands, timestamps) and reading it back for replay.

A recording is a folder::

    meta.json       format, version, tendon count, frame size, ``start_unix_ns`` (the
                    wall-clock time of ``t_s = 0``, ns since the Unix epoch), and what
                    the caller adds (source, estimator, alpha, controller config, ...)
    samples.csv     one row per frame: the trial log columns of
                    :func:`~continuum_servo.logs.trial_csv_columns` plus
                    ``frame`` (file name), ``t_us`` (exact time, integer microseconds),
                    ``held``, ``reason``, ``flow_valid``, ``flow_quality`` and the
                    measured motor positions ``q0_motor_mm ..`` (empty when unknown)
    frames/         000000.png, 000001.png, ... (lossless, so a replay sees the same pixels)

Row ``k`` holds frame ``k``, the flow measured over the interval ending at frame ``k``
and the command ``cmd`` sent *after* frame ``k``: the flow on row ``k + 1`` answers the
command on row ``k`` (this is how :mod:`continuum_servo.replay` pairs them). Every row is
flushed when written, so an interrupted run keeps what it recorded.
"""

from __future__ import annotations

import csv
import json
import math
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from continuum_servo.errors import InputError
from continuum_servo.logs import (
    TrialCsvWriter,
    atomic_write_json,
    motor_columns,
    trial_csv_columns,
)

__all__ = ["RECORDING_FORMAT", "Recorder", "Recording", "load_recording"]

RECORDING_FORMAT = "continuum-servo-recording"
_VERSION = 1
# t_us: the frame time in whole microseconds, exact (the trial log's floats keep 6 digits).
_EXTRA_COLUMNS = ("frame", "t_us", "held", "reason", "flow_valid", "flow_quality")


def _deg(angle_rad: float | None) -> float | None:
    return None if angle_rad is None else math.degrees(angle_rad)


class Recorder:
    """Write a recording folder frame by frame.

    Parameters
    ----------
    directory : str or Path
        Created if missing; it must be empty (or absent) unless ``overwrite``.
    n_tendons : int
        Number of set-point columns ``q0_mm ..``.
    meta : mapping, optional
        Extra JSON-serializable entries for ``meta.json`` (source, estimator, alpha...).
    overwrite : bool
        Allow a non-empty folder (its old files are left, ``samples.csv`` replaced).
    option : str
        Name of the option for error messages (``--record``).

    Examples
    --------
    >>> with Recorder("run1", n_tendons=4, meta={"alpha": 0.95}) as rec:  # doctest: +SKIP
    ...     rec.write(t_s, frame, command_px=out.command_px, q_setpoint_mm=out.q_setpoint_mm)
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        n_tendons: int,
        meta: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        option: str = "--record",
    ) -> None:
        self.directory = Path(directory)
        if self.directory.exists() and not self.directory.is_dir():
            raise InputError(f"{option}: '{self.directory}' exists and is not a folder")
        if self.directory.is_dir() and any(self.directory.iterdir()) and not overwrite:
            raise InputError(f"{option}: folder '{self.directory}' is not empty")
        self.frames_dir = self.directory / "frames"
        try:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(
                f"{option}: cannot create '{self.directory}': {exc.strerror}"
            ) from None
        self.n_tendons = n_tendons
        self.meta: dict[str, Any] = {
            "format": RECORDING_FORMAT,
            "version": _VERSION,
            "n_tendons": n_tendons,
            "created_unix_s": time.time(),
            **(meta or {}),
        }
        self._csv = TrialCsvWriter(
            self.directory / "samples.csv",
            trial_csv_columns(n_tendons, (*_EXTRA_COLUMNS, *motor_columns(n_tendons))),
        )
        self._shape: tuple[int, ...] | None = None
        self.frames = 0
        atomic_write_json(self.directory / "meta.json", self.meta)

    def write(
        self,
        t_s: float,
        frame: NDArray[np.uint8],
        *,
        command_px: ArrayLike,
        q_setpoint_mm: ArrayLike,
        flow_px: ArrayLike | None = None,
        flow_valid: bool = False,
        flow_quality: float | None = None,
        target_px: ArrayLike | None = None,
        theta_hat_rad: float | None = None,
        theta_meas_rad: float | None = None,
        held: bool = False,
        reason: str = "",
        true_roll_rad: float | None = None,
        q_motor_mm: ArrayLike | None = None,
    ) -> int:
        """Save one frame and its row; return the frame index.

        Parameters
        ----------
        t_s : float
            Frame time, s (from the start of the run).
        frame : ndarray of uint8, shape (H, W) or (H, W, 3)
        command_px : array_like, shape (2,)
            Image command ``c`` sent after this frame (zeros when held), px.
        q_setpoint_mm : array_like, shape (n,)
            Tendon set-points sent after this frame, mm.
        flow_px : array_like, shape (2,), optional
            Image motion over the interval ending at this frame, px.
        flow_valid, flow_quality : bool, float
            The tracker's verdict on ``flow_px``.
        target_px : array_like, shape (2,), optional
            Detected marker, px; None when not seen.
        theta_hat_rad, theta_meas_rad : float, optional
            Correction used for the command and the measurement accepted this frame.
        held, reason : bool, str
            Whether the controller held and why.
        true_roll_rad : float, optional
            Ground truth (simulation only).
        q_motor_mm : array_like, shape (n,), optional
            Measured motor positions at this frame, mm (the robot's STATE, or the
            simulator's motors); None when unknown (a dry run without a robot).
        """
        img = np.asarray(frame)
        if img.dtype != np.uint8 or img.ndim not in (2, 3):
            raise ValueError(
                f"frame must be uint8 (H, W) or (H, W, 3), got {img.dtype} {img.shape}"
            )
        if self._shape is None:
            self._shape = img.shape
            self.meta["frame_shape"] = list(img.shape)
            # The wall clock of t_s = 0, so that exports carry absolute times.
            self.meta["start_unix_ns"] = time.time_ns() - round(float(t_s) * 1e9)
            atomic_write_json(self.directory / "meta.json", self.meta)
        elif img.shape != self._shape:
            raise ValueError(f"frame shape changed from {self._shape} to {img.shape}")
        q = np.asarray(q_setpoint_mm, dtype=np.float64).reshape(-1)
        if q.shape != (self.n_tendons,):
            raise ValueError(f"q_setpoint_mm must have shape ({self.n_tendons},), got {q.shape}")
        cmd = np.asarray(command_px, dtype=np.float64).reshape(2)
        name = f"{self.frames:06d}.png"
        if not cv2.imwrite(str(self.frames_dir / name), img):
            raise OSError(f"{self.frames_dir / name}: cannot write frame")
        row: dict[str, Any] = {
            "t_s": float(t_s),
            "cmd_x_px": float(cmd[0]),
            "cmd_y_px": float(cmd[1]),
            "theta_hat_deg": _deg(theta_hat_rad),
            "theta_meas_deg": _deg(theta_meas_rad),
            "true_roll_deg": _deg(true_roll_rad),
            "frame": f"frames/{name}",
            "t_us": round(float(t_s) * 1e6),
            "held": bool(held),
            "reason": reason,
            "flow_valid": bool(flow_valid),
            "flow_quality": flow_quality,
            **{f"q{i}_mm": float(v) for i, v in enumerate(q)},
        }
        if q_motor_mm is not None:
            qm = np.asarray(q_motor_mm, dtype=np.float64).reshape(self.n_tendons)
            row.update(zip(motor_columns(self.n_tendons), (float(v) for v in qm), strict=True))
        if flow_px is not None:
            flow = np.asarray(flow_px, dtype=np.float64).reshape(2)
            row["flow_x_px"], row["flow_y_px"] = float(flow[0]), float(flow[1])
        if target_px is not None:
            target = np.asarray(target_px, dtype=np.float64).reshape(2)
            h, w = img.shape[:2]
            centre = np.array([(w - 1) / 2.0, (h - 1) / 2.0])  # PinholeCamera.centre_px
            row["target_x_px"], row["target_y_px"] = float(target[0]), float(target[1])
            row["distance_px"] = float(np.hypot(*(target - centre)))
        self._csv.write(row)
        self.frames += 1
        return self.frames - 1

    def write_step(
        self,
        t_s: float,
        frame: NDArray[np.uint8],
        output: Any,
        motion: Any,
        target_px: ArrayLike | None,
        *,
        true_roll_rad: float | None = None,
        q_motor_mm: ArrayLike | None = None,
    ) -> int:
        """Record one controller step: :meth:`write` filled from its outputs.

        Parameters
        ----------
        t_s, frame : float, ndarray
            As in :meth:`write`.
        output : ControlOutput
            What :meth:`ServoController.step <continuum_servo.control.ServoController.step>`
            returned for ``frame``.
        motion : ImageMotion or None
            The tracker's measurement on ``frame``.
        target_px : array_like, shape (2,), or None
            The detected marker.
        true_roll_rad : float, optional
            Ground truth (simulation only).
        q_motor_mm : array_like, shape (n,), optional
            Measured motor positions at ``frame``, mm.
        """
        return self.write(
            t_s,
            frame,
            command_px=output.command_px,
            q_setpoint_mm=output.q_setpoint_mm,
            flow_px=None if motion is None else motion.flow,
            flow_valid=False if motion is None else bool(motion.valid),
            flow_quality=None if motion is None else float(motion.quality),
            target_px=target_px,
            theta_hat_rad=output.theta_hat_rad,
            theta_meas_rad=output.theta_meas_rad,
            held=output.held,
            reason=output.reason,
            true_roll_rad=true_roll_rad,
            q_motor_mm=q_motor_mm,
        )

    def close(self) -> None:
        """Close the CSV and record the frame count in ``meta.json`` (idempotent)."""
        self._csv.close()
        self.meta["frames"] = self.frames
        atomic_write_json(self.directory / "meta.json", self.meta)

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


@dataclass(frozen=True)
class Recording:
    """A recording read back by :func:`load_recording`.

    Attributes
    ----------
    directory : Path
    meta : dict
        ``meta.json``.
    t_s : ndarray, shape (K,)
        Frame times, s.
    command_px : ndarray, shape (K, 2)
        Command sent after each frame.
    q_setpoint_mm : ndarray, shape (K, n)
    flow_px : ndarray, shape (K, 2)
        Recorded online flow (NaN where none was recorded).
    theta_hat_rad : ndarray, shape (K,)
        Recorded online estimate (NaN where none).
    target_px : ndarray, shape (K, 2)
        Recorded marker position (NaN where not seen).
    frame_paths : list of Path
    theta_meas_rad : ndarray, shape (K,)
        Measurement accepted on each frame (NaN where none).
    true_roll_rad : ndarray, shape (K,)
        Simulated roll ``psi`` (NaN off the simulator).
    q_motor_mm : ndarray, shape (K, n)
        Measured motor positions (NaN where unknown, and in recordings made before
        they were recorded).
    """

    directory: Path
    meta: dict[str, Any]
    t_s: NDArray[np.float64]
    command_px: NDArray[np.float64]
    q_setpoint_mm: NDArray[np.float64]
    flow_px: NDArray[np.float64]
    theta_hat_rad: NDArray[np.float64]
    target_px: NDArray[np.float64]
    frame_paths: list[Path]
    theta_meas_rad: NDArray[np.float64]
    true_roll_rad: NDArray[np.float64]
    q_motor_mm: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.frame_paths)

    def frames(self) -> Iterator[NDArray[np.uint8]]:
        """Read the frames in order (unchanged: gray stays gray, BGR stays BGR)."""
        for path in self.frame_paths:
            img = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
            if img is None:
                raise InputError(f"{path}: missing or unreadable frame")
            yield img


def _number(text: str, source: str, field: str, *, required: bool) -> float:
    if text == "":
        if required:
            raise InputError(f"{source}: field '{field}': missing value")
        return math.nan
    try:
        value = float(text)
    except ValueError:
        raise InputError(f"{source}: field '{field}': not a number: {text!r}") from None
    if not math.isfinite(value):
        raise InputError(f"{source}: field '{field}': not finite")
    return value


_OPTIONAL_NUMBERS = (
    "flow_x_px",
    "flow_y_px",
    "theta_hat_deg",
    "theta_meas_deg",
    "true_roll_deg",
    "target_x_px",
    "target_y_px",
)


def load_recording(directory: str | Path) -> Recording:
    """Read a recording folder written by :class:`Recorder`.

    Raises
    ------
    InputError
        One line naming the file and the field for a missing folder, a foreign
        ``meta.json``, or a malformed row.
    """
    root = Path(directory)
    meta_path = root / "meta.json"
    if not root.is_dir():
        raise InputError(f"{root}: recording folder not found")
    try:
        meta = json.loads(meta_path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise InputError(f"{meta_path}: file not found (not a recording folder?)") from None
    except (OSError, ValueError) as exc:
        raise InputError(f"{meta_path}: unreadable: {exc}") from None
    if not isinstance(meta, dict) or meta.get("format") != RECORDING_FORMAT:
        raise InputError(f"{meta_path}: field 'format': expected '{RECORDING_FORMAT}'")
    if meta.get("version") != _VERSION:
        raise InputError(f"{meta_path}: field 'version': expected {_VERSION}")
    n = meta.get("n_tendons")
    if not isinstance(n, int) or n < 1:
        raise InputError(f"{meta_path}: field 'n_tendons': expected a positive integer")
    csv_path = root / "samples.csv"
    try:
        with csv_path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except FileNotFoundError:
        raise InputError(f"{csv_path}: file not found") from None
    needed = trial_csv_columns(n, _EXTRA_COLUMNS)
    if rows and (missing := [c for c in needed if c not in rows[0]]):
        raise InputError(f"{csv_path}: field '{missing[0]}': column missing")
    if not rows:
        raise InputError(f"{csv_path}: no frames recorded")
    cols: dict[str, list[float]] = {}
    for line, row in enumerate(rows, start=2):
        src = f"{csv_path}: line {line}"
        for name in ("t_us", "cmd_x_px", "cmd_y_px", *(f"q{i}_mm" for i in range(n))):
            cols.setdefault(name, []).append(_number(row[name], src, name, required=True))
        for name in (*_OPTIONAL_NUMBERS, *motor_columns(n)):
            # Motor columns are absent in recordings made before they were recorded.
            value = row.get(name) or ""
            cols.setdefault(name, []).append(_number(value, src, name, required=False))
    paths = []
    for line, row in enumerate(rows, start=2):
        rel = Path(row["frame"])
        if rel.is_absolute() or ".." in rel.parts or not row["frame"]:
            raise InputError(f"{csv_path}: line {line}: field 'frame': not a file in the folder")
        paths.append(root / rel)
    arr = {k: np.asarray(v, dtype=np.float64) for k, v in cols.items()}
    return Recording(
        directory=root,
        meta=meta,
        t_s=arr["t_us"] * 1e-6,
        command_px=np.stack([arr["cmd_x_px"], arr["cmd_y_px"]], axis=1),
        q_setpoint_mm=np.stack([arr[f"q{i}_mm"] for i in range(n)], axis=1),
        flow_px=np.stack([arr["flow_x_px"], arr["flow_y_px"]], axis=1),
        theta_hat_rad=np.radians(arr["theta_hat_deg"]),
        target_px=np.stack([arr["target_x_px"], arr["target_y_px"]], axis=1),
        frame_paths=paths,
        theta_meas_rad=np.radians(arr["theta_meas_deg"]),
        true_roll_rad=np.radians(arr["true_roll_deg"]),
        q_motor_mm=np.stack([arr[name] for name in motor_columns(n)], axis=1),
    )
