"""Where a trial's frame goes, measured inside the trial: each part's inclusive wall time.

Run: ``python benchmarks/bench_frame_parts.py [--env ENV] [--rounds R]``. Runs a 10 s
closed-loop trial (iir, alpha 0.9, seed 1, OpenCV single-threaded as in the study's
workers) ``R`` times with the frame's functions and OpenCV calls wrapped in a timer,
and prints for the fastest round the stages of ``bench_trial.py`` and, per part, its
inclusive wall time per frame (us) and its number of calls.

A micro-benchmark runs a function warm, with its code and data in the caches; in a
trial the same Python runs between the frame's big cv2 calls, which evict both
(``bench_after_cv2.py``), and costs about twice as much (session 10, one-bend:
``PlayHysteresis.follow`` 29 us a frame here against 14 us alone, ``target_px`` 18
against 7 us; docs/results.md). These are the costs inside the trial, where a saving
counts. The parts nest (``SimulatedCatheter.step`` holds the
render, the render the warp), so the column does not add up to the frame; the cv2
rows are the calls as the trial makes them, which ``benchmarks/floor.py`` replays warm
for the floor. Each wrapped call adds about 0.2 us (two ``perf_counter`` calls).
"""

from __future__ import annotations

import argparse
import collections
import importlib
import time
from collections.abc import Callable
from typing import Any

import cv2

from continuum_servo.experiments.trial import Trial, TrialConfig, TrialRecord

PARTS = (
    "continuum_servo.sim.faults:FaultyCatheter.step_delivery",
    "continuum_servo.sim.catheter:SimulatedCatheter.step",
    "continuum_servo.sim.plant:TendonPlant.substeps",
    "continuum_servo.sim.plant:PlayHysteresis.follow",
    "continuum_servo.sim.plant:MotorHunting.advance",
    "continuum_servo.sim.plant:TendonPlant.tip2base",
    "continuum_servo.sim.render:EndoscopeRenderer.render",
    "continuum_servo.sim.render:EndoscopeRenderer.homography",
    "continuum_servo.sim.render:EndoscopeRenderer._mask_beyond_horizon",
    "continuum_servo.safety:SafetyMonitor.admit",
    "continuum_servo.vision.markers:MarkerSearch.find",
    "continuum_servo.vision.tracker:FeatureTracker.update",
    "continuum_servo.vision.tracker:FeatureTracker._measure",
    "continuum_servo.control:ServoController.step",
    "continuum_servo.jacobians:ModelJacobian.matrix",
    "continuum_servo.sim.catheter:SimulatedCatheter.target_px",
    "continuum_servo.experiments.trial:probe_true_matrix",
)
"""``module:qualified.name`` of each Python part timed (methods, properties, functions)."""

CV2_CALLS = (
    "warpPerspective",
    "multiply",
    "add",
    "subtract",
    "meanStdDev",
    "calcOpticalFlowPyrLK",
    "norm",
    "goodFeaturesToTrack",
)
"""The ``cv2`` functions a frame calls, timed as called (and ``detectMarkers``)."""


class _Timer:
    """Inclusive seconds and calls per part name."""

    def __init__(self) -> None:
        self.seconds: collections.Counter[str] = collections.Counter()
        self.calls: collections.Counter[str] = collections.Counter()

    def timed(self, name: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        clock = time.perf_counter

        def wrapper(*args: Any, **kwargs: Any) -> Any:
            start = clock()
            out = fn(*args, **kwargs)
            self.seconds[name] += clock() - start
            self.calls[name] += 1
            return out

        return wrapper

    def clear(self) -> None:
        self.seconds.clear()
        self.calls.clear()


def _wrap_part(timer: _Timer, path: str) -> None:
    """Replace the part at ``module:owner.name`` by its timed wrapper."""
    module_name, _, qualified = path.partition(":")
    owner: Any = importlib.import_module(module_name)
    *owners, name = qualified.split(".")
    for attr in owners:
        owner = getattr(owner, attr)
    raw = owner.__dict__[name] if isinstance(owner, type) else getattr(owner, name)
    if isinstance(raw, property):
        setattr(owner, name, property(timer.timed(qualified, raw.fget)))
    else:
        setattr(owner, name, timer.timed(qualified, raw))


def _wrap_cv2(timer: _Timer) -> None:
    """Time the frame's cv2 functions and the ArUco detector's ``detectMarkers``."""
    for name in CV2_CALLS:
        setattr(cv2, name, timer.timed(name, getattr(cv2, name)))
    real = cv2.aruco.ArucoDetector

    class TimedDetector:
        def __init__(self, *args: Any) -> None:
            self._real = real(*args)
            self.detectMarkers = timer.timed("detectMarkers", self._real.detectMarkers)

    cv2.aruco.ArucoDetector = TimedDetector


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--env", default="one-bend", help="preset (default one-bend)")
    parser.add_argument("--rounds", type=int, default=5, help="trials run; the fastest is shown")
    args = parser.parse_args()
    cv2.setNumThreads(1)
    timer = _Timer()
    for path in PARTS:
        _wrap_part(timer, path)
    _wrap_cv2(timer)
    config = TrialConfig(env=args.env, alpha=0.9, seconds=10.0, seed=1)
    best: tuple[TrialRecord, dict[str, float], dict[str, int]] | None = None
    for _ in range(args.rounds):
        timer.clear()
        record = Trial(config).run()
        if best is None or record.wall_s < best[0].wall_s:
            best = (record, dict(timer.seconds), dict(timer.calls))
    assert best is not None
    record, seconds, calls = best
    stages = record.stage_ms_per_frame()
    outside = record.ms_per_frame - sum(stages.values())
    print(
        f"{args.env}: frame {record.ms_per_frame:.3f} ms  stages ["
        + "  ".join(f"{k} {v:.3f}" for k, v in stages.items())
        + f"  outside {outside:.3f}] ms"
    )
    for name, total in sorted(seconds.items(), key=lambda kv: -kv[1]):
        print(f"  {name:42s} {1e6 * total / record.n_frames:7.1f} us/frame ({calls[name]} calls)")


if __name__ == "__main__":
    main()
