"""Why a frame of the study costs more than a frame of ``bench_parallel.py``'s trial.

Run: ``python benchmarks/bench_study_frame.py [--rounds R] [--study-seconds S]``. In one
process (OpenCV single-threaded, as in the study's workers), CPU time per frame of:

- ``parallel``: ``bench_parallel.py``'s trial (one-bend, IIR alpha 0.95, 10 s, seed 0),
  :class:`~continuum_servo.experiments.trial.Trial` run without a log;
- ``70 s``: the same trial 70 s long, as the study's trials are (a longer trial keeps
  more periods, and its later frames see the converged loop);
- ``70 s, no probe``: the same without the 1 Hz probe of the plant's true ``M``
  (``truth_every_frames=0``), what the probes cost;
- ``70 s, study's log``: the same run as the study runs it,
  :func:`~continuum_servo.experiments.study.run_one_trial` (the per-frame CSV with the
  study's columns, motors and truth included, flushed each row; the summary JSON);

the four interleaved, ``R`` rounds, best of each; then the study's twelve trials
(``reproduce``'s grid: three presets x four alphas) ``S`` s each, without a log and as
the study runs them, once each. The differences are what each item costs a frame; the
rest of ``bench_reproduce.py``'s CPU per frame is the command's own (start-up, imports
in the parent and the workers, summaries and figures) and two trials side by side
(``bench_parallel.py``). CPU time, because other processes of a shared machine stretch
wall time more.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import cv2

from continuum_servo.experiments.specs import trial_config
from continuum_servo.experiments.study import StudyConfig, run_one_trial, trial_specs
from continuum_servo.experiments.trial import Trial, TrialConfig

PARALLEL = {"env": "one-bend", "alpha": 0.95, "seconds": 10.0, "seed": 0}


def _bare(config: TrialConfig) -> tuple[float, int]:
    """CPU seconds of a trial's periods without a log (set-up excluded), and its frames."""
    trial = Trial(config)
    start = time.process_time()
    record = trial.run()
    return time.process_time() - start, record.n_frames


def _study(spec, out: Path) -> tuple[float, int]:
    """CPU seconds of :func:`run_one_trial` (set-up, CSV, summary included), and frames."""
    start = time.process_time()
    _, record = run_one_trial(spec, out)
    return time.process_time() - start, record.n_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--seconds", type=float, default=70.0)
    parser.add_argument("--study-seconds", type=float, default=20.0)
    args = parser.parse_args()
    cv2.setNumThreads(1)
    out = Path(tempfile.mkdtemp(prefix="bench_study_frame_"))
    specs = trial_specs(StudyConfig())
    one_bend = next(s for s in specs if s.env == "one-bend" and s.alpha == 0.95)
    long_spec = one_bend.model_copy(update={"seconds": args.seconds})
    parallel = TrialConfig(**PARALLEL)
    long_config = parallel.model_copy(update={"seconds": args.seconds})  # long_spec's trial
    cases: dict[str, Callable[[], tuple[float, int]]] = {
        "parallel (10 s)": lambda: _bare(parallel),
        f"{args.seconds:g} s": lambda: _bare(long_config),
        f"{args.seconds:g} s, no probe": lambda: _bare(
            long_config.model_copy(update={"truth_every_frames": 0})
        ),
        f"{args.seconds:g} s, study's log": lambda: _study(long_spec, out),
    }
    _bare(parallel.model_copy(update={"seconds": 1.0}))  # imports and per-process caches
    best: dict[str, float] = {}
    for _ in range(args.rounds):
        for name, case in cases.items():
            cpu, n = case()
            best[name] = min(best.get(name, float("inf")), 1e3 * cpu / n)
    print(f"CPU ms per frame, best of {args.rounds} interleaved rounds:")
    base = best["parallel (10 s)"]
    for name, ms in best.items():
        print(f"  {name:<24s} {ms:6.3f}  ({ms - base:+.3f} against parallel)")
    bare_cpu = logged_cpu = 0.0
    frames = 0
    for spec in specs:
        short = spec.model_copy(update={"seconds": args.study_seconds})
        cpu, n = _bare(trial_config(short))
        bare_cpu += cpu
        frames += n
        logged_cpu += _study(short, out)[0]
    print(f"the study's {len(specs)} trials, {args.study_seconds:g} s each, {frames} frames:")
    print(f"  without a log {1e3 * bare_cpu / frames:6.3f}")
    print(f"  as the study  {1e3 * logged_cpu / frames:6.3f}  (log, set-up and summary)")


if __name__ == "__main__":
    main()
