"""Recording a servo run (frames, commands, timestamps) and reading it back for replay.

A recording is a folder::

    meta.json       format, version, tendon count, frame size, ``start_unix_ns`` (the
                    wall-clock time of ``t_s = 0``, ns since the Unix epoch), and what
                    the caller adds (source, estimator, alpha, controller config, ...)
    samples.csv     one row per period (:func:`~continuum_servo.logs.step_row`): the
                    trial log columns of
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
from typing import TYPE_CHECKING, Any

import cv2
import numpy as np
from numpy.typing import NDArray

from continuum_servo.errors import InputError
from continuum_servo.logs import (
    FrameTruth,
    TrialCsvWriter,
    atomic_write_json,
    motor_columns,
    step_row,
    trial_csv_columns,
)

if TYPE_CHECKING:
    from continuum_servo.loop import LoopStep

__all__ = ["RECORDING_FORMAT", "Recorder", "Recording", "load_recording"]

RECORDING_FORMAT = "continuum-servo-recording"
_VERSION = 1
# t_us: the frame time in whole microseconds, exact (the trial log's floats keep 6 digits).
_EXTRA_COLUMNS = ("frame", "t_us", "held", "reason", "flow_valid", "flow_quality")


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
    field : str
        The library field that holds ``directory``, for error messages (``record``: the
        CLI prints its option, ``--record``).

    Examples
    --------
    >>> with Recorder("run1", n_tendons=4, meta={"alpha": 0.95}) as rec:  # doctest: +SKIP
    ...     rec.write_step(loop.step(t_s, delivery, q_mm))
    """

    def __init__(
        self,
        directory: str | Path,
        *,
        n_tendons: int,
        meta: Mapping[str, Any] | None = None,
        overwrite: bool = False,
        field: str = "record",
    ) -> None:
        self.directory = Path(directory)
        if self.directory.exists() and not self.directory.is_dir():
            raise InputError(f"'{self.directory}' exists and is not a folder", field=field)
        if self.directory.is_dir() and any(self.directory.iterdir()) and not overwrite:
            raise InputError(f"folder '{self.directory}' is not empty", field=field)
        self.frames_dir = self.directory / "frames"
        try:
            self.frames_dir.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise InputError(
                f"cannot create '{self.directory}': {exc.strerror}", field=field
            ) from None
        self.n_tendons = n_tendons
        self.meta: dict[str, Any] = {
            "format": RECORDING_FORMAT,
            "version": _VERSION,
            "n_tendons": n_tendons,
            "created_unix_s": time.time(),
            **(meta or {}),
        }
        columns = trial_csv_columns(n_tendons, (*_EXTRA_COLUMNS, *motor_columns(n_tendons)))
        self._columns = frozenset(columns)
        self._csv = TrialCsvWriter(self.directory / "samples.csv", columns)
        self._shape: tuple[int, ...] | None = None
        self.frames = 0
        atomic_write_json(self.directory / "meta.json", self.meta)

    def write_step(
        self,
        step: LoopStep,
        truth: FrameTruth | None = None,
        *,
        q_motor_mm: NDArray[np.float64] | None = None,
    ) -> int:
        """Record one loop period: its frame and its log row (:func:`~continuum_servo.logs.
        step_row`); return the frame index.

        Parameters
        ----------
        step : LoopStep
        truth : FrameTruth, optional
            Ground truth (simulation only).
        q_motor_mm : array_like, shape (n,), optional
            Measured motor positions at this frame, mm (the robot's STATE, or the
            simulator's motors); None when unknown (a dry run without a robot).
        """
        return self.write_row(step.frame, step_row(step, truth, q_motor_mm=q_motor_mm))

    def write_row(self, frame: object, row: Mapping[str, Any]) -> int:
        """Save one frame and its row of log columns; return the frame index.

        Parameters
        ----------
        frame : ndarray of uint8, shape (H, W) or (H, W, 3), or None
            What arrived. Anything that is not an image of the recording's shape (no
            frame, a malformed one the safety gate rejected) is saved as a black frame,
            so every period keeps its row and a replay still reads every file.
        row : mapping
            Values under :func:`~continuum_servo.logs.trial_csv_columns` names, as
            :func:`~continuum_servo.logs.step_row` makes them; ``t_s`` is required.
        """
        t_s = float(row["t_s"])
        img = self._image(frame, t_s)
        name = f"{self.frames:06d}.png"
        if not cv2.imwrite(str(self.frames_dir / name), img):
            raise OSError(f"{self.frames_dir / name}: cannot write frame")
        extra = {"frame": f"frames/{name}", "t_us": round(t_s * 1e6)}
        self._csv.write({k: v for k, v in {**row, **extra}.items() if k in self._columns})
        self.frames += 1
        return self.frames - 1

    def _image(self, frame: object, t_s: float) -> NDArray[np.uint8]:
        """The frame to save: ``frame`` if it is an image of the recording's shape."""
        ok = (
            isinstance(frame, np.ndarray)
            and frame.dtype == np.uint8
            and (frame.ndim == 2 or (frame.ndim == 3 and frame.shape[2] == 3))
        )
        if self._shape is None:
            if not ok:
                raise ValueError("the first recorded frame must be a uint8 (H, W) or (H, W, 3)")
            assert isinstance(frame, np.ndarray)
            self._shape = frame.shape
            self.meta["frame_shape"] = list(frame.shape)
            # The wall clock of t_s = 0, so that exports carry absolute times.
            self.meta["start_unix_ns"] = time.time_ns() - round(t_s * 1e9)
            atomic_write_json(self.directory / "meta.json", self.meta)
        if ok and frame.shape == self._shape:  # type: ignore[union-attr]
            return frame  # type: ignore[return-value]
        return np.zeros(self._shape, np.uint8)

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
    flow_valid : ndarray of bool, shape (K,)
        The tracker's verdict on each recorded flow.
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
    flow_valid: NDArray[np.bool_]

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
        flow_valid=np.array([row["flow_valid"] == "1" for row in rows], dtype=bool),
    )
