"""Cost of a sweep trial and of the engines, against the 10 min target for 1,000 trials.

Run: ``python benchmarks/bench_sweep.py [N]``. Runs N (default 4) trials of 15 s of the
committed sweep's design (docs/robustness/robustness.toml, its estimator variants in
turn) three ways:

- in this process, OpenCV single-threaded as in the workers: the CPU seconds per trial,
  and the wall time that 1,000 trials would take on 2 idle cores (CPU per trial x 1000 /
  2: a projection from CPU time; before session 6 this ran with OpenCV's own threads,
  whose CPU, 3.26 s a trial against 1.55 in the worker at 03:42 UTC, made the projection
  twice too long);
- through the local executor with one worker, twice on the same executor: the first call
  starts the worker (spawn, imports, per-process caches), the second reuses it; the
  worker's CPU time (psutil) per trial in each call gives the start-up cost that reuse
  saves;
- through a local Ray with one CPU (wall time over the in-process one).

On a shared machine the wall times include the others' load; the CPU times do not
fully either (a loaded machine's caches stretch them by 10 % and more). Measured
figures, and what each speed-up of a sweep trial saved: docs/robustness.md ("Wall
time"); ``benchmarks/bit_identity.py --committed`` checks that the rows stay the
committed ones.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2
import psutil

from continuum_servo.experiments.executor import LocalExecutor, RayExecutor
from continuum_servo.experiments.sweep import (
    SweepDesign,
    design_from_file,
    run_sweep_trial,
    sweep_trials,
)

DESIGN = Path(__file__).resolve().parents[1] / "docs" / "robustness" / "robustness.toml"


def _worker_cpu(ex: LocalExecutor) -> float:
    """CPU seconds (user + system) of the executor's live workers."""
    total = 0.0
    for pid in ex.worker_pids:
        try:
            t = psutil.Process(pid).cpu_times()
        except psutil.Error:
            continue
        total += t.user + t.system
    return total


def main(n: int = 4) -> None:
    cv2.setNumThreads(1)  # as in the workers (executor._pipe_worker)
    design = SweepDesign.model_validate(design_from_file(DESIGN))
    every = sweep_trials(design)
    trials = every[:: max(1, len(every) // n)][:n]
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for t in trials:
        run_sweep_trial(t)
    wall = time.perf_counter() - wall0
    cpu = (time.process_time() - cpu0) / n
    print(f"{n} trials of {design.seconds:g} s in process: {wall / n:.2f} s wall, ", end="")
    print(f"{cpu:.2f} s CPU each")
    print(f"1,000 trials on 2 idle cores (projected from CPU): {1000 * cpu / 2 / 60:.1f} min")
    with LocalExecutor(1) as ex:
        for call in ("first call (starts the worker)", "second call (reuses it)"):
            start, before = time.perf_counter(), _worker_cpu(ex)
            done = list(ex.imap_unordered(run_sweep_trial, trials))
            took, used = time.perf_counter() - start, _worker_cpu(ex) - before
            assert all(d.error is None for d in done), [d.error for d in done]
            print(f"engine local, {call}: {used / n:.2f} s worker CPU per trial, ", end="")
            print(f"{took / n:.2f} s wall, {took / wall:.2f} x in process")
    with RayExecutor(1) as ex:
        start = time.perf_counter()
        done = list(ex.imap_unordered(run_sweep_trial, trials))
        took = time.perf_counter() - start
    assert all(d.error is None for d in done), [d.error for d in done]
    print(f"engine ray, 1 CPU: {took / n:.2f} s per trial, {took / wall:.2f} x in process")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 4)
