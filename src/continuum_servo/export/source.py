"""What an export reads: a recording or a trial folder, as one :class:`RigLog`.

Two kinds of folder hold a run's per-frame signals:

- a **recording** (``servo --record``, ``run --record``, ``teleop --record``;
  :mod:`continuum_servo.recording`): ``meta.json``, ``samples.csv`` and the frames;
- a **trial folder** (``run`` or ``reproduce --out``; :mod:`continuum_servo.experiments.study`):
  ``study.json`` and ``trials/<id>.csv``, no frames.

Both logs use the trial-log columns (:func:`~continuum_servo.logs.trial_csv_columns`),
so both load into the same :class:`RigLog`, with times made absolute by
:func:`start_time_ns`.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from continuum_servo.errors import InputError, mention
from continuum_servo.logs import motor_columns
from continuum_servo.recording import Recording, load_recording

__all__ = ["RigLog", "load_rig_log", "log_of_recording", "parse_start_time", "start_time_ns"]


@dataclass(frozen=True)
class RigLog:
    """Every frame's signals of one run, internal units; ``K`` frames, ``n`` tendons.

    Attributes
    ----------
    source : Path
        The folder read.
    start_unix_ns : int
        Wall-clock time of ``t = 0``, ns since the Unix epoch (UTC).
    t_ns : ndarray of int64, shape (K,)
        Frame times from the start, ns.
    target_px, flow_px, command_px : ndarray, shape (K, 2)
        Detected marker (NaN where not seen), measured flow (NaN where none was
        measured or the tracker rejected it) and the command sent after the frame, px
        (flow and command per frame).
    distance_px : ndarray, shape (K,)
        ``|target - centre|`` (NaN where not seen).
    theta_hat_rad, theta_meas_rad, true_roll_rad : ndarray, shape (K,)
        Estimate used on the frame, measurement accepted on it, simulated roll ``psi``
        (NaN where none).
    q_setpoint_mm, q_motor_mm : ndarray, shape (K, n)
        Set-points sent after the frame, and the measured motor positions at the frame
        (NaN where unknown).
    recording : Recording or None
        The recording, for its frames; None for a trial folder.
    """

    source: Path
    start_unix_ns: int
    t_ns: NDArray[np.int64]
    target_px: NDArray[np.float64]
    flow_px: NDArray[np.float64]
    command_px: NDArray[np.float64]
    distance_px: NDArray[np.float64]
    theta_hat_rad: NDArray[np.float64]
    theta_meas_rad: NDArray[np.float64]
    true_roll_rad: NDArray[np.float64]
    q_setpoint_mm: NDArray[np.float64]
    q_motor_mm: NDArray[np.float64]
    recording: Recording | None = None

    def __len__(self) -> int:
        return int(self.t_ns.shape[0])

    @property
    def n_tendons(self) -> int:
        """Number of tendons ``n``."""
        return int(self.q_setpoint_mm.shape[1])

    @property
    def has_frames(self) -> bool:
        """Whether the frames were recorded (a recording) or not (a trial folder)."""
        return self.recording is not None

    @property
    def stamps_ns(self) -> NDArray[np.int64]:
        """Absolute frame times, ns since the Unix epoch, shape (K,)."""
        return self.start_unix_ns + self.t_ns

    def frames(self) -> Iterator[NDArray[np.uint8]]:
        """The recorded frames in order (nothing for a trial folder)."""
        if self.recording is not None:
            yield from self.recording.frames()


def parse_start_time(text: str, field: str = "start_time") -> int:
    """ns since the Unix epoch from ISO 8601 (``2026-12-15T05:00:00Z``; UTC if no offset)
    or from Unix seconds (``1765774800.5``)."""
    try:
        seconds = float(text)
    except ValueError:
        try:
            when = datetime.fromisoformat(text)
        except ValueError:
            raise InputError(
                f"{text!r} is neither ISO 8601 nor Unix seconds", field=field
            ) from None
        if when.tzinfo is None:
            when = when.replace(tzinfo=UTC)
        seconds = when.timestamp()
    if not math.isfinite(seconds) or seconds < 0:
        raise InputError(f"{text!r} is not a time after 1970", field=field)
    return round(seconds * 1e9)


def start_time_ns(directory: Path, meta: dict | None, start_time: str | None) -> int:
    """The wall clock of ``t = 0``: ``start_time`` if given, else the recording's
    ``start_unix_ns``, else (older recordings) its ``created_unix_s``, else the
    modification time of the folder's ``study.json`` (a trial folder)."""
    if start_time is not None:
        return parse_start_time(start_time)
    meta = meta or {}
    if isinstance(meta.get("start_unix_ns"), int):
        return int(meta["start_unix_ns"])
    if isinstance(meta.get("created_unix_s"), int | float):
        return round(float(meta["created_unix_s"]) * 1e9)
    return (directory / "study.json").stat().st_mtime_ns


def log_of_recording(recording: Recording, start_time: str | None = None) -> RigLog:
    """A loaded recording as a :class:`RigLog` (``start_time`` as in :func:`load_rig_log`)."""
    shape = recording.meta.get("frame_shape") or [0, 0]
    centre = np.array([(shape[1] - 1) / 2.0, (shape[0] - 1) / 2.0])  # PinholeCamera.centre_px
    return RigLog(
        source=recording.directory,
        start_unix_ns=start_time_ns(recording.directory, recording.meta, start_time),
        t_ns=np.round(recording.t_s * 1e9).astype(np.int64),
        target_px=recording.target_px,
        flow_px=np.where(recording.flow_valid[:, None], recording.flow_px, np.nan),
        command_px=recording.command_px,
        distance_px=np.linalg.norm(recording.target_px - centre, axis=1),
        theta_hat_rad=recording.theta_hat_rad,
        theta_meas_rad=recording.theta_meas_rad,
        true_roll_rad=recording.true_roll_rad,
        q_setpoint_mm=recording.q_setpoint_mm,
        q_motor_mm=recording.q_motor_mm,
        recording=recording,
    )


def _trial_csv(directory: Path, trial: str | None) -> Path:
    logs = sorted((directory / "trials").glob("*.csv"))
    if trial is not None:
        path = directory / "trials" / f"{trial}.csv"
        if path not in logs:
            names = ", ".join(p.stem for p in logs) or "none"
            raise InputError(f"no trial {trial!r} in {directory} (trials: {names})", field="trial")
        return path
    if len(logs) != 1:
        names = ", ".join(p.stem for p in logs) or "none"
        raise InputError(
            f"{directory}: {len(logs)} trials, pick one with {mention('trial')} ({names})"
        )
    return logs[0]


def _numbers(rows: list[dict[str, str]], name: str, path: Path) -> NDArray[np.float64]:
    """A column as floats (NaN for empty or absent cells); a bad cell names the line."""
    out = np.full(len(rows), np.nan)
    for i, row in enumerate(rows):
        text = row.get(name) or ""
        if text:
            try:
                out[i] = float(text)
            except ValueError:
                raise InputError(
                    f"{path}: line {i + 2}: field '{name}': not a number: {text!r}"
                ) from None
    return out


def _from_trial_folder(directory: Path, trial: str | None, start_time: str | None) -> RigLog:
    path = _trial_csv(directory, trial)
    with path.open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    if not rows:
        raise InputError(f"{path}: no frames logged")
    n = sum(1 for c in rows[0] if c[:1] == "q" and c.endswith("_mm") and c[1:-3].isdigit())
    if n == 0 or "t_s" not in rows[0]:
        raise InputError(f"{path}: field 't_s': not a trial log")

    def col(name: str) -> NDArray[np.float64]:
        return _numbers(rows, name, path)

    def pair(prefix: str) -> NDArray[np.float64]:
        return np.stack([col(f"{prefix}_x_px"), col(f"{prefix}_y_px")], axis=1)

    return RigLog(
        source=directory,
        start_unix_ns=start_time_ns(directory, None, start_time),
        t_ns=np.round(col("t_s") * 1e9).astype(np.int64),
        target_px=pair("target"),
        flow_px=np.where(col("flow_valid")[:, None] == 1, pair("flow"), np.nan),
        command_px=pair("cmd"),
        distance_px=col("distance_px"),
        theta_hat_rad=np.radians(col("theta_hat_deg")),
        theta_meas_rad=np.radians(col("theta_meas_deg")),
        true_roll_rad=np.radians(col("true_roll_deg")),
        q_setpoint_mm=np.stack([col(f"q{i}_mm") for i in range(n)], axis=1),
        q_motor_mm=np.stack([col(c) for c in motor_columns(n)], axis=1),
    )


def load_rig_log(
    directory: str | Path, *, trial: str | None = None, start_time: str | None = None
) -> RigLog:
    """Load a recording or a trial folder.

    Parameters
    ----------
    directory : str or Path
        A recording (``meta.json``) or a trial folder (``study.json`` and ``trials/``).
    trial : str, optional
        Which trial of a folder holding several (its id, the CSV's name).
    start_time : str, optional
        Wall clock of ``t = 0`` (:func:`parse_start_time`), overriding the folder's.

    Raises
    ------
    InputError
        One line naming the folder or file and the field.
    """
    root = Path(directory)
    if not root.is_dir():
        raise InputError(f"{root}: folder not found")
    if (root / "meta.json").is_file():
        if trial is not None:
            raise InputError(f"{root} is a recording (one run), not a trial folder", field="trial")
        return log_of_recording(load_recording(root), start_time)
    if (root / "study.json").is_file():
        return _from_trial_folder(root, trial, start_time)
    raise InputError(f"{root}: not a recording (no meta.json) nor a trial folder (no study.json)")
