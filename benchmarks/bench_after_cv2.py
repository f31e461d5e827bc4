"""What a frame's Python costs right after an OpenCV call, against the same code warm.

Run: ``python benchmarks/bench_after_cv2.py``. The floor of ``bench_trial.py`` replays a
frame's cv2 calls back to back; in a trial, Python runs between them. This measures
why that Python costs more in a trial than in a micro-benchmark: a fixed pure-Python
workload (a loop of float arithmetic, no NumPy, no allocation) is timed in CPU time
(``time.thread_time``) right after each of the frame's big cv2 calls, made on a
rendered one-bend frame with the trial's tracker configuration, and then run again at
once (warm). Prints, per call, the cold and warm cost of the workload and their
difference, the refill of what the call evicted from the caches and branch predictors.
OpenCV runs single-threaded, as in the study's and the sweep's workers.

A difference that stays when a NumPy call is made between the cv2 call and the workload
(the last line) rules out a CPU state that a NumPy kernel would reset (dirty upper
vector registers): what is left is the memory the call went through.
"""

from __future__ import annotations

import time
from collections.abc import Callable

import cv2
import numpy as np

from continuum_servo.loop import LoopConfig
from continuum_servo.sim import SimulatedCatheter, load_environment
from continuum_servo.vision import make_marker_detector

REPEATS = 300


def _workload() -> float:
    """About 10 us of interpreter work on a warm core: float arithmetic in a loop."""
    s = 0.0
    for i in range(200):
        s += i * 0.5
    return s


def _cold_and_warm_us(call: Callable[[], object], between: Callable[[], object] | None = None):
    """Mean CPU time of the workload right after ``call()`` and again at once, us."""
    clock = time.thread_time
    cold = warm = 0.0
    for _ in range(REPEATS):
        call()
        if between is not None:
            between()
        t0 = clock()
        _workload()
        t1 = clock()
        _workload()
        t2 = clock()
        cold += t1 - t0
        warm += t2 - t1
    return 1e6 * cold / REPEATS, 1e6 * warm / REPEATS


def main() -> None:
    cv2.setNumThreads(1)
    env = load_environment("one-bend")
    sim = SimulatedCatheter(env, seed=1)
    prev = sim.reset(seed=1)
    curr = sim.step(np.full(env.section.n_tendons, 0.05))
    tracker = LoopConfig().tracker
    lk = tracker.lk_params()
    p0 = cv2.goodFeaturesToTrack(prev, tracker.max_features, tracker.quality_level, 8.0)
    p0 = p0.astype(np.float32)
    detector = make_marker_detector(env.scene.marker)
    tiny = np.zeros(64)
    calls: dict[str, Callable[[], object]] = {
        "calcOpticalFlowPyrLK": lambda: cv2.calcOpticalFlowPyrLK(prev, curr, p0, None, **lk),
        "render (warpPerspective, light, noise)": sim.render,
        "marker detection (whole frame)": lambda: detector.detect(curr),
        "JPEG encode + decode (quality 70)": lambda: cv2.imdecode(
            cv2.imencode(".jpg", curr, [cv2.IMWRITE_JPEG_QUALITY, 70])[1], cv2.IMREAD_UNCHANGED
        ),
        "nothing (baseline)": lambda: None,
    }
    print(f"{'after':<40s} {'cold':>8s} {'warm':>8s} {'refill':>8s}  (us, CPU time)")
    for name, call in calls.items():
        cold, warm = _cold_and_warm_us(call)
        print(f"{name:<40s} {cold:8.1f} {warm:8.1f} {cold - warm:8.1f}")
    cold, warm = _cold_and_warm_us(calls["calcOpticalFlowPyrLK"], lambda: np.add(tiny, tiny))
    print(f"{'LK, then one NumPy call':<40s} {cold:8.1f} {warm:8.1f} {cold - warm:8.1f}")


if __name__ == "__main__":
    main()
