"""Wall time of the full default reproduction (12 trials of 70 s at 30 fps = 25,200 frames).

Run: ``python benchmarks/bench_reproduce.py [--jobs N] [--seconds S]``. Target (issue 13):
at most 20 s wall on a 2-core machine with the default ``--jobs`` (all cores), scaled to
the frames actually run (so a shorter ``--seconds`` gives a comparable ratio). Prints:

- the wall time of ``continuum-servo reproduce`` as a user runs it (a fresh interpreter,
  imports, the worker pool, summaries, figures) and its frames per second;
- where it went: start-up (interpreter and imports, up to the study's first line),
  trials (net of summaries), summaries, figures, and the rest (the command's report);
- the slowest trial (its wall time and ms per frame against the others': a trial that
  diverges searches the whole frame for its lost marker on every frame);
- the ratio of the trials' wall time to ``frames x floor per frame / cores``, the
  floor being the cv2 calls of a frame replayed on a trial's own frames
  (``benchmarks/floor.py``, measured here in the same run, OpenCV single-threaded as in
  the study's workers);
- the CPU time of the whole command (its worker processes included) and its ratio to
  ``frames x floor`` in CPU time: on a shared machine, where other processes stretch
  the wall time, the comparable number.

``--out DIR`` keeps the reproduction's results there (default: a temporary folder).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent))

from continuum_servo.experiments.trial import TrialConfig, run_trial
from floor import capture_cv2_calls, replay_floor_s

TARGET_S = 20.0
TARGET_FRAMES = 25_200

# Runs the study as the CLI does and prints its phase times; the time before its first
# line is the start-up (the parent measures the whole process from outside).
_CHILD = """
import json, sys, time
phases = {"first_line": time.time()}
from continuum_servo.cli import main
from continuum_servo.experiments import study
phases["imported"] = time.time()
_run = study.run_study
def timed(*args, **kwargs):
    phases["study_start"] = time.time()
    result = _run(*args, **kwargs)
    phases.update(result.phase_s, frames=result.frames, study_end=time.time())
    return result
study.run_study = timed
try:
    main(sys.argv[1:])
except SystemExit:
    pass
print("PHASES " + json.dumps(phases))
"""


def floor_ms_per_frame(seconds: float = 10.0) -> tuple[float, float]:
    """The cv2 floor of one frame of the one-bend preset, single-threaded: (wall, CPU) ms."""
    cv2.setNumThreads(1)
    config = TrialConfig(env="one-bend", alpha=0.95, seconds=seconds, seed=0)
    with capture_cv2_calls() as log:
        rec = run_trial(config)
    wall = sum(replay_floor_s(log, repeats=5).values())
    cpu = sum(replay_floor_s(log, repeats=5, clock=time.process_time).values())
    return 1e3 * wall / rec.n_frames, 1e3 * cpu / rec.n_frames


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=None, help="worker processes (all cores)")
    parser.add_argument("--seconds", type=float, default=70.0, help="trial length, s")
    parser.add_argument("--out", default=None, help="keep the results here (default: none)")
    args = parser.parse_args()
    cores = os.cpu_count() or 1
    jobs = args.jobs or cores
    with tempfile.TemporaryDirectory() as tmp:
        out = args.out or str(Path(tmp) / "out")
        cmd = [sys.executable, "-c", _CHILD, "reproduce", "--out", out]
        cmd += ["--seconds", str(args.seconds), "--jobs", str(jobs), "--no-progress"]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        started = time.time()
        proc = subprocess.run(cmd, capture_output=True, text=True, check=False)
        ended = time.time()
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        per_trial = [
            json.loads(path.read_text(encoding="utf-8"))
            for path in sorted(Path(out, "trials").glob("*.json"))
        ]
    cpu = (after.ru_utime + after.ru_stime) - (before.ru_utime + before.ru_stime)
    wall = ended - started
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith("PHASES ")]
    if proc.returncode != 0 or not lines:
        sys.exit(f"reproduce failed ({proc.returncode}):\n{proc.stdout}\n{proc.stderr}")
    ph = json.loads(lines[-1][len("PHASES ") :])
    frames = int(ph["frames"])
    startup = ph["study_start"] - started
    rest = wall - startup - ph["trials"] - ph["summaries"] - ph["figures"]
    budget = TARGET_S * frames / TARGET_FRAMES
    floor, floor_cpu = floor_ms_per_frame()
    ideal = frames * floor / 1e3 / cores
    print(f"{frames} frames, jobs={jobs}, {cores} cores")
    print(
        f"wall time {wall:.1f} s, {frames / wall:.0f} frames/s; target {budget:.1f} s for "
        f"these frames: {wall / budget:.2f} x ({'met' if wall <= budget else 'NOT met'})"
    )
    print(
        f"  start-up {startup:.1f} s (interpreter {ph['first_line'] - started:.1f} s, "
        f"imports {ph['imported'] - ph['first_line']:.1f} s), trials "
        f"{ph['trials']:.1f} s, summaries {ph['summaries']:.1f} s, figures "
        f"{ph['figures']:.1f} s, rest {rest:.1f} s"
    )
    print(
        f"floor {floor:.2f} ms/frame (single-threaded cv2); frames x floor / cores = "
        f"{ideal:.1f} s; trials / that = {ph['trials'] / ideal:.2f}, wall / that = "
        f"{wall / ideal:.2f}"
    )
    if per_trial:  # the slowest trial (a diverged one searches the whole frame each frame)
        per_trial.sort(key=lambda t: -float(t["wall_s"]))
        slow, others = per_trial[0], per_trial[1:]
        rest_ms = [1e3 * float(t["wall_s"]) / max(int(t["frames"]), 1) for t in others]
        print(
            f"  slowest trial {slow['id']} ({slow['outcome']}): {float(slow['wall_s']):.1f} s, "
            f"{1e3 * float(slow['wall_s']) / max(int(slow['frames']), 1):.2f} ms/frame wall; "
            f"the others {min(rest_ms, default=0):.2f} to {max(rest_ms, default=0):.2f}"
        )
    print(
        f"CPU time {cpu:.1f} s (workers included), {1e3 * cpu / frames:.2f} ms per frame; "
        f"floor {floor_cpu:.2f} ms/frame in CPU time: CPU / (frames x floor) = "
        f"{cpu / (frames * floor_cpu / 1e3):.2f}"
    )


if __name__ == "__main__":
    main()
