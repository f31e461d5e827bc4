"""Cost of one closed-loop frame against the floor of the OpenCV calls it makes.

Run: ``python benchmarks/bench_trial.py``. Runs short closed-loop trials (iir, alpha 0.9)
in an ideal environment and in the one-bend preset and prints, per case:

- the best of three runs: ms per frame and the share of each stage;
- the floor: the same trial run once more with its cv2 calls recorded
  (``benchmarks/floor.py``: the render's warp, the tracker's LK calls with its
  configuration, the marker detection on the window it searches), replayed on the run's
  own frames, best of 5;
- the ratio frame / floor (target: at most 1.5), and the ratio to the 33.3 ms frame
  period of the 30 fps endoscope.

Both numbers come from the same process, one after the other, so the ratio holds on a
loaded machine where the absolute times do not. The same ratio in CPU time
(``time.process_time`` of the trial's periods and of the replay) follows it, for a
shared machine, where other processes inflate wall time more than CPU time. OpenCV runs
single-threaded, as in the study's and the sweep's workers (``--threads`` to keep
OpenCV's default threads).
"""

from __future__ import annotations

import sys
import time
from pathlib import Path

import cv2

sys.path.insert(0, str(Path(__file__).resolve().parent))

from continuum_servo.experiments.trial import Trial, TrialConfig, TrialRecord, run_trial
from continuum_servo.sim import Environment, FrictionConfig
from floor import capture_cv2_calls, replay_floor_s

TARGET_RATIO = 1.5
FRAME_MS = 1e3 / 30.0


def ideal_environment(roll_deg: float) -> Environment:
    """No friction, backlash, hysteresis or roll creep; the given roll (hunting and noise kept)."""
    return Environment(
        name=f"ideal-roll{roll_deg:g}",
        roll_deg=roll_deg,
        roll_drift_deg_per_s=0.0,
        friction=FrictionConfig(mu=0.0, backlash_mm=0.0, hysteresis_mm=0.0),
    )


def _run_cpu(config: TrialConfig) -> tuple[TrialRecord, float]:
    """A trial's record and the CPU time of its periods (set-up excluded), s."""
    trial = Trial(config)
    start = time.process_time()
    record = trial.run()
    return record, time.process_time() - start


def measure(config: TrialConfig) -> dict[str, float]:
    """Best-of-3 ms per frame (wall, CPU), the floor's per cv2 call, and the stages."""
    runs = [_run_cpu(config) for _ in range(3)]
    best = min((rec for rec, _ in runs), key=lambda rec: rec.wall_s)
    with capture_cv2_calls() as log:
        run_trial(config)
    floor = replay_floor_s(log, repeats=5)
    floor_cpu = replay_floor_s(log, repeats=5, clock=time.process_time)
    n = best.n_frames
    out = {f"floor_{k}": 1e3 * v / n for k, v in floor.items()}
    out["floor"] = sum(out.values())
    out["frame"] = best.ms_per_frame
    out["frame_cpu"] = 1e3 * min(cpu for _, cpu in runs) / n
    out["floor_cpu"] = 1e3 * sum(floor_cpu.values()) / n
    out.update({f"stage_{k}": v for k, v in best.stage_ms_per_frame().items()})
    return out


def main() -> None:
    if "--threads" not in sys.argv[1:]:
        cv2.setNumThreads(1)
    cases = {
        "ideal, roll 135 deg": TrialConfig(
            env=ideal_environment(135.0), alpha=0.9, seconds=10.0, seed=1
        ),
        "one-bend preset": TrialConfig(env="one-bend", alpha=0.9, seconds=10.0, seed=1),
    }
    for label, config in cases.items():
        m = measure(config)
        stages = "  ".join(f"{k[6:]} {v:4.2f}" for k, v in m.items() if k.startswith("stage_"))
        floors = "  ".join(
            f"{k[6:]} {v:4.2f}" for k, v in m.items() if k.startswith("floor_") and k != "floor_cpu"
        )
        ratio = m["frame"] / m["floor"]
        ratio_cpu = m["frame_cpu"] / m["floor_cpu"]
        print(
            f"{label:<20s} frame {m['frame']:5.2f} ms  floor {m['floor']:5.2f} ms  "
            f"ratio {ratio:4.2f} (target <= {TARGET_RATIO:g}: "
            f"{'met' if ratio <= TARGET_RATIO else 'NOT met'})  "
            f"{m['frame'] / FRAME_MS:5.3f} x frame period\n"
            f"    CPU time: frame {m['frame_cpu']:5.2f} ms  floor {m['floor_cpu']:5.2f} ms  "
            f"ratio {ratio_cpu:4.2f}\n"
            f"    stages [{stages}] ms\n    floor  [{floors}] ms"
        )


if __name__ == "__main__":
    main()
