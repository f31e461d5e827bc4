"""Cost of one closed-loop frame: render + marker detection + KLT tracking + control.

Run: ``python benchmarks/bench_trial.py``. Runs short closed-loop trials (iir, alpha
0.9) in an ideal environment and in the one-bend preset, and prints the best of three
runs: total ms per frame, the share of each stage, and the ratio to the 4 ms target and
to the 33.3 ms frame period of the 30 fps endoscope.
"""

from __future__ import annotations

from continuum_servo.experiments.trial import TrialConfig, run_trial
from continuum_servo.sim import Environment, FrictionConfig

TARGET_MS = 4.0
FRAME_MS = 1e3 / 30.0


def _ideal(roll_deg: float) -> Environment:
    return Environment(
        name=f"ideal-roll{roll_deg:g}",
        roll_deg=roll_deg,
        roll_drift_deg_per_s=0.0,
        friction=FrictionConfig(mu=0.0, backlash_mm=0.0, hysteresis_mm=0.0),
    )


def main() -> None:
    cases = {
        "ideal, roll 135 deg": TrialConfig(env=_ideal(135.0), alpha=0.9, seconds=10.0, seed=1),
        "one-bend preset": TrialConfig(env="one-bend", alpha=0.9, seconds=10.0, seed=1),
    }
    for label, config in cases.items():
        best = min((run_trial(config) for _ in range(3)), key=lambda rec: rec.wall_s)
        stages = best.stage_ms_per_frame()
        parts = "  ".join(f"{k} {v:5.2f}" for k, v in stages.items())
        print(
            f"{label:<22s} {best.n_frames} frames  {best.ms_per_frame:5.2f} ms/frame  "
            f"({best.ms_per_frame / TARGET_MS:4.2f} x target {TARGET_MS:g} ms, "
            f"{best.ms_per_frame / FRAME_MS:5.3f} x frame period)  [{parts} ms]"
        )


if __name__ == "__main__":
    main()
