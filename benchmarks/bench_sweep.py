"""Cost of a sweep trial and of the engines, against the 10 min target for 1,000 trials.

Run: ``python benchmarks/bench_sweep.py [N]``. Runs N (default 4) trials of 15 s of the
committed sweep's design (docs/robustness/robustness.toml) three ways: in this process
(wall and CPU time per trial), through the local executor with one worker, and through a
local Ray with one CPU. Prints the CPU seconds per trial, the wall time that 1,000
trials would take on 2 idle cores (CPU per trial x 1000 / 2), and each engine's wall
time over the in-process one. On a shared machine the wall times include the others'
load; the CPU time does not.
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

from continuum_servo.experiments.executor import LocalExecutor, RayExecutor
from continuum_servo.experiments.sweep import (
    SweepDesign,
    design_from_file,
    run_sweep_trial,
    sweep_trials,
)

DESIGN = Path(__file__).resolve().parents[1] / "docs" / "robustness" / "robustness.toml"


def main(n: int = 4) -> None:
    design = SweepDesign.model_validate(design_from_file(DESIGN))
    trials = sweep_trials(design)[:: max(1, len(sweep_trials(design)) // n)][:n]
    wall0, cpu0 = time.perf_counter(), time.process_time()
    for t in trials:
        run_sweep_trial(t)
    wall = time.perf_counter() - wall0
    cpu = (time.process_time() - cpu0) / n
    print(f"{n} trials of {design.seconds:g} s in process: {wall / n:.2f} s wall, ", end="")
    print(f"{cpu:.2f} s CPU each")
    print(f"1,000 trials on 2 idle cores: {1000 * cpu / 2 / 60:.1f} min (target 10 min)")
    for name, make in (("local", lambda: LocalExecutor(1)), ("ray", lambda: RayExecutor(1))):
        with make() as ex:
            start = time.perf_counter()
            done = list(ex.imap_unordered(run_sweep_trial, trials))
            took = time.perf_counter() - start
        assert all(d.error is None for d in done), [d.error for d in done]
        ratio = took / wall
        print(f"engine {name}, 1 worker: {took / n:.2f} s per trial, {ratio:.2f} x in process")


if __name__ == "__main__":
    main(int(sys.argv[1]) if len(sys.argv) > 1 else 4)
