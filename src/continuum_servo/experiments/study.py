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

import functools
import os
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

from pydantic import Field

from continuum_servo.config import FrozenModel
from continuum_servo.errors import InputError
from continuum_servo.experiments.plots import import_matplotlib
from continuum_servo.experiments.pool import run_pool
from continuum_servo.experiments.specs import (
    PAPER_ALPHAS,
    PAPER_ENVS,
    StudyConfig,
    TrialSpec,
    load_study,
    trial_config,
    trial_specs,
    validate_specs,
)
from continuum_servo.experiments.summary import (
    make_figures,
    saved_records,
    trial_summary,
    write_summary,
)
from continuum_servo.experiments.trial import Trial, TrialRecord
from continuum_servo.logs import (
    ESTIMATE_COLUMNS,
    TRUTH_COLUMNS,
    TrialCsvWriter,
    atomic_write_json,
    motor_columns,
    step_row,
    trial_csv_columns,
)
from continuum_servo.signals import stop_on_signals

if TYPE_CHECKING:
    from continuum_servo.export.rerun_view import RerunOptions

__all__ = [
    "PAPER_ALPHAS",
    "PAPER_ENVS",
    "StudyConfig",
    "StudyResult",
    "TrialSpec",
    "load_study",
    "run_one_trial",
    "run_study",
    "trial_specs",
]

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


def run_one_trial(
    spec: TrialSpec,
    out_dir: str | Path,
    *,
    video: str | Path | None = None,
    record: str | Path | None = None,
    progress: Callable[[int], None] | None = None,
    rerun: RerunOptions | None = None,
) -> tuple[dict[str, Any], TrialRecord]:
    """Run one trial, logging every frame to ``trials/<id>.csv`` as it goes.

    Ctrl-C and SIGTERM end the trial early, at the end of the period under way (the
    signal only sets a flag the trial asks after each period): the rows so far stay on
    disk and the returned (and saved) summary has ``"interrupted": true``. The summary
    is computed from the in-memory :class:`~continuum_servo.experiments.trial.TrialRecord`
    of the periods that ran, the same periods the CSV holds. A further signal while the
    summary is saved only sets the flag again.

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
    (dict, TrialRecord)
        The trial's summary record (also saved as ``trials/<id>.json``) and its record.
    """
    from continuum_servo.experiments.video import OverlayVideoWriter, draw_overlay
    from continuum_servo.recording import Recorder

    out = Path(out_dir)
    (out / "trials").mkdir(parents=True, exist_ok=True)
    trial = Trial(trial_config(spec))
    env, cam = trial.env, trial.env.pinhole_camera
    n = env.section.n_tendons
    columns = trial_csv_columns(n, (*EXTRA_CSV_COLUMNS, *motor_columns(n)))
    vw = (
        None
        if video is None
        else OverlayVideoWriter(video, env.camera.fps, (cam.width_px, cam.height_px))
    )
    recorder = (
        None
        if record is None
        else Recorder(
            record,
            n_tendons=env.section.n_tendons,
            meta={"source": "simulator", **spec.model_dump()},
        )
    )
    view = None if rerun is None else rerun.open(start_unix_ns=time.time_ns(), name=spec.trial_id)
    pending = 0
    started = time.perf_counter()
    csv_path = out / "trials" / f"{spec.trial_id}.csv"
    with stop_on_signals() as stopped, TrialCsvWriter(csv_path, columns) as writer:

        def on_frame(step: Any, truth: Any) -> None:
            nonlocal pending
            row = step_row(step, truth)
            writer.write({c: row.get(c) for c in columns})
            if vw is not None:
                vw.write(
                    draw_overlay(
                        trial.frame_of(step),
                        centre_px=cam.centre_px,
                        target_px=step.target_px,
                        points_prev=step.motion.points_prev,
                        points_curr=step.motion.points_curr,
                        command_px=step.command_px,
                        theta_hat_rad=step.theta_hat_rad,
                        t_s=step.t_s,
                    )
                )
            if recorder is not None:
                recorder.write_step(step, truth)
            if view is not None:
                from continuum_servo.export.rerun_view import sample_from_step

                view.log(sample_from_step(step, frame=trial.frame_of(step), truth=truth))
            pending += 1
            if progress is not None and pending >= 30:
                progress(pending)
                pending = 0

        try:
            trial.run(on_frame, stop=stopped)
        finally:
            if vw is not None:
                vw.close()
            if recorder is not None:
                recorder.close()
            if view is not None:
                view.close()
        writer.close()  # the CSV complete on disk before its summary is
        interrupted = stopped()
        if progress is not None and pending:
            progress(pending)
        result = trial.record()
        summary = trial_summary(spec, result, env.camera.fps)
        summary.update(
            interrupted=interrupted, wall_s=time.perf_counter() - started, config=spec.model_dump()
        )
        atomic_write_json(out / "trials" / f"{spec.trial_id}.json", summary)
    return summary, result


def _pool_task(
    spec: TrialSpec,
    progress: Callable[[int], None],
    *,
    out_dir: str,
    video: str | None,
    single: bool,
) -> tuple[dict[str, Any], TrialRecord]:
    """One trial in a worker process (a top-level function, so that it pickles)."""
    return run_one_trial(spec, out_dir, video=_video_path(video, spec, single), progress=progress)


def _video_path(video: str | Path | None, spec: TrialSpec, single: bool) -> Path | None:
    """The video file of a trial: ``video`` itself for one trial, ``<stem>_<id>.mp4`` else."""
    if video is None:
        return None
    v = Path(video)
    return v if single else v.with_name(f"{v.stem}_{spec.trial_id}{v.suffix}")


def _path_text(path: Path | None) -> str | None:
    return None if path is None else str(path)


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
    phase_s: dict[str, float] = Field(default_factory=dict)
    """Where ``wall_s`` went: ``trials`` (the trials, net of summaries), ``summaries``
    (the summary rewritten after every trial and at the end), ``figures``."""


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
    figures: bool = True,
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
    figures : bool
        Draw the figures at the end (``--no-figures``: False). Without them matplotlib is
        never imported; the logs and summaries are the same either way.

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
    done = saved_records(out) if resume else {}
    todo = [s for s in specs if s.trial_id not in done or done[s.trial_id].get("interrupted")]
    skipped = [s.trial_id for s in specs if s not in todo]
    if record is not None and len(specs) != 1:
        raise InputError("recording needs a single trial (use the 'run' command)", field="record")
    if rerun is not None and len(specs) != 1:
        raise InputError(
            "the live view needs a single trial (use the 'run' command)", field="rerun"
        )
    jobs = max(1, min(jobs or os.cpu_count() or 1, len(todo) or 1))
    if record is not None or rerun is not None:
        jobs = 1
    fps = 30.0
    total_frames = sum(round(s.seconds * fps) for s in todo)
    started = time.perf_counter()
    errors: dict[str, str] = {}
    ran: list[str] = []
    interrupted = False
    results: dict[str, TrialRecord] = {}
    single = len(specs) == 1

    frames = 0
    summaries_s = 0.0
    prefetch = _Prefetch(import_matplotlib)

    def summarize() -> list[dict[str, Any]]:
        nonlocal summaries_s
        t0 = time.perf_counter()
        records = write_summary(out, specs)
        summaries_s += time.perf_counter() - t0
        return records

    def finished(trial_id: str, summary: dict[str, Any], result: TrialRecord | None) -> None:
        nonlocal frames
        ran.append(trial_id)
        frames += int(summary["frames"])
        if result is not None:  # a remote trial's record stays there: its CSV is read
            results[trial_id] = result
        summarize()

    with _progress(show_progress, total_frames, len(todo)) as advance:
        if executor is not None:
            from continuum_servo.experiments.study_remote import run_trials_on

            def on_record(rec: dict[str, Any]) -> None:
                finished(str(rec["id"]), rec, None)

            videos = [_path_text(_video_path(video, s, single)) for s in todo]
            interrupted = run_trials_on(executor, todo, out, videos, advance, on_record, errors)
        elif jobs == 1:
            for spec in todo:
                try:
                    summary, result = run_one_trial(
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
                finished(spec.trial_id, summary, result)
                if summary["interrupted"]:
                    interrupted = True
                    break
        else:

            def handle(event: tuple[str, str, Any]) -> None:
                kind, trial_id, payload = event
                if kind == "progress":
                    advance(int(payload))
                    return
                if kind == "error":
                    errors[trial_id] = str(payload)
                else:
                    finished(trial_id, *payload)
                if figures and len(todo) - len(ran) - len(errors) < jobs:  # a core idles now
                    prefetch.start_once()

            task = functools.partial(
                _pool_task,
                out_dir=str(out),
                video=None if video is None else str(video),
                single=single,
            )
            interrupted, silent = run_pool(todo, task, jobs, handle)
            for trial_id in silent:
                errors.setdefault(trial_id, "worker ended without a record")
    trials_end, summaries_during_trials_s = time.perf_counter(), summaries_s
    records = summarize()
    figures_start = time.perf_counter()
    prefetch.join()
    drawn = [] if interrupted or not figures else make_figures(out, specs, results)
    end = time.perf_counter()
    return StudyResult(
        records=records,
        ran=ran,
        skipped=skipped,
        errors=errors,
        interrupted=interrupted,
        figures=[str(p) for p in drawn],
        wall_s=end - started,
        frames=frames,
        phase_s={
            "trials": trials_end - started - summaries_during_trials_s,
            "summaries": summaries_s,
            "figures": end - figures_start,
        },
    )


class _Prefetch:
    """``fn`` run once in a thread (the figures' imports while a core is idle); joinable."""

    def __init__(self, fn: Callable[[], None]) -> None:
        self._thread = threading.Thread(target=fn, name="prefetch", daemon=True)

    def start_once(self) -> None:
        """Start ``fn`` unless it has started."""
        if self._thread.ident is None:
            self._thread.start()

    def join(self) -> None:
        """Wait for ``fn`` if it started."""
        if self._thread.ident is not None:
            self._thread.join()


@contextmanager
def _progress(show: bool, total_frames: int, n_trials: int) -> Iterator[Callable[[int], None]]:
    """A rich progress bar over frames; yields ``advance(n_frames)``.

    Redrawn twice a second: at rich's default ten a second, drawing it in a terminal took
    1.9 % of a core (0.5 % at two), CPU that the trials beside it on a 2-core machine share.
    """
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
        refresh_per_second=2,
    ) as bar:
        task = bar.add_task("frames", total=total_frames)
        yield lambda n: bar.advance(task, n)
