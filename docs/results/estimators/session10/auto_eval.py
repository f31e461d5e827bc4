"""Quick issue-11 metrics for auto (session 10's record of what produced the variants' rows).

Run: ``python auto_eval.py PARAMS_JSON [--tasks target,sequence,drift] [--label L]``.
"""

import argparse
import json
import multiprocessing as mp
import time

import numpy as np

from continuum_servo.experiments.outcome import classify_trial
from continuum_servo.experiments.summary import _circular_std_deg, _final_truth_fields
from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.tasks import target_metrics

DRIFT = "docs/results/estimators/one-bend-drift.toml"  # run from the repository root


def run(job):
    task, env, seed, params = job
    t0 = time.time()
    kw = dict(
        env=DRIFT if task == "drift" else env,
        seed=seed,
        seconds=70.0,
        estimator="auto",
        estimator_params=params,
        task="sequence" if task == "drift" else task,
    )
    rec = Trial(TrialConfig(**kw)).run()
    out = classify_trial(rec.t_s, rec.true_target_px, rec.centre_px)
    last10 = rec.t_s >= rec.t_s[-1] - 10.0
    row = {
        "task": task,
        "env": env,
        "seed": seed,
        "err": round(_final_truth_fields(rec)["theta_hat_error_final_deg"], 2),
        "std10": round(float(_circular_std_deg(rec.theta_hat_rad[last10])), 2),
        "conv": out.converged,
        "t_conv": out.time_to_converge_s,
    }
    if task != "target":
        idx = np.zeros(rec.n_frames, int) if rec.target_index is None else rec.target_index
        tm = target_metrics(rec.t_s, rec.true_target_px, rec.centre_px, idx)
        pe = [t["path_efficiency"] for t in tm[1:] if t["path_efficiency"] is not None]
        row["pe_mean"] = round(float(np.mean(pe)), 3) if pe else None
        row["all_conv"] = all(t["converged"] for t in tm)
    row["wall"] = round(time.time() - t0, 1)
    return row


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("params")
    ap.add_argument("--tasks", default="target")
    ap.add_argument("--envs", default="no-bend,one-bend,two-bend")
    ap.add_argument("--seeds", default="0,1,2")
    ap.add_argument("--label", default="")
    ap.add_argument("--out")
    a = ap.parse_args()
    params = json.loads(a.params)
    jobs = []
    for task in a.tasks.split(","):
        envs = ["one-bend"] if task == "drift" else a.envs.split(",")
        jobs += [(task, e, int(s), params) for e in envs for s in a.seeds.split(",")]
    rows = []
    with mp.Pool(2) as pool:
        for row in pool.imap(run, jobs):
            row["label"] = a.label
            row["params"] = params
            print(json.dumps(row), flush=True)
            if a.out:
                open(a.out, "a").write(json.dumps(row) + "\n")
