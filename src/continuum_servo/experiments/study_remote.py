"""The study's trials on an :class:`~continuum_servo.experiments.executor.Executor`.

``reproduce --engine ray`` runs each trial as a remote task: the task runs
:func:`~continuum_servo.experiments.study.run_one_trial` (its per-frame CSV and record go
into the results folder, which on a cluster must be shared) and returns the record;
the driver writes the summary. A trial stopped by Ctrl-C leaves its rows but no record,
so ``--resume`` runs it again.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from continuum_servo.experiments.executor import Executor

__all__ = ["run_trials_on"]


def _remote_trial(job: tuple[dict[str, Any], str, str | None]) -> dict[str, Any]:
    """One study trial in a worker: ``(spec fields, out_dir, video path)`` -> its record."""
    from continuum_servo.experiments.study import TrialSpec, run_one_trial

    spec, out_dir, video = job
    summary, _ = run_one_trial(TrialSpec.model_validate(spec), out_dir, video=video)
    return summary


def run_trials_on(
    executor: Executor,
    todo: Sequence[Any],
    out: Path,
    videos: Sequence[str | None],
    advance: Callable[[int], None],
    on_record: Callable[[dict[str, Any]], None],
    errors: dict[str, str],
) -> bool:
    """Run ``todo`` (TrialSpecs) on ``executor``; True if Ctrl-C stopped it.

    ``on_record`` gets each finished trial's record; ``errors`` the trials that failed.
    """
    jobs = [(s.model_dump(), str(out), v) for s, v in zip(todo, videos, strict=True)]
    results = executor.imap_unordered(_remote_trial, jobs)
    try:
        for item in results:
            spec = todo[item.index]
            advance(round(spec.seconds * 30.0))
            if item.error is not None:
                errors[spec.trial_id] = item.error
            else:
                on_record(item.value)
    except KeyboardInterrupt:
        return True
    finally:
        results.close()
    return False
