"""The log format: per-frame rows from a :class:`~continuum_servo.loop.LoopStep`, and files
that survive interruption.

- :func:`step_row` is the one row builder: every per-frame row the project writes (the
  trial log ``trials/<id>.csv``, a recording's ``samples.csv``, the ``step`` events of
  ``servo --verbose``) is made from a loop step by it, under the column names of
  :func:`trial_csv_columns`.

- :class:`TrialCsvWriter` writes one row per frame and flushes it at once, so a trial
  stopped by Ctrl-C, SIGTERM or a crash keeps every row up to the stop.
- :func:`atomic_write_text` (and :func:`atomic_write_json`) write a temporary file in
  the destination folder, fsync it, then rename it over the target: a reader sees the
  old file or the new one, never half of one.

No NaN or inf is ever written: a missing value (marker not seen, no measurement) is an
empty CSV cell and ``null`` in JSON.
"""

from __future__ import annotations

import csv
import json
import math
import os
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any, TextIO

import numpy as np
from numpy.typing import NDArray

from continuum_servo.geometry import polar_parts

if TYPE_CHECKING:
    from continuum_servo.loop import LoopStep

__all__ = [
    "BASE_COLUMNS",
    "ESTIMATE_COLUMNS",
    "TRUTH_COLUMNS",
    "FrameTruth",
    "TrialCsvWriter",
    "atomic_write_json",
    "atomic_write_text",
    "finite_or_none",
    "markdown_table",
    "motor_columns",
    "step_row",
    "trial_csv_columns",
]

BASE_COLUMNS = (
    "t_s",
    "target_x_px",
    "target_y_px",
    "distance_px",
    "theta_hat_deg",
    "theta_meas_deg",
    "flow_x_px",
    "flow_y_px",
    "cmd_x_px",
    "cmd_y_px",
)

ESTIMATE_COLUMNS = ("scale_hat", "anisotropy_hat", "target_index")
"""The estimator's learned gain and anisotropy (1 for the rotation estimators), and the
index of the task's active target (:mod:`continuum_servo.tasks`)."""
TRUTH_COLUMNS = ("true_rotation_deg", "true_scale", "true_anisotropy")
"""The polar parts of the simulator's probed small-signal ``M`` (docs/method.md)."""


def trial_csv_columns(n_tendons: int, extra: Sequence[str] = ()) -> list[str]:
    """Per-frame CSV columns: the issue's fixed ones, ``q{i}_mm`` set-points, ``true_roll_deg``.

    Parameters
    ----------
    n_tendons : int
        Number of tendon set-point columns ``q0_mm .. q{n-1}_mm``.
    extra : sequence of str
        Further columns appended after ``true_roll_deg`` (e.g. ``held``, ``reason``).
    """
    return [*BASE_COLUMNS, *(f"q{i}_mm" for i in range(n_tendons)), "true_roll_deg", *extra]


def motor_columns(n_tendons: int) -> list[str]:
    """Measured motor position columns ``q0_motor_mm .. q{n-1}_motor_mm`` (mm)."""
    return [f"q{i}_motor_mm" for i in range(n_tendons)]


@dataclass(frozen=True)
class FrameTruth:
    """Ground truth of one simulated frame, for the log only (never for the controller).

    Attributes
    ----------
    true_roll_rad : float
        The simulator's actuation roll ``psi``.
    true_target_px : ndarray, shape (2,), or None
        The marker's true centre, None when out of view.
    q_motor_mm : ndarray, shape (n,)
        The motors' positions at the frame.
    faults : str
        Injected faults that struck the frame, joined by ``+`` ("" for none).
    true_matrix : ndarray, shape (2, 2), or None
        The plant's small-signal ``M`` from the latest probe
        (:func:`continuum_servo.sim.truth.probe_true_matrix`), None if never probed.
    true_polar : (float, float, float), optional
        :func:`~continuum_servo.geometry.polar_parts` of ``true_matrix``, when the
        caller computed them once for the probe (a trial's frames share one probe for a
        second); None: :func:`step_row` computes them.
    """

    true_roll_rad: float
    true_target_px: NDArray[np.float64] | None
    q_motor_mm: NDArray[np.float64]
    faults: str = ""
    true_matrix: NDArray[np.float64] | None = None
    true_polar: tuple[float, float, float] | None = None


def _finite(value: float | None) -> float | None:
    return None if value is None or not math.isfinite(value) else float(value)


def _deg(angle_rad: float | None) -> float | None:
    return None if angle_rad is None else math.degrees(angle_rad)


def step_row(
    step: LoopStep,
    truth: FrameTruth | None = None,
    *,
    q_motor_mm: NDArray[np.float64] | None = None,
) -> dict[str, Any]:
    """One period's log row (user units: degrees; None for a missing value).

    Parameters
    ----------
    step : LoopStep
    truth : FrameTruth, optional
        The simulator's ground truth (``true_roll_deg``, ``true_target_x_px``,
        ``true_target_y_px``, ``faults``, its motors); None on the rig (empty cells).
    q_motor_mm : ndarray, shape (n,), optional
        Measured motor positions (the rig's STATE); default the truth's, if any.

    Returns
    -------
    dict
        ``t_s``, ``target_x_px``, ``target_y_px``, ``distance_px``, ``theta_hat_deg``,
        ``theta_meas_deg``, ``flow_x_px``, ``flow_y_px``, ``cmd_x_px``, ``cmd_y_px``,
        ``q{i}_mm``, ``true_roll_deg``, ``held``, ``reason``, ``flow_valid``,
        ``flow_quality``, ``true_target_x_px``, ``true_target_y_px``, ``faults``,
        the simulated motors' positions ``q{i}_motor_mm`` (:func:`motor_columns`),
        ``scale_hat``, ``anisotropy_hat`` (the estimator's gain and anisotropy),
        ``true_rotation_deg``, ``true_scale``, ``true_anisotropy`` (the polar parts of
        the probed true ``M``; empty without a probe).
    """
    target = step.target_px
    out, motion = step.output, step.motion
    true_target = None if truth is None else truth.true_target_px
    row: dict[str, Any] = {
        "t_s": step.t_s,
        "target_x_px": None if target is None else _finite(float(target[0])),
        "target_y_px": None if target is None else _finite(float(target[1])),
        "distance_px": _finite(step.distance_px),
        "theta_hat_deg": math.degrees(out.theta_hat_rad),
        "theta_meas_deg": _deg(out.theta_meas_rad),
        "flow_x_px": float(motion.flow[0]),
        "flow_y_px": float(motion.flow[1]),
        "cmd_x_px": float(out.command_px[0]),
        "cmd_y_px": float(out.command_px[1]),
        **{f"q{i}_mm": float(q) for i, q in enumerate(out.q_setpoint_mm)},
        "true_roll_deg": None if truth is None else math.degrees(truth.true_roll_rad),
        "held": bool(out.held),
        "reason": out.reason,
        "flow_valid": bool(motion.valid),
        "flow_quality": float(motion.quality),
        "true_target_x_px": None if true_target is None else float(true_target[0]),
        "true_target_y_px": None if true_target is None else float(true_target[1]),
        "faults": None if truth is None else truth.faults,
        "scale_hat": _finite(out.scale_hat),
        "anisotropy_hat": _finite(out.anisotropy_hat),
        "target_index": int(step.target.index),
        **_true_polar(truth),
    }
    motors = truth.q_motor_mm if q_motor_mm is None and truth is not None else q_motor_mm
    if motors is not None:
        row.update(zip(motor_columns(len(motors)), (float(q) for q in motors), strict=True))
    return row


def _true_polar(truth: FrameTruth | None) -> dict[str, float | None]:
    """``true_rotation_deg``, ``true_scale``, ``true_anisotropy`` of the probed ``M``."""
    if truth is None or truth.true_matrix is None:
        return dict.fromkeys(TRUTH_COLUMNS)
    polar = truth.true_polar
    phi, scale, aniso = polar_parts(truth.true_matrix) if polar is None else polar
    return {
        "true_rotation_deg": math.degrees(phi),
        "true_scale": _finite(scale),
        "true_anisotropy": _finite(aniso),
    }


def finite_or_none(value: Any) -> Any:
    """``None`` for NaN/inf floats (and None), the value itself otherwise."""
    if value is None:
        return None
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def _cell(value: Any) -> str:
    if value.__class__ is float:  # most cells: the general path's verdict, sooner
        return f"{value:.6g}" if math.isfinite(value) else ""
    value = finite_or_none(value)
    if value is None:
        return ""
    if isinstance(value, bool):
        return "1" if value else "0"
    if isinstance(value, float):
        return f"{value:.6g}"
    return str(value)


class TrialCsvWriter:
    """Incremental per-frame CSV log: every row is flushed when written.

    Parameters
    ----------
    path : str or Path
        CSV file to create (its folder must exist). An existing file is replaced.
    columns : sequence of str
        Header; rows are mappings from these names to values (missing -> empty cell).
    """

    def __init__(self, path: str | Path, columns: Sequence[str]) -> None:
        self.path = Path(path)
        self.columns = list(columns)
        self._known = frozenset(self.columns)  # kept: every row is checked against it
        self._fh: TextIO | None = self.path.open("w", newline="", encoding="utf-8")
        self._writer = csv.writer(self._fh)
        self._writer.writerow(self.columns)
        self._fh.flush()
        self.rows = 0

    def write(self, row: Mapping[str, Any]) -> None:
        """Append one row and flush it to the operating system."""
        if self._fh is None:
            raise ValueError(f"{self.path}: log already closed")
        if not self._known.issuperset(row):
            unknown = set(row) - self._known
            raise ValueError(f"{self.path}: unknown log columns {sorted(unknown)}")
        self._writer.writerow([_cell(row.get(c)) for c in self.columns])
        self._fh.flush()
        self.rows += 1

    def close(self) -> None:
        """Flush, fsync and close (idempotent)."""
        if self._fh is not None:
            self._fh.flush()
            os.fsync(self._fh.fileno())
            self._fh.close()
            self._fh = None

    def __enter__(self) -> TrialCsvWriter:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` to ``path`` atomically (temporary file in the same folder, then rename)."""
    target = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        with os.fdopen(fd, "w", encoding="utf-8") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        os.replace(tmp, target)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def _clean(obj: Any) -> Any:
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_clean(v) for v in obj]
    if hasattr(obj, "item") and callable(obj.item):  # numpy scalar
        obj = obj.item()
    return finite_or_none(obj)


def atomic_write_json(path: str | Path, obj: Any) -> None:
    """Write ``obj`` as indented JSON atomically; NaN/inf become ``null``."""
    atomic_write_text(path, json.dumps(_clean(obj), indent=2, allow_nan=False) + "\n")


def markdown_table(rows: Sequence[Mapping[str, Any]], columns: Sequence[str]) -> str:
    """A GitHub markdown table of ``rows`` restricted to ``columns`` (None -> '-')."""

    def fmt(v: Any) -> str:
        v = finite_or_none(v)
        if v is None:
            return "-"
        if isinstance(v, bool):
            return "yes" if v else "no"
        if isinstance(v, float):
            return f"{v:.4g}"
        return str(v)

    lines = ["| " + " | ".join(columns) + " |", "|" + "---|" * len(columns)]
    lines += ["| " + " | ".join(fmt(r.get(c)) for c in columns) + " |" for r in rows]
    return "\n".join(lines) + "\n"
