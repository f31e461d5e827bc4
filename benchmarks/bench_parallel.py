"""What running trials side by side costs a frame: one process alone against N at once.

Run: ``python benchmarks/bench_parallel.py [N]`` (default: all cores). The study runs one
trial per core; last session's quiet measurement had its frames cost about 1.2 times
what a single process's frames cost. This separates the code from the machine: each of
``N`` spawned processes (OpenCV single-threaded, as in the study's workers), started
together at a barrier, runs the same closed-loop trial (one-bend, 10 s) and then replays
its own frames' cv2 floor (``benchmarks/floor.py``: the warp, the LK calls, the marker
detection), and reports CPU time per frame of both. The same is done by one process
alone. Prints, per frame:

- the trial's CPU time, alone and side by side, and their ratio;
- the cv2 floor's CPU time (the same calls on the same inputs, no Python between
  them), alone and side by side, and their ratio.

If the floor slows down as much as the trial, the cause is the machine (cores sharing
execution units or cache, memory bandwidth, clock), not the trial's Python or its data.
CPU time is used because other processes of a shared machine inflate wall time.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import sys
import time
from pathlib import Path
from typing import Any

sys.path.insert(0, str(Path(__file__).resolve().parent))

CONFIG = {"env": "one-bend", "alpha": 0.95, "seconds": 10.0, "seed": 0}


def _worker(barrier: Any, results: Any) -> None:
    """One process: a timed trial, then the replay of its floor, both after the barrier."""
    import cv2

    cv2.setNumThreads(1)
    from continuum_servo.experiments.trial import Trial, TrialConfig, run_trial
    from floor import capture_cv2_calls, replay_floor_s

    config = TrialConfig(**CONFIG)
    with capture_cv2_calls() as log:
        run_trial(config)  # also warms imports and the per-process caches
    trial = Trial(config)
    barrier.wait()
    start = time.process_time()
    record = trial.run()
    frame_cpu = time.process_time() - start
    barrier.wait()
    floor = replay_floor_s(log, repeats=3, clock=time.process_time)
    n = record.n_frames
    results.put((1e3 * frame_cpu / n, 1e3 * sum(floor.values()) / n))


def measure(n_procs: int) -> tuple[float, float]:
    """Mean CPU ms per frame of the trial and of its floor over ``n_procs`` processes."""
    ctx = mp.get_context("spawn")
    barrier, results = ctx.Barrier(n_procs), ctx.Queue()
    procs = [ctx.Process(target=_worker, args=(barrier, results)) for _ in range(n_procs)]
    for p in procs:
        p.start()
    got = [results.get(timeout=600) for _ in procs]
    for p in procs:
        p.join()
    return sum(g[0] for g in got) / n_procs, sum(g[1] for g in got) / n_procs


def main() -> None:
    n = int(sys.argv[1]) if len(sys.argv) > 1 else os.cpu_count() or 1
    frame_1, floor_1 = measure(1)
    frame_n, floor_n = measure(n)
    print(f"one-bend 10 s trial, CPU ms per frame (OpenCV single-threaded), {n} side by side:")
    print(f"  trial: alone {frame_1:5.2f}, side by side {frame_n:5.2f}: {frame_n / frame_1:4.2f} x")
    print(f"  floor: alone {floor_1:5.2f}, side by side {floor_n:5.2f}: {floor_n / floor_1:4.2f} x")
    print(f"  trial / floor: alone {frame_1 / floor_1:4.2f}, side by side {frame_n / floor_n:4.2f}")


if __name__ == "__main__":
    main()
