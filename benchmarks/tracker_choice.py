"""Accuracy and cost of the simulated loop's tracker configurations: the evidence for
:class:`~continuum_servo.loop.LoopConfig`'s default.

Run: ``python benchmarks/tracker_choice.py [--jobs N] [--seconds S]``. For each tracker
variant (the LK window, the forward-backward check, the pyramid depth) it runs closed-loop
trials in an ideal environment (no friction, backlash or hysteresis; IIR alpha 0.9) at 8
rolls around the circle x 3 seeds, and in the one-bend and two-bend presets (IIR alpha
0.95, seeds 0 to 2), and prints:

- over all trials, the tracker's own error: the measured flow of each valid frame against
  the true image motion of the target point over that frame (the difference of its true
  positions), rms in px, and the rms angle between the two on frames that move more than
  1 px: what the controller and the estimators see of the tracker (the rest of the loop
  is the same in every variant);
- over the 24 ideal trials, the rms of ``theta_hat_error_final_deg`` (the signed wrapped
  error against the probed plant's rotation, as in ``summary.json``);
- over the presets, how many converged and the median time to converge;
- CPU ms per frame of the trials (``time.process_time`` of each trial, OpenCV
  single-threaded as in the study's workers), and its ratio to the first variant's,
  measured in the same run.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from continuum_servo.experiments.outcome import classify_trial
from continuum_servo.experiments.summary import _final_truth_fields
from continuum_servo.experiments.trial import TrialConfig, run_trial
from continuum_servo.loop import LoopConfig
from continuum_servo.sim import Environment

sys.path.insert(0, str(Path(__file__).resolve().parent))
from bench_trial import ideal_environment

# (label, TrackerConfig update): the session-3 default first, the ratio's reference
VARIANTS: dict[str, dict[str, Any]] = {
    "win15 fb 2lvl": {"window_px": 15, "fb_check": 1.0, "pyramid_levels": 2},
    "win15 nofb": {"window_px": 15, "fb_check": None, "pyramid_levels": 2},
    "win11 fb": {"window_px": 11, "fb_check": 1.0, "pyramid_levels": 2},
    "win11 nofb": {"window_px": 11, "fb_check": None, "pyramid_levels": 2},
    "win11 nofb 1lvl": {"window_px": 11, "fb_check": None, "pyramid_levels": 1},
}
ROLLS_DEG = tuple(range(-135, 181, 45))
SEEDS = (0, 1, 2)


def _trial(job: tuple[str, str, float, int, float]) -> dict[str, Any]:
    variant, env, roll, seed, seconds = job
    cv2.setNumThreads(1)
    tracker = LoopConfig().tracker.model_copy(update=VARIANTS[variant])
    environment: str | Environment = ideal_environment(roll) if env == "ideal" else env
    alpha = 0.9 if env == "ideal" else 0.95
    config = TrialConfig(env=environment, alpha=alpha, seconds=seconds, seed=seed, tracker=tracker)
    start = time.process_time()
    record = run_trial(config)
    cpu = time.process_time() - start
    out = classify_trial(record.t_s, record.true_target_px, record.centre_px)
    error = _final_truth_fields(record)["theta_hat_error_final_deg"]
    true_step = np.diff(record.true_target_px, axis=0)
    measured = record.flow_px[1:]
    valid = record.flow_valid[1:]
    miss = np.linalg.norm(measured - true_step, axis=1)[valid]
    moving = valid & (np.linalg.norm(true_step, axis=1) > 1.0)
    angle = np.angle((measured[moving] @ [1, 1j]) / (true_step[moving] @ [1, 1j]), deg=True)
    return {
        "variant": variant,
        "env": env,
        "error_deg": error,
        "flow_sq": miss**2,
        "angle_sq": angle**2,
        "converged": out.converged,
        "t_conv": out.time_to_converge_s,
        "ms_cpu": 1e3 * cpu / record.n_frames,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--jobs", type=int, default=2)
    parser.add_argument("--seconds", type=float, default=20.0)
    args = parser.parse_args()
    jobs = [
        (v, "ideal", float(r), s, args.seconds) for v in VARIANTS for r in ROLLS_DEG for s in SEEDS
    ]
    jobs += [
        (v, e, 0.0, s, args.seconds)
        for v in VARIANTS
        for e in ("one-bend", "two-bend")
        for s in SEEDS
    ]
    with ProcessPoolExecutor(args.jobs) as pool:
        rows = list(pool.map(_trial, jobs))
    ref_ms = None
    for variant in VARIANTS:
        mine = [r for r in rows if r["variant"] == variant]
        ideal = np.array([r["error_deg"] for r in mine if r["env"] == "ideal"], dtype=float)
        bent = [r for r in mine if r["env"] != "ideal"]
        t_conv = [r["t_conv"] for r in bent if r["converged"]]
        flow_rms = math.sqrt(float(np.mean(np.concatenate([r["flow_sq"] for r in mine]))))
        angle_rms = math.sqrt(float(np.mean(np.concatenate([r["angle_sq"] for r in mine]))))
        ms = statistics.fmean(r["ms_cpu"] for r in mine)
        ref_ms = ms if ref_ms is None else ref_ms
        print(
            f"{variant:<16s} flow error rms {flow_rms:5.3f} px, angle {angle_rms:5.2f} deg   "
            f"ideal final theta error rms {math.sqrt(float(np.mean(ideal**2))):5.2f} deg   "
            "bent converged "
            f"{sum(r['converged'] for r in bent)}/{len(bent)}, median t "
            f"{statistics.median(t_conv) if t_conv else float('nan'):4.2f} s   "
            f"CPU {ms:4.2f} ms/frame ({ms / ref_ms:4.2f} x first)"
        )


if __name__ == "__main__":
    main()
