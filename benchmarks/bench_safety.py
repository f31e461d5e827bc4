"""Cost of the safety layer and of fault injection per frame.

Run: ``python benchmarks/bench_safety.py``. Prints, per 400 x 380 frame, the frame
gate's cost (``SafetyMonitor.admit`` on fresh rendered frames) as a share of the 4 ms
per-frame target, and the time ``FaultyCatheter.step_delivery`` adds to ``SimulatedCatheter.step``
with no fault and with each image-content fault active on every frame (best of 5 runs).
"""

from __future__ import annotations

import time

import numpy as np

from continuum_servo.safety import SafetyMonitor
from continuum_servo.sim import (
    FaultyCatheter,
    SimulatedCatheter,
    faults_from_spec,
    load_environment,
)

TARGET_MS = 4.0
N_FRAMES = 60


def _best_ms(make, run, repeats: int = 5) -> float:
    """Best time of ``run(make())`` over ``repeats``, per frame; ``make`` is not timed."""
    best = float("inf")
    for _ in range(repeats):
        subject = make()
        t = time.perf_counter()
        run(subject)
        best = min(best, time.perf_counter() - t)
    return 1e3 * best / N_FRAMES


def main() -> None:
    env = load_environment("no-bend")
    q = np.zeros(env.section.n_tendons)
    sim = SimulatedCatheter(env, seed=0)
    frames = [sim.step(q) for _ in range(N_FRAMES)]

    def gate(monitor: SafetyMonitor) -> None:
        for k, frame in enumerate(frames):
            monitor.admit(k / 30.0, (k / 30.0, frame))

    gate_ms = _best_ms(SafetyMonitor, gate)
    print(f"frame gate     {1e3 * gate_ms:7.1f} us/frame  ({gate_ms / TARGET_MS:6.3f} x target)")

    def plant(spec: str | None):
        def make() -> SimulatedCatheter | FaultyCatheter:
            sim = SimulatedCatheter(env, seed=0)
            return sim if spec is None else FaultyCatheter(sim, faults_from_spec(spec), seed=0)

        return make

    def stepping(subject: SimulatedCatheter | FaultyCatheter) -> None:
        step = subject.step_delivery if isinstance(subject, FaultyCatheter) else subject.step
        for _ in range(N_FRAMES):
            step(q)

    bare_ms = _best_ms(plant(None), stepping)
    print(f"sim step       {bare_ms:7.2f} ms/frame")
    for spec in ("none", "featureless=0-9", "occlude=0-9", "blur=0-9", "blank=0-9"):
        ms = _best_ms(plant(spec), stepping)
        print(f"  + {spec:<16s} {ms - bare_ms:+6.2f} ms/frame  ({ms / bare_ms:4.2f} x bare step)")


if __name__ == "__main__":
    main()
