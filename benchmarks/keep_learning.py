"""``auto`` after convergence, on the presets: is it still learning, and how near is it?

Run: ``PYTHONPATH=src python benchmarks/keep_learning.py`` (2 processes; ``AUTO_PARAMS``
a JSON object of ``auto``'s parameters, e.g. ``'{"dither": {"release_noise_factor":
null}}'``). Runs ``auto`` on the paper task (no-bend, one-bend, two-bend, seeds 0 to 2)
and on the creeping-roll sequence task (docs/results/estimators/one-bend-drift.toml,
seeds 0 to 2), 70 s each, and prints one JSON line per trial: ``err`` (the signed
``theta_hat_error_final_deg``), ``std10`` (``theta_hat_std_last_10s_deg``), the frames
after the first 10 s on which ``theta_hat`` changed, the fraction of them with
``Dither.engaged`` true and how often it changed, and the final distance (px).
Simulated quantities only; docs/results.md ("Session 6: `auto` keeps learning").
"""

import json
import multiprocessing as mp
import os
from pathlib import Path

import numpy as np

from continuum_servo.experiments.summary import _circular_std_deg, _final_truth_fields
from continuum_servo.experiments.trial import Trial, TrialConfig

DRIFT = str(Path(__file__).resolve().parents[1] / "docs/results/estimators/one-bend-drift.toml")


def one(args):
    env, seed, task = args
    tr = Trial(
        TrialConfig(
            env=env,
            seed=seed,
            seconds=70,
            estimator="auto",
            task=task,
            estimator_params=json.loads(os.environ.get("AUTO_PARAMS", "{}")),
        )
    )
    est = tr.estimator
    d = est.dither
    eng = []
    th = []
    rec = tr.run(lambda s, t: (eng.append(bool(d.engaged)), th.append(est.theta_hat_rad)))
    th = np.array(th)
    t = rec.t_s
    last10 = t >= t[-1] - 10
    err = _final_truth_fields(rec)["theta_hat_error_final_deg"]
    changes = int(np.sum(np.abs(np.diff(th[300:])) > 1e-12))
    return dict(
        env="drift" if env == DRIFT else env,
        seed=seed,
        task=task,
        err=round(err, 2),
        std10=round(float(_circular_std_deg(rec.theta_hat_rad[last10])), 3),
        changes_after_10s=changes,
        engaged_frac=round(float(np.mean(eng[300:])), 2),
        flips=int(np.sum(np.diff(np.array(eng[300:], int)) != 0)),
        final_dist=round(float(np.linalg.norm(rec.true_target_px[-1] - rec.centre_px)), 2),
    )


if __name__ == "__main__":
    jobs = [(e, s, "target") for e in ("no-bend", "one-bend", "two-bend") for s in range(3)]
    jobs += [(DRIFT, s, "sequence") for s in range(3)]
    with mp.Pool(2) as pool:
        for r in pool.imap(one, jobs):
            print(json.dumps(r), flush=True)
