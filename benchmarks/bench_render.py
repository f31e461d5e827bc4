"""Rendering rate of the simulated endoscope (target: at most 1 ms per 400 x 380 frame).

Run: ``python benchmarks/bench_render.py``. One core (``cv2.setNumThreads(1)``) for the
budget figure; prints frames/s and ms/frame for the default rendering (warp, fall-off,
noise), for the whole ``step`` (physics sub-steps plus rendering), and for the optional
motion blur and radial distortion.
"""

from __future__ import annotations

import time

import cv2
import numpy as np

from continuum_servo.sim import SimulatedCatheter, load_environment

N_FRAMES = 300


def _rate(label: str, fn, n: int = N_FRAMES, repeats: int = 5) -> float:
    """Best of ``repeats`` runs of ``n`` frames (the least disturbed by other processes)."""
    fn(0)
    runs = []
    for _ in range(repeats):
        start = time.perf_counter()
        for i in range(n):
            fn(i)
        runs.append((time.perf_counter() - start) / n)
    best, median = min(runs), sorted(runs)[len(runs) // 2]
    print(
        f"{label:<44s} {1.0 / best:7.0f} frames/s {1e3 * best:6.3f} ms/frame "
        f"(median of {repeats}: {1e3 * median:.3f} ms)"
    )
    return best


def _commands(sim: SimulatedCatheter) -> np.ndarray:
    """A slow circle of tendon set-points: the view moves every frame."""
    t = np.arange(N_FRAMES + 1) / sim.fps
    b = 0.3 * np.stack([np.cos(t), np.sin(t)], axis=1)
    return b @ sim.section.tendon_matrix.T


def main() -> None:
    cv2.setNumThreads(1)
    print(f"opencv {cv2.__version__}, 1 thread, best of 5 runs of {N_FRAMES} frames")
    results = {}
    for label, env_name, update in (
        ("default (aruco, warp + fall-off + noise)", "one-bend", {}),
        ("dot marker (BGR)", "one-bend", {"scene": {"marker": "dot"}}),
        ("motion blur (4 samples over 20 ms)", "one-bend", {"camera": {"exposure_s": 0.02}}),
        ("radial distortion (k1 = -0.2)", "one-bend", {"camera": {"k1": -0.2}}),
    ):
        env = load_environment(env_name)
        data = env.model_dump()
        for key, sub in update.items():
            data[key].update(sub)
        env = type(env).model_validate(data)
        sim = SimulatedCatheter(env, seed=0)
        q = _commands(sim)
        for qi in q[:64]:
            sim.step(qi)
        if label.startswith("default"):
            results["render"] = _rate("render only: " + label, lambda i, s=sim: s.render())
            results["step"] = _rate(
                "step (10 physics sub-steps + render)", lambda i, s=sim, qq=q: s.step(qq[i])
            )
        else:
            _rate("step, " + label, lambda i, s=sim, qq=q: s.step(qq[i]))
    budget_ms = 1.0
    print(
        f"render budget {budget_ms:.1f} ms: default render uses "
        f"{1e3 * results['render'] / budget_ms:.0%} of it"
    )


if __name__ == "__main__":
    main()
