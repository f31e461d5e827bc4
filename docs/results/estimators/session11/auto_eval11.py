"""Issue-11 metrics for auto plus the dither's engagement, readings and local max (session 11)."""

import argparse
import json
import multiprocessing as mp
import sys
import time

import numpy as np

sys.path.insert(0, "benchmarks")
from continuum_servo.experiments.outcome import classify_trial
from continuum_servo.experiments.summary import _circular_std_deg, _final_truth_fields
from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.sim import load_environment
from continuum_servo.tasks import target_metrics

DRIFT = "docs/results/estimators/one-bend-drift.toml"


def _centred_mean(x, window):
    out = np.full_like(x, np.nan)
    c = np.cumsum(np.vstack([np.zeros((1, x.shape[1])), x]), axis=0)
    half = window // 2
    out[half : len(x) - half] = (c[window:] - c[: len(x) - window + 1])[
        : len(x) - 2 * half
    ] / window
    return out


def run(job):
    task, env, seed, params = job
    t0 = time.time()
    envname = env
    if task == "bound":
        e = load_environment(env)
        env = e.model_copy(update={"robot": e.robot.model_copy(update={"hunting_mm": 0.0})})
    kw = dict(
        env=DRIFT if task == "drift" else env,
        seed=seed,
        seconds=70.0,
        estimator="auto",
        estimator_params=params,
        task="sequence" if task == "drift" else ("target" if task == "bound" else task),
    )
    tr = Trial(TrialConfig(**kw))
    est = tr.estimator
    log = {"first_eng": None, "eng": 0, "reads": 0, "reads10": 0, "active": []}
    fuse = est._fuse
    n = [0]

    def f(pair):
        ok = fuse(pair)
        if ok and pair.dithered:
            log["reads"] += 1
            if n[0] >= 30 * 60:
                log["reads10"] += 1
        return ok

    est._fuse = f

    def cb(s, t):
        n[0] += 1
        d = est.dither
        log["active"].append(bool(d.active))
        if d.engaged:
            log["eng"] += 1
            if log["first_eng"] is None:
                log["first_eng"] = round(n[0] / 30, 2)

    rec = tr.run(cb)
    row = {"task": task, "env": envname, "seed": seed}
    if task == "bound":
        tip, t = rec.true_target_px, rec.t_s
        sel = (t >= 10.0) & np.array(log["active"])
        local = np.linalg.norm(tip - _centred_mean(tip, 60), axis=1)[sel]
        local = local[np.isfinite(local)]
        row["local_max"] = round(float(local.max()), 3) if local.size else None
    else:
        out = classify_trial(rec.t_s, rec.true_target_px, rec.centre_px)
        last10 = rec.t_s >= rec.t_s[-1] - 10.0
        row.update(
            err=round(_final_truth_fields(rec)["theta_hat_error_final_deg"], 2),
            std10=round(float(_circular_std_deg(rec.theta_hat_rad[last10])), 2),
            conv=out.converged,
            t_conv=out.time_to_converge_s,
            dist=round(float(out.final_distance_px), 2),
        )
        if task != "target":
            idx = np.zeros(rec.n_frames, int) if rec.target_index is None else rec.target_index
            tm = target_metrics(rec.t_s, rec.true_target_px, rec.centre_px, idx)
            pe = [x["path_efficiency"] for x in tm[1:] if x["path_efficiency"] is not None]
            row["pe_mean"] = round(float(np.mean(pe)), 3) if pe else None
            row["all_conv"] = all(x["converged"] for x in tm)
    row.update(
        first_eng=log["first_eng"], eng=log["eng"], reads=log["reads"], reads_last60=log["reads10"]
    )
    row["wall"] = round(time.time() - t0, 1)
    return row


if __name__ == "__main__":
    ap = argparse.ArgumentParser()
    ap.add_argument("params")
    ap.add_argument("--tasks", default="target,drift,bound")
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
    with mp.Pool(2) as pool:
        for row in pool.imap(run, jobs):
            row["label"] = a.label
            row["params"] = params
            print(json.dumps(row), flush=True)
            if a.out:
                open(a.out, "a").write(json.dumps(row) + "\n")
