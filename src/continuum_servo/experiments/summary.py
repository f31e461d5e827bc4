"""A study's summaries and figures, from in-memory trial records.

:func:`trial_summary` is one trial's record of ``summary.json`` from its
:class:`~continuum_servo.experiments.trial.TrialRecord`; :func:`write_summary` collects
the saved records into ``summary.json`` and ``summary.md``; :func:`make_figures` draws the
study's figures from the records. A CSV is read back (:func:`read_trial_record`) only
for a trial this process did not run (one finished before a ``--resume``).
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from continuum_servo.experiments.outcome import classify_trial
from continuum_servo.experiments.plots import (
    plot_distance,
    plot_sequence_paths,
    plot_target_path,
    plot_theta_hat,
    plot_tracking_error,
)
from continuum_servo.experiments.specs import TrialSpec, trial_config
from continuum_servo.experiments.trial import TrialRecord
from continuum_servo.geometry import polar_parts, wrap_angle
from continuum_servo.logs import atomic_write_json, atomic_write_text, markdown_table
from continuum_servo.tasks import target_metrics, tracking_error_rms

__all__ = [
    "SUMMARY_COLUMNS",
    "make_figures",
    "read_trial_record",
    "saved_records",
    "trial_summary",
    "write_summary",
]

SUMMARY_COLUMNS = (
    "env",
    "estimator",
    "alpha",
    "seed",
    "outcome",
    "converged",
    "time_to_converge_s",
    "final_distance_px",
    "theta_hat_final_deg",
    "true_correction_deg",
    "theta_hat_std_last_10s_deg",
    "true_rotation_correction_deg",
    "theta_hat_error_final_deg",
    "task",
    "path_efficiency_mean",
    "tracking_error_rms_px",
)


def _env_label(spec: TrialSpec) -> str:
    return Path(spec.env).stem if spec.env.endswith(".toml") else spec.env


def _circular_std_deg(theta_rad: np.ndarray) -> float | None:
    th = theta_rad[np.isfinite(theta_rad)]
    if th.size == 0:
        return None
    mean = math.atan2(float(np.mean(np.sin(th))), float(np.mean(np.cos(th))))
    return math.degrees(float(np.std(wrap_angle(th - mean))))


def trial_summary(spec: TrialSpec, record: TrialRecord, fps: float) -> dict[str, Any]:
    """The summary record of one trial (fields of ``summary.json``) from its record.

    Verdicts and metrics come from the true target (the marker, or the fixture point of a
    patch target), not from what the detector reported.
    """
    out = classify_trial(record.t_s, record.true_target_px, record.centre_px)
    task = _task_fields(spec, record)
    verdict = {
        "converged": out.converged,
        "time_to_converge_s": out.time_to_converge_s,
        "outcome": out.outcome,
    }
    if spec.task == "track":
        verdict = _track_verdict(record, task, out.outcome)
    n = record.n_frames
    theta_deg = record.theta_hat_deg
    last10 = record.t_s >= record.t_s[-1] - 10.0 if n else np.zeros(0, dtype=bool)
    return {
        "id": spec.trial_id,
        "env": _env_label(spec),
        "alpha": spec.effective_alpha,
        "estimator": spec.estimator,
        "seed": spec.seed,
        "seconds": n / fps,
        "frames": n,
        **verdict,
        "final_distance_px": out.final_distance_px,
        "theta_hat_final_deg": float(theta_deg[-1]) if n else None,
        "true_correction_deg": float(record.true_correction_deg[-1]) if n else None,
        "theta_hat_std_last_10s_deg": (
            _circular_std_deg(record.theta_hat_rad[last10]) if n else None
        ),
        **_final_truth_fields(record),
        **task,
        "csv": f"trials/{spec.trial_id}.csv",
    }


def _track_verdict(record: TrialRecord, task: Mapping[str, Any], outcome: str) -> dict[str, Any]:
    """A track trial's ``converged``: ``tracking_error_rms_px`` at most 10 px, the target
    in view on every frame after the first 5 s; ``time_to_converge_s`` its first arrival
    within 10 px; ``outcome`` ``converged``, else the rules' verdict (``stalled`` for one
    that held still near the centre, which a moving target does not make converged)."""
    rms = task["tracking_error_rms_px"]
    late = record.t_s >= record.t_s[0] + 5.0 if record.n_frames else np.zeros(0, bool)
    in_view = bool(np.all(np.isfinite(record.true_target_px[late])))
    converged = rms is not None and rms <= 10.0 and in_view
    if converged:
        return {
            "converged": True,
            "time_to_converge_s": task["targets"][0]["time_to_converge_s"],
            "outcome": "converged",
        }
    fallback = "stalled" if outcome == "converged" else outcome
    return {"converged": False, "time_to_converge_s": None, "outcome": fallback}


def _task_fields(spec: TrialSpec, record: TrialRecord) -> dict[str, Any]:
    """``task``, ``targets``, ``path_efficiency_mean`` (targets 2 onward, converged) and
    ``tracking_error_rms_px`` (task track: after the first 5 s; None for the others)."""
    index = np.zeros(record.n_frames, int) if record.target_index is None else record.target_index
    targets = target_metrics(record.t_s, record.true_target_px, record.centre_px, index)
    later = [t["path_efficiency"] for t in targets[1:] if t["path_efficiency"] is not None]
    return {
        "task": spec.task,
        "targets": targets,
        "path_efficiency_mean": float(np.mean(later)) if later else None,
        "tracking_error_rms_px": (
            tracking_error_rms(record.t_s, record.true_target_px, record.centre_px)
            if spec.task == "track"
            else None
        ),
    }


def _final_truth_fields(record: TrialRecord) -> dict[str, float | None]:
    """``true_rotation_correction_deg`` (last probe) and the signed final error against it.

    The correction an estimator should reach is minus the rotation of the polar
    decomposition ``M = R(phi) S`` of the plant's probed small-signal ``M``: the
    rotation nearest to ``M``, what ``R(theta_hat)`` must undo whatever the gain and
    anisotropy (docs/method.md). ``theta_hat_error_final_deg`` is
    ``wrap(theta_hat - (-phi))`` at the last frame, in [-180, 180).
    """
    m = record.true_matrix
    # only the last probe counts: one polar decomposition, not one per frame
    finite = np.flatnonzero(np.all(np.isfinite(m), axis=(1, 2))) if m is not None else ()
    if len(finite) == 0 or record.n_frames == 0:
        return {"true_rotation_correction_deg": None, "theta_hat_error_final_deg": None}
    target = float(wrap_angle(-polar_parts(m[finite[-1]])[0]))
    error = float(wrap_angle(float(record.theta_hat_rad[-1]) - target))
    return {
        "true_rotation_correction_deg": math.degrees(target),
        "theta_hat_error_final_deg": math.degrees(error),
    }


def _true_matrix_from_csv(rows: list[dict[str, str]]) -> np.ndarray:
    """The probed ``M`` per row, rebuilt as ``s R(phi)`` (its anisotropy is not kept)."""
    phi = np.radians(_column(rows, "true_rotation_deg"))
    scale = _column(rows, "true_scale")
    c, s = scale * np.cos(phi), scale * np.sin(phi)
    return np.stack([np.stack([c, -s], -1), np.stack([s, c], -1)], axis=1).reshape(-1, 2, 2)


def _column(rows: list[dict[str, str]], name: str) -> np.ndarray:
    return np.array([float(r[name]) if r.get(name) else np.nan for r in rows], dtype=np.float64)


def read_trial_record(csv_path: str | Path, spec: TrialSpec) -> TrialRecord:
    """A trial's per-frame CSV read back as a :class:`TrialRecord` (rows so far).

    For a trial run by another process or session (``--resume``); what the CSV does not
    hold (wall times; the motors and the true target in logs older than those columns)
    is NaN or zero, the true target then the detected one.
    """
    with Path(csv_path).open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    config = trial_config(spec)
    env = config.environment()
    camera, n = env.pinhole_camera, env.section.n_tendons

    def pair(x: str, y: str) -> np.ndarray:
        return np.stack([_column(rows, x), _column(rows, y)], axis=1).reshape(-1, 2)

    target = pair("target_x_px", "target_y_px")
    # Logs written before the true target was logged fall back to the detected one.
    has_truth = bool(rows) and "true_target_x_px" in rows[0]
    truth = pair("true_target_x_px", "true_target_y_px") if has_truth else target
    q = np.stack([_column(rows, f"q{i}_mm") for i in range(n)], axis=1).reshape(-1, n)
    return TrialRecord(
        config=config,
        env_name=_env_label(spec),
        alpha=1.0 if spec.effective_alpha is None else spec.effective_alpha,
        centre_px=camera.centre_px,
        t_s=_column(rows, "t_s"),
        target_px=target,
        distance_px=np.linalg.norm(target - camera.centre_px, axis=1),
        true_target_px=truth,
        theta_hat_rad=np.radians(_column(rows, "theta_hat_deg")),
        theta_meas_rad=np.radians(_column(rows, "theta_meas_deg")),
        flow_px=pair("flow_x_px", "flow_y_px"),
        flow_valid=_column(rows, "flow_valid") == 1.0,
        flow_quality=_column(rows, "flow_quality"),
        command_px=pair("cmd_x_px", "cmd_y_px"),
        q_setpoint_mm=q,
        q_motor_mm=np.stack([_column(rows, f"q{i}_motor_mm") for i in range(n)], axis=1).reshape(
            -1, n
        ),
        true_roll_rad=np.radians(_column(rows, "true_roll_deg")),
        held=_column(rows, "held") == 1.0,
        reason=tuple(r.get("reason", "") for r in rows),
        faults=tuple(r.get("faults", "") for r in rows),
        wall_s=0.0,
        stage_s={},
        scale_hat=_column(rows, "scale_hat"),
        anisotropy_hat=_column(rows, "anisotropy_hat"),
        true_matrix=_true_matrix_from_csv(rows),
        target_index=np.nan_to_num(_column(rows, "target_index")).astype(np.int64),
        image_size_px=(camera.width_px, camera.height_px),
    )


def saved_records(out: Path) -> dict[str, dict[str, Any]]:
    """The trial records saved in ``out/trials/*.json``, by trial id (damaged: left out)."""
    records: dict[str, dict[str, Any]] = {}
    for path in sorted((out / "trials").glob("*.json")):
        try:
            rec = json.loads(path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            continue  # a damaged record counts as missing: the trial is rerun
        if isinstance(rec, dict) and "id" in rec:
            records[str(rec["id"])] = rec
    return records


def write_summary(out_dir: str | Path, specs: Sequence[TrialSpec]) -> list[dict[str, Any]]:
    """Write ``summary.json`` and ``summary.md`` (atomically) from the saved trial records.

    Trials of ``specs`` that have no record yet are left out. Returns the records.
    """
    out = Path(out_dir)
    saved = saved_records(out)
    records = [saved[s.trial_id] for s in specs if s.trial_id in saved]
    public = [{k: v for k, v in r.items() if k != "config"} for r in records]
    atomic_write_json(out / "summary.json", {"trials": public})
    lines = ["# Trial summary", ""]
    lines.append(markdown_table(public, (*SUMMARY_COLUMNS, "interrupted")))
    missing = len(specs) - len(records)
    if missing:
        lines += ["", f"{missing} trial(s) not run yet (`continuum-servo reproduce --resume`)."]
    atomic_write_text(out / "summary.md", "\n".join(lines) + "\n")
    return records


def make_figures(
    out_dir: str | Path, specs: Sequence[TrialSpec], records: Mapping[str, TrialRecord]
) -> list[Path]:
    """Draw the study's figures; returns the PNG paths.

    Parameters
    ----------
    out_dir : path
    specs : sequence of TrialSpec
        The study's trials, in order.
    records : mapping of str to TrialRecord
        The in-memory records by trial id; a trial missing there is read from its CSV
        (:func:`read_trial_record`) if it has one.
    """
    out = Path(out_dir)
    series: list[TrialRecord] = []
    used: list[TrialSpec] = []
    for spec in specs:
        record = records.get(spec.trial_id)
        csv_path = out / "trials" / f"{spec.trial_id}.csv"
        if record is None and csv_path.is_file():
            record = read_trial_record(csv_path, spec)
        if record is not None and record.n_frames:
            series.append(record)
            used.append(spec)
    if not series:
        return []
    paths = [
        plot_distance(series, out / "fig_distance.png"),
        plot_theta_hat(series, out / "fig_theta_hat.png"),
    ]
    envs = {s.env for s in series}
    env = "one-bend" if "one-bend" in envs else series[0].env
    alphas = sorted(
        {s.alpha for s in series if s.env == env and s.estimator in ("iir", "none")},
        reverse=True,
    )
    pair = (1.0, 0.95) if {1.0, 0.95} <= set(alphas) else tuple(alphas[:2])
    path = plot_target_path(series, out / "fig_target_path.png", env=env, alphas=pair)
    if path is not None:
        paths.append(path)
    sequence = plot_sequence_paths(series, out / "fig_sequence_paths.png")
    if sequence is not None:
        paths.append(sequence)
    track = [s for s, spec in zip(series, used, strict=True) if spec.task == "track"]
    if track:
        paths.append(plot_tracking_error(track, out / "fig_tracking_error.png"))
    return paths
