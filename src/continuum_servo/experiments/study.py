"""The paper's study: environments x alpha (x estimators x seeds), logs, summary, figures.

Layout of an output folder (``continuum-servo reproduce`` or ``run``)::

    study.json            the study's configuration (to repeat or resume it)
    summary.json          {"trials": [...]} one record per trial (written atomically)
    summary.md            the same as a table
    trials/<id>.csv       per-frame signals (the simulated motors' positions included),
                          written and flushed row by row
    trials/<id>.json      the trial's record (atomically, at its end or interruption)
    fig_distance.png      pixel distance over time, one panel per env (paper's Fig. 5)
    fig_target_path.png   target path in the image, alpha 1 vs 0.95 in one-bend (Fig. 1)
    fig_theta_hat.png     theta_hat over time against the true correction

A trial stopped by Ctrl-C or SIGTERM keeps its rows so far and its record says
``"interrupted": true``; :func:`run_study` with ``resume=True`` reruns only the trials
whose record is missing or interrupted.
"""

from __future__ import annotations

import csv
import json
import math
import multiprocessing as mp
import os
import queue
import signal
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
from pydantic import Field, field_validator

from continuum_servo.config import FrozenModel, model_from_mapping
from continuum_servo.errors import InputError
from continuum_servo.experiments.outcome import classify_trial
from continuum_servo.experiments.plots import (
    TrialSeries,
    plot_distance,
    plot_target_path,
    plot_theta_hat,
)
from continuum_servo.geometry import wrap_angle
from continuum_servo.logs import (
    ESTIMATE_COLUMNS,
    TRUTH_COLUMNS,
    TrialCsvWriter,
    atomic_write_json,
    atomic_write_text,
    markdown_table,
    motor_columns,
    trial_csv_columns,
)
from continuum_servo.vision.patch import checked_target

if TYPE_CHECKING:
    from continuum_servo.export.rerun_view import RerunOptions

__all__ = [
    "PAPER_ALPHAS",
    "PAPER_ENVS",
    "StudyConfig",
    "TrialSpec",
    "load_study",
    "run_study",
    "trial_specs",
]

PAPER_ENVS = ("no-bend", "one-bend", "two-bend")
PAPER_ALPHAS = (1.0, 0.95, 0.75, 0.5)
EXTRA_ESTIMATORS = ("kalman", "broyden")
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
)
EXTRA_CSV_COLUMNS = (
    "held",
    "reason",
    "flow_valid",
    "flow_quality",
    "faults",
    "true_target_x_px",
    "true_target_y_px",
    *ESTIMATE_COLUMNS,
    *TRUTH_COLUMNS,
)


class TrialSpec(FrozenModel):
    """One trial of a study.

    ``estimator`` is ``iir`` (the paper's filter; alpha 1 is no correction),
    ``kalman`` (full Kalman filter with the model Jacobian), ``broyden`` (model-less
    Broyden Jacobian, no rotation estimate: the baseline), or one of the
    gain-compensating ``vector``, ``affine``, ``auto`` (:mod:`continuum_servo.correction`);
    ``estimator_params`` are the estimator's further parameters (``--estimator-param``).
    """

    env: str
    estimator: Literal["iir", "none", "kalman", "broyden", "vector", "affine", "auto"] = "iir"
    alpha: float = Field(0.95, ge=0.0, le=1.0)
    estimator_params: dict[str, Any] = Field(default_factory=dict)
    seed: int = Field(0, ge=0)
    seconds: float = Field(70.0, gt=0.0, le=3600.0)
    texture: str | None = None
    faults: str | None = None
    plant: Literal["effects", "physics"] | None = None
    target: str = "marker"

    @field_validator("target")
    @classmethod
    def _target_syntax(cls, v: str) -> str:
        return checked_target(v)

    @property
    def effective_alpha(self) -> float | None:
        """The IIR's alpha; 1 for ``none`` (the paper's no correction); None for the others."""
        return {"iir": self.alpha, "none": 1.0}.get(self.estimator)

    @property
    def trial_id(self) -> str:
        """File-name-safe identifier, e.g. ``one-bend_iir_a0.95_s0``."""
        env = Path(self.env).stem if self.env.endswith(".toml") else self.env
        alpha = f"_a{self.alpha:g}" if self.estimator == "iir" else ""
        return f"{env}_{self.estimator}{alpha}_s{self.seed}"


class StudyConfig(FrozenModel):
    """The study's grid: every env x alpha (IIR), plus each extra estimator per env, x seeds."""

    envs: tuple[str, ...] = PAPER_ENVS
    alphas: tuple[float, ...] = PAPER_ALPHAS
    estimators: tuple[Literal["kalman", "broyden", "vector", "affine", "auto"], ...] = ()
    estimator_params: dict[str, Any] = Field(default_factory=dict)
    seeds: int = Field(1, ge=1, le=1000)
    first_seed: int = Field(0, ge=0)
    seconds: float = Field(70.0, gt=0.0, le=3600.0)
    texture: str | None = None
    faults: str | None = None
    plant: Literal["effects", "physics"] | None = None
    target: str = "marker"

    @field_validator("target")
    @classmethod
    def _target_syntax(cls, v: str) -> str:
        return checked_target(v)

    @field_validator("alphas")
    @classmethod
    def _alphas_in_range(cls, v: tuple[float, ...]) -> tuple[float, ...]:
        bad = [a for a in v if not 0.0 <= a <= 1.0]
        if bad:
            raise ValueError(f"alpha must be in [0, 1], got {bad[0]}")
        return v


def trial_specs(cfg: StudyConfig) -> list[TrialSpec]:
    """All trials of a study, in a stable order (env, estimator, alpha, seed)."""
    common = {
        "seconds": cfg.seconds,
        "texture": cfg.texture,
        "faults": cfg.faults,
        "target": cfg.target,
        "plant": cfg.plant,
    }
    specs: list[TrialSpec] = []
    for env in cfg.envs:
        for seed in range(cfg.first_seed, cfg.first_seed + cfg.seeds):
            specs += [TrialSpec(env=env, alpha=a, seed=seed, **common) for a in cfg.alphas]
            specs += [
                TrialSpec(
                    env=env,
                    estimator=e,
                    alpha=1.0,
                    seed=seed,
                    estimator_params=cfg.estimator_params if e != "broyden" else {},
                    **common,
                )
                for e in cfg.estimators
            ]
    return specs


def load_study(out_dir: str | Path) -> StudyConfig:
    """The :class:`StudyConfig` saved in ``out_dir/study.json`` (for ``--resume``)."""
    path = Path(out_dir) / "study.json"
    if not path.is_file():
        raise InputError(f"--resume {out_dir}: no study.json there (not a results folder)")

    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as exc:
        raise InputError(f"{path}: unreadable: {exc}") from None
    return model_from_mapping(StudyConfig, data, str(path))


# --------------------------------------------------------------------------- one trial


def _trial_config(spec: TrialSpec) -> Any:
    """The :class:`~continuum_servo.experiments.trial.TrialConfig` of a spec."""
    from continuum_servo.experiments.trial import TrialConfig
    from continuum_servo.sim import load_environment

    env = load_environment(spec.env).with_plant(spec.plant)
    if spec.texture is not None:
        env = env.with_texture(spec.texture)
    if spec.faults is not None:
        from continuum_servo.sim import environment_with_faults, faults_from_spec

        env = environment_with_faults(env, faults_from_spec(spec.faults, env.faults))
    kw: dict[str, Any] = {
        "env": env,
        "seconds": spec.seconds,
        "seed": spec.seed,
        "target": spec.target,
    }
    if spec.estimator == "iir":
        kw.update(estimator="iir", alpha=spec.alpha, estimator_params=spec.estimator_params)
    elif spec.estimator in ("none", "kalman", "vector", "affine", "auto"):
        kw.update(estimator=spec.estimator, estimator_params=spec.estimator_params)
    else:
        kw.update(estimator="none", jacobian="broyden")
    return TrialConfig(**kw)


def _circular_std_deg(theta_rad: np.ndarray) -> float | None:
    th = theta_rad[np.isfinite(theta_rad)]
    if th.size == 0:
        return None
    mean = math.atan2(float(np.mean(np.sin(th))), float(np.mean(np.cos(th))))
    return math.degrees(float(np.std(wrap_angle(th - mean))))


def _column(rows: list[dict[str, str]], name: str) -> np.ndarray:
    return np.array([float(r[name]) if r.get(name) else np.nan for r in rows], dtype=np.float64)


def read_trial_series(
    csv_path: str | Path, spec: TrialSpec, centre_px: Sequence[float], size_px: tuple[int, int]
) -> TrialSeries:
    """Read a trial's per-frame CSV back into a :class:`TrialSeries` (rows so far)."""
    with Path(csv_path).open(newline="", encoding="utf-8") as fh:
        rows = list(csv.DictReader(fh))
    t = _column(rows, "t_s")
    # Verdicts and metrics from the true target (marker or patch point); logs written
    # before the true position was logged fall back to the detected one.
    prefix = "true_" if rows and "true_target_x_px" in rows[0] else ""
    target = np.stack(
        [_column(rows, f"{prefix}target_x_px"), _column(rows, f"{prefix}target_y_px")], axis=1
    )
    target = target.reshape(-1, 2)
    centre = np.asarray(centre_px, dtype=np.float64)
    return TrialSeries(
        env=Path(spec.env).stem if spec.env.endswith(".toml") else spec.env,
        estimator=spec.estimator,
        alpha=1.0 if spec.effective_alpha is None else spec.effective_alpha,
        seed=spec.seed,
        t_s=t,
        target_px=target,
        distance_px=np.hypot(target[:, 0] - centre[0], target[:, 1] - centre[1]),
        theta_hat_deg=_column(rows, "theta_hat_deg"),
        true_correction_deg=np.degrees(wrap_angle(-np.radians(_column(rows, "true_roll_deg")))),
        image_size_px=size_px,
        true_rotation_correction_deg=(
            -_column(rows, "true_rotation_deg") if rows and "true_rotation_deg" in rows[0] else None
        ),
    )


def _final_truth_fields(series: TrialSeries) -> dict[str, float | None]:
    """``true_rotation_correction_deg`` (last probe) and the signed final error against it.

    The correction an estimator should reach is minus the rotation of the polar
    decomposition ``M = R(phi) S`` of the plant's probed small-signal ``M``: the
    rotation nearest to ``M``, what ``R(theta_hat)`` must undo whatever the gain and
    anisotropy (docs/method.md). ``theta_hat_error_final_deg`` is
    ``wrap(theta_hat - (-phi))`` at the last frame, in [-180, 180).
    """
    truth = series.true_rotation_correction_deg
    finite = np.flatnonzero(np.isfinite(truth)) if truth is not None else np.zeros(0, int)
    if finite.size == 0 or series.theta_hat_deg.size == 0:
        return {"true_rotation_correction_deg": None, "theta_hat_error_final_deg": None}
    assert truth is not None
    target = float(wrap_angle(math.radians(float(truth[finite[-1]]))))
    error = float(wrap_angle(math.radians(float(series.theta_hat_deg[-1])) - target))
    return {
        "true_rotation_correction_deg": math.degrees(target),
        "theta_hat_error_final_deg": math.degrees(error),
    }


def trial_summary(
    spec: TrialSpec, series: TrialSeries, centre_px: Sequence[float], fps: float
) -> dict[str, Any]:
    """The summary record of one trial (fields of ``summary.json``) from its series."""
    out = classify_trial(series.t_s, series.target_px, centre_px)
    n = int(series.t_s.size)
    theta = np.radians(series.theta_hat_deg)
    last10 = series.t_s >= series.t_s[-1] - 10.0 if n else np.zeros(0, dtype=bool)
    return {
        "id": spec.trial_id,
        "env": series.env,
        "alpha": spec.effective_alpha,
        "estimator": spec.estimator,
        "seed": spec.seed,
        "seconds": n / fps,
        "frames": n,
        "converged": out.converged,
        "time_to_converge_s": out.time_to_converge_s,
        "outcome": out.outcome,
        "final_distance_px": out.final_distance_px,
        "theta_hat_final_deg": float(series.theta_hat_deg[-1]) if n else None,
        "true_correction_deg": float(series.true_correction_deg[-1]) if n else None,
        "theta_hat_std_last_10s_deg": _circular_std_deg(theta[last10]) if n else None,
        **_final_truth_fields(series),
        "csv": f"trials/{spec.trial_id}.csv",
    }


class _Interrupted(Exception):
    """SIGTERM inside a trial, turned into an exception so that the logs close cleanly."""


@contextmanager
def _sigterm_raises() -> Iterator[None]:
    def handler(signum: int, frame: Any) -> None:
        raise _Interrupted

    try:
        previous = signal.signal(signal.SIGTERM, handler)
    except ValueError:  # not the main thread: leave signals alone
        yield
        return
    try:
        yield
    finally:
        signal.signal(signal.SIGTERM, previous)


def run_one_trial(
    spec: TrialSpec,
    out_dir: str | Path,
    *,
    video: str | Path | None = None,
    record: str | Path | None = None,
    progress: Callable[[int], None] | None = None,
    rerun: RerunOptions | None = None,
) -> dict[str, Any]:
    """Run one trial, logging every frame to ``trials/<id>.csv`` as it goes.

    Ctrl-C and SIGTERM end the trial early: the rows so far stay on disk and the
    returned (and saved) record has ``"interrupted": true``. The record is computed
    from the CSV itself, so it describes exactly what was logged.

    Parameters
    ----------
    spec : TrialSpec
    out_dir : path
        Results folder (``trials/`` is created in it).
    video : path, optional
        Write the camera view with overlays to this ``.mp4``/``.avi``.
    record : path, optional
        Record frames, commands and timestamps into this folder
        (:class:`~continuum_servo.recording.Recorder`), for ``replay``.
    progress : callable, optional
        Called with the number of frames done since its last call.
    rerun : RerunOptions, optional
        Show every frame in Rerun (:mod:`continuum_servo.export.rerun_view`).

    Returns
    -------
    dict
        The trial's record (also saved as ``trials/<id>.json``).
    """
    from continuum_servo.experiments.trial import run_trial
    from continuum_servo.experiments.video import OverlayVideoWriter, draw_overlay

    out = Path(out_dir)
    (out / "trials").mkdir(parents=True, exist_ok=True)
    cfg = _trial_config(spec)
    env = cfg.environment()
    cam = env.pinhole_camera
    csv_path = out / "trials" / f"{spec.trial_id}.csv"
    motors = motor_columns(env.section.n_tendons)
    columns = trial_csv_columns(env.section.n_tendons, (*EXTRA_CSV_COLUMNS, *motors))
    vw = (
        None
        if video is None
        else OverlayVideoWriter(video, env.camera.fps, (cam.width_px, cam.height_px))
    )
    recorder = None
    if record is not None:
        from continuum_servo.recording import Recorder

        recorder = Recorder(
            record,
            n_tendons=env.section.n_tendons,
            meta={"source": "simulator", **spec.model_dump()},
        )
    view = None if rerun is None else rerun.open(start_unix_ns=time.time_ns(), name=spec.trial_id)
    pending = 0
    started = time.perf_counter()
    interrupted = False
    with TrialCsvWriter(csv_path, columns) as writer:

        def on_frame(k: int, frame: Any, motion: Any, output: Any, row: dict[str, Any]) -> None:
            nonlocal pending
            writer.write({c: row.get(c) for c in columns})
            if vw is not None:
                target = (row["target_x_px"], row["target_y_px"])
                vw.write(
                    draw_overlay(
                        frame,
                        centre_px=cam.centre_px,
                        target_px=None if row["target_x_px"] is None else target,
                        points_prev=motion.points_prev,
                        points_curr=motion.points_curr,
                        command_px=output.command_px,
                        theta_hat_rad=output.theta_hat_rad,
                        t_s=row["t_s"],
                    )
                )
            if recorder is not None and frame is not None:
                target = (
                    None if row["target_x_px"] is None else (row["target_x_px"], row["target_y_px"])
                )
                roll = row["true_roll_deg"]
                recorder.write_step(
                    row["t_s"],
                    frame,
                    output,
                    motion,
                    target,
                    true_roll_rad=None if roll is None else math.radians(roll),
                    q_motor_mm=[row[c] for c in motors],
                )
            if view is not None:
                from continuum_servo.export.rerun_view import sample_from_row

                n = env.section.n_tendons
                view.log(sample_from_row(row, n, frame, motion.points_curr))
            pending += 1
            if progress is not None and pending >= 30:
                progress(pending)
                pending = 0

        try:
            with _sigterm_raises():
                run_trial(cfg, on_frame=on_frame)
        except (KeyboardInterrupt, _Interrupted):
            interrupted = True
        finally:
            if vw is not None:
                vw.close()
            if recorder is not None:
                recorder.close()
            if view is not None:
                view.close()
    with _signals_ignored(interrupted):
        if progress is not None and pending:
            progress(pending)
        series = read_trial_series(csv_path, spec, cam.centre_px, (cam.width_px, cam.height_px))
        record = trial_summary(spec, series, cam.centre_px, env.camera.fps)
        record.update(
            interrupted=interrupted, wall_s=time.perf_counter() - started, config=spec.model_dump()
        )
        atomic_write_json(out / "trials" / f"{spec.trial_id}.json", record)
    return record


@contextmanager
def _signals_ignored(active: bool) -> Iterator[None]:
    """After a stop request, let the record be saved before a second Ctrl-C can land."""
    if not active:
        yield
        return
    try:
        saved = {s: signal.signal(s, signal.SIG_IGN) for s in (signal.SIGINT, signal.SIGTERM)}
    except ValueError:  # not the main thread
        yield
        return
    try:
        yield
    finally:
        for s, h in saved.items():
            signal.signal(s, h)


# --------------------------------------------------------------------------- the study


def _records_in(out: Path) -> dict[str, dict[str, Any]]:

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
    saved = _records_in(out)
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


def make_figures(out_dir: str | Path, specs: Sequence[TrialSpec]) -> list[Path]:
    """Draw the study's figures from the trials' CSV logs; returns the PNG paths."""
    from continuum_servo.sim import load_environment

    out = Path(out_dir)
    series: list[TrialSeries] = []
    for spec in specs:
        csv_path = out / "trials" / f"{spec.trial_id}.csv"
        if not csv_path.is_file():
            continue
        cam = load_environment(spec.env).pinhole_camera
        s = read_trial_series(csv_path, spec, cam.centre_px, (cam.width_px, cam.height_px))
        if s.t_s.size:
            series.append(s)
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
    return paths


def _video_path(video: str | Path | None, spec: TrialSpec, single: bool) -> Path | None:
    """The video file of a trial: ``video`` itself for one trial, ``<stem>_<id>.mp4`` else."""
    if video is None:
        return None
    v = Path(video)
    return v if single else v.with_name(f"{v.stem}_{spec.trial_id}{v.suffix}")


def _path_text(path: Path | None) -> str | None:
    return None if path is None else str(path)


def _worker(tasks: Any, results: Any, out_dir: str, video: str | None, single: bool) -> None:
    """Worker process: run trials from ``tasks`` until None arrives or a trial is interrupted."""
    import cv2

    cv2.setNumThreads(1)  # one trial per core; OpenCV's own threads would oversubscribe
    try:
        while (item := tasks.get()) is not None:
            spec = TrialSpec.model_validate(item)

            def progress(n: int, _id: str = spec.trial_id) -> None:
                results.put(("progress", _id, n))

            try:
                rec = run_one_trial(
                    spec, out_dir, video=_video_path(video, spec, single), progress=progress
                )
            except Exception as exc:  # report it; the other trials go on
                results.put(("error", spec.trial_id, f"{type(exc).__name__}: {exc}"))
                continue
            results.put(("done", spec.trial_id, rec))
            if rec["interrupted"]:
                return
    except KeyboardInterrupt:  # Ctrl-C while waiting for work: nothing to save
        return


def validate_specs(specs: Sequence[TrialSpec]) -> None:
    """Load every environment, texture and fault spec once, so bad input fails before any run.

    A patch target is also taken from each scene's first frame (a featureless patch or
    one outside the image fails here, naming ``--target``).
    """
    from continuum_servo.experiments.trial import check_target

    for spec in {(s.env, s.texture, s.faults, s.plant): s for s in specs}.values():
        _trial_config(spec)
    patches = {(s.env, s.texture, s.target, s.seed): s for s in specs if s.target != "marker"}
    for spec in patches.values():
        check_target(_trial_config(spec))


class StudyResult(FrozenModel):
    """What :func:`run_study` did."""

    records: list[dict[str, Any]]
    ran: list[str]
    skipped: list[str]
    errors: dict[str, str]
    interrupted: bool
    figures: list[str]
    wall_s: float
    frames: int


def run_study(
    cfg: StudyConfig,
    out_dir: str | Path,
    *,
    jobs: int | None = None,
    resume: bool = False,
    video: str | Path | None = None,
    record: str | Path | None = None,
    rerun: RerunOptions | None = None,
    show_progress: bool = True,
    specs: Sequence[TrialSpec] | None = None,
    executor: Any = None,
) -> StudyResult:
    """Run a study (or one trial) into ``out_dir``: logs, summary and figures.

    Parameters
    ----------
    cfg : StudyConfig
        Saved as ``study.json``; with ``resume`` the saved one is used instead.
    out_dir : path
    jobs : int, optional
        Parallel worker processes; default all cores. 1 runs in this process.
    resume : bool
        Rerun only the trials whose record is missing or interrupted.
    video : path, optional
        Camera view with overlays: this file for a single trial, else one
        ``<stem>_<trial id>.mp4`` per trial beside it.
    record : path, optional
        Record the frames of a single trial into this folder (``run --record``).
    rerun : RerunOptions, optional
        Show the frames of a single trial in Rerun (``run --rerun``, ``--rerun-save``).
    show_progress : bool
        A progress bar on the terminal (frames done over frames planned).
    specs : sequence of TrialSpec, optional
        Run these instead of :func:`trial_specs` of ``cfg`` (the ``run`` command).
    executor : Executor, optional
        Run the trials there (``reproduce --engine ray``,
        :mod:`continuum_servo.experiments.study_remote`) instead of the process pool.

    Returns
    -------
    StudyResult
        Ctrl-C or SIGTERM stop it early with ``interrupted=True``: the trials under way
        keep their rows and are marked interrupted; the summary is written either way.
    """
    out = Path(out_dir)
    if resume:
        cfg = load_study(out)
    specs = list(specs) if specs is not None else trial_specs(cfg)
    validate_specs(specs)
    out.mkdir(parents=True, exist_ok=True)
    (out / "trials").mkdir(exist_ok=True)
    if not resume:
        atomic_write_json(out / "study.json", cfg.model_dump(mode="json"))
    done = _records_in(out) if resume else {}
    todo = [s for s in specs if s.trial_id not in done or done[s.trial_id].get("interrupted")]
    skipped = [s.trial_id for s in specs if s not in todo]
    if record is not None and len(specs) != 1:
        raise InputError("--record: recording needs a single trial (use the 'run' command)")
    if rerun is not None and len(specs) != 1:
        raise InputError("--rerun: the live view needs a single trial (use the 'run' command)")
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(todo) or 1))
    if record is not None or rerun is not None:
        jobs = 1
    fps = 30.0
    total_frames = sum(round(s.seconds * fps) for s in todo)
    started = time.perf_counter()
    errors: dict[str, str] = {}
    ran: list[str] = []
    interrupted = False
    frames = 0
    with _progress(show_progress, total_frames, len(todo)) as advance:
        if executor is not None:
            from continuum_servo.experiments.study_remote import run_trials_on

            def on_record(rec: dict[str, Any]) -> None:
                nonlocal frames
                ran.append(str(rec["id"]))
                frames += int(rec["frames"])
                write_summary(out, specs)

            videos = [_path_text(_video_path(video, s, len(specs) == 1)) for s in todo]
            interrupted = run_trials_on(executor, todo, out, videos, advance, on_record, errors)
        elif jobs == 1:
            single = len(specs) == 1
            for spec in todo:
                try:
                    rec = run_one_trial(
                        spec,
                        out,
                        video=_video_path(video, spec, single),
                        record=record,
                        progress=advance,
                        rerun=rerun,
                    )
                except KeyboardInterrupt:
                    interrupted = True
                    break
                ran.append(spec.trial_id)
                frames += int(rec["frames"])
                write_summary(out, specs)
                if rec["interrupted"]:
                    interrupted = True
                    break
        else:
            interrupted, frames = _run_pool(
                todo, out, jobs, video, len(specs) == 1, advance, ran, errors, specs
            )
    records = write_summary(out, specs)
    figures = [] if interrupted else [str(p) for p in make_figures(out, specs)]
    return StudyResult(
        records=records,
        ran=ran,
        skipped=skipped,
        errors=errors,
        interrupted=interrupted,
        figures=figures,
        wall_s=time.perf_counter() - started,
        frames=frames,
    )


def _run_pool(
    todo: Sequence[TrialSpec],
    out: Path,
    jobs: int,
    video: str | Path | None,
    single: bool,
    advance: Callable[[int], None],
    ran: list[str],
    errors: dict[str, str],
    specs: Sequence[TrialSpec],
) -> tuple[bool, int]:
    ctx = mp.get_context("spawn")  # no fork: OpenCV's threads do not survive it safely
    tasks, results = ctx.Queue(), ctx.Queue()
    for spec in todo:
        tasks.put(spec.model_dump())
    for _ in range(jobs):
        tasks.put(None)
    procs = [
        ctx.Process(
            target=_worker,
            args=(tasks, results, str(out), None if video is None else str(video), single),
            daemon=True,
        )
        for _ in range(jobs)
    ]
    for p in procs:
        p.start()
    pending = {s.trial_id for s in todo}
    interrupted = False
    frames = 0

    def handle(kind: str, trial_id: str, payload: Any) -> None:
        nonlocal interrupted, frames
        if kind == "progress":
            advance(int(payload))
            return
        pending.discard(trial_id)
        if kind == "error":
            errors[trial_id] = str(payload)
            return
        ran.append(trial_id)
        frames += int(payload["frames"])
        interrupted = interrupted or bool(payload["interrupted"])
        write_summary(out, specs)

    with _sigterm_raises():
        try:
            while pending and any(p.is_alive() for p in procs):
                try:
                    handle(*results.get(timeout=0.2))
                except queue.Empty:
                    continue
        except (KeyboardInterrupt, _Interrupted):
            interrupted = True
            for p in procs:  # Ctrl-C reached the workers already; SIGTERM did not
                if p.is_alive() and p.pid is not None:
                    os.kill(p.pid, signal.SIGTERM)
        # Collect what the workers still save (interrupted trials' records).
        deadline = time.monotonic() + 60.0
        while pending and time.monotonic() < deadline:
            try:
                handle(*results.get(timeout=0.2))
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    break
            except (KeyboardInterrupt, _Interrupted):
                interrupted = True
    for p in procs:
        p.join(timeout=5.0)
        if p.is_alive():
            p.kill()
    for trial_id in pending:
        errors.setdefault(trial_id, "worker ended without a record")
    return interrupted, frames


@contextmanager
def _progress(show: bool, total_frames: int, n_trials: int) -> Iterator[Callable[[int], None]]:
    """A rich progress bar over frames; yields ``advance(n_frames)``."""
    if not show:
        yield lambda n: None
        return
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    with Progress(
        TextColumn(f"{n_trials} trial(s)"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("frames"),
        TimeElapsedColumn(),
        TimeRemainingColumn(),
        transient=False,
    ) as bar:
        task = bar.add_task("frames", total=total_frames)
        yield lambda n: bar.advance(task, n)
