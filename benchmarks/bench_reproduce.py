"""Wall time of the full default reproduction (12 trials of 70 s at 30 fps = 25,200 frames).

Run: ``python benchmarks/bench_reproduce.py [--jobs N] [--seconds S]``. Target (issue 5):
under 60 s wall on a 2-core machine with the default ``--jobs`` (all cores). Prints the
frames per second, the wall time, and the ratio to the 60 s target scaled to the frames
actually run (so a shorter ``--seconds`` gives a comparable ratio).
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time

from continuum_servo.experiments.study import StudyConfig, run_study, trial_specs

TARGET_S = 60.0
TARGET_FRAMES = 25_200


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (all cores)")
    parser.add_argument("--seconds", type=float, default=70.0, help="trial length, s")
    args = parser.parse_args()
    cfg = StudyConfig(seconds=args.seconds)
    n_trials = len(trial_specs(cfg))
    with tempfile.TemporaryDirectory() as out:
        started = time.perf_counter()
        result = run_study(cfg, out, jobs=args.jobs, show_progress=False)
        wall = time.perf_counter() - started
    budget = TARGET_S * result.frames / TARGET_FRAMES
    print(
        f"{n_trials} trials, {result.frames} frames, jobs={args.jobs or os.cpu_count()}, "
        f"{os.cpu_count()} cores"
    )
    print(f"wall time {wall:.1f} s (incl. figures), {result.frames / wall:.0f} frames/s")
    print(
        f"ratio to target: {wall / budget:.2f} x ({budget:.1f} s for these frames; "
        f"{'met' if wall <= budget else 'NOT met'})"
    )
    if result.errors:
        print(f"errors: {result.errors}")


if __name__ == "__main__":
    main()
