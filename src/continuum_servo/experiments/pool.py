"""Trials in worker processes, and the study's signal handling.

:func:`run_pool` runs trial tasks in ``jobs`` spawned processes (one trial per core,
OpenCV single-threaded in each) and hands every event back to the caller as it arrives:
``("progress", id, n_frames)``, ``("done", id, result)``, ``("error", id, message)``.
Ctrl-C reaches the workers through the terminal; SIGTERM is forwarded to them; either
way the trials under way keep their rows and report themselves interrupted, and the
pool waits up to a minute for those reports.

The pool's signal handling (:func:`sigterm_raises`) is built on the project's one helper,
:func:`continuum_servo.signals.handling_signals`; a trial itself stops at a period
boundary on :func:`continuum_servo.signals.stop_on_signals`.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import queue
import signal
import time
from collections.abc import Callable, Sequence
from contextlib import AbstractContextManager
from typing import Any

from continuum_servo.experiments.specs import TrialSpec
from continuum_servo.signals import handling_signals

__all__ = ["Interrupted", "TrialTask", "run_pool", "sigterm_raises"]

TrialTask = Callable[[TrialSpec, Callable[[int], None]], tuple[dict[str, Any], Any]]
"""``task(spec, progress) -> (summary record, result)``: one trial, top-level (picklable)."""
Event = tuple[str, str, Any]


class Interrupted(Exception):
    """SIGTERM while the pool (or a sweep) waits, turned into an exception (as Ctrl-C is)."""


def _raise_interrupted(signum: int, frame: Any) -> None:
    raise Interrupted


def sigterm_raises() -> AbstractContextManager[bool]:
    """SIGTERM raises :class:`Interrupted` for the duration (Ctrl-C raises already)."""
    return handling_signals(_raise_interrupted, (signal.SIGTERM,))


def _worker(task: TrialTask, tasks: Any, results: Any) -> None:
    """Worker process: run trials from ``tasks`` until None arrives or a trial is interrupted."""
    import cv2

    cv2.setNumThreads(1)  # one trial per core; OpenCV's own threads would oversubscribe
    try:
        while (item := tasks.get()) is not None:
            spec = TrialSpec.model_validate(item)

            def progress(n: int, _id: str = spec.trial_id) -> None:
                results.put(("progress", _id, n))

            try:
                summary, result = task(spec, progress)
            except Exception as exc:  # report it; the other trials go on
                results.put(("error", spec.trial_id, f"{type(exc).__name__}: {exc}"))
                continue
            results.put(("done", spec.trial_id, (summary, result)))
            if summary["interrupted"]:
                return
    except KeyboardInterrupt:  # Ctrl-C while waiting for work: nothing to save
        return


def run_pool(
    todo: Sequence[TrialSpec], task: TrialTask, jobs: int, handle: Callable[[Event], None]
) -> tuple[bool, set[str]]:
    """Run ``task`` on every spec in ``jobs`` processes; ``handle`` each event.

    Returns
    -------
    (bool, set of str)
        Whether the run was interrupted (a signal, or a trial that reported it), and
        the ids of the trials that never reported.
    """
    ctx = mp.get_context("spawn")  # no fork: OpenCV's threads do not survive it safely
    tasks, results = ctx.Queue(), ctx.Queue()
    for spec in todo:
        tasks.put(spec.model_dump())
    for _ in range(jobs):
        tasks.put(None)
    procs = [
        ctx.Process(target=_worker, args=(task, tasks, results), daemon=True) for _ in range(jobs)
    ]
    for p in procs:
        p.start()
    pending = {s.trial_id for s in todo}
    interrupted = False

    def take(event: Event) -> None:
        nonlocal interrupted
        if event[0] != "progress":
            pending.discard(event[1])
        if event[0] == "done":
            interrupted = interrupted or bool(event[2][0]["interrupted"])
        handle(event)

    with sigterm_raises():
        try:
            while pending and any(p.is_alive() for p in procs):
                try:
                    take(results.get(timeout=0.2))
                except queue.Empty:
                    continue
        except (KeyboardInterrupt, Interrupted):
            interrupted = True
            for p in procs:  # Ctrl-C reached the workers already; SIGTERM did not
                if p.is_alive() and p.pid is not None:
                    os.kill(p.pid, signal.SIGTERM)
        # Collect what the workers still save (interrupted trials' records).
        deadline = time.monotonic() + 60.0
        while pending and time.monotonic() < deadline:
            try:
                take(results.get(timeout=0.2))
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    break
            except (KeyboardInterrupt, Interrupted):
                interrupted = True
    for p in procs:
        p.join(timeout=5.0)
        if p.is_alive():
            p.kill()
    return interrupted, pending
