"""Issue 11's targets, measured: the new estimators beside the paper's IIR on the presets.

Run: ``nice -n 10 python benchmarks/bench_learning.py [--seconds 70] [--seeds 3]
[--jobs 2] [--json out.json]``. Runs single-target trials (``run_trial``) for the three
presets x seeds x {IIR alpha 0.95, IIR alpha 0.75, vector, affine, auto}, plus ``auto``
without its dither (the dither's cost in final distance) and a one-bend path whose roll
creeps 0.5 deg/s (``roll_drift_deg_per_s``), and prints, against the simulator's probe
of the true ``M`` (``theta_hat_error_final_deg``, docs/method.md):

- per env and estimator: trials converged, median time to converge and its ratio to
  IIR alpha 0.95's, the largest ``|theta_hat_error_final_deg|``, the time until the
  error stays below 10 deg, and the estimate's std over the last 10 s;
- the targets of the issue, each ``met`` or ``NOT met`` with its number;
- per-frame against windowed (4 frames) angle-measurement error on the IIR 0.95 trials'
  own commands and flows (the same data, two ways of measuring it).

With ``--from-results DIR [DIR ...]`` it runs nothing: it reads the folders that the
project's own ``continuum-servo reproduce`` wrote (``summary.json`` and the per-trial
CSV logs; ``--task target``, ``sequence``, ``track``, and a sequence run on an
environment whose ``roll_drift_deg_per_s`` is not 0 for the drift target) and prints
the same table and targets from them (docs/results.md, "Gain-compensating estimators").

Nothing here is a timed test: the machine may be shared, and only simulated-time
quantities are reported.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import multiprocessing as mp
from pathlib import Path
from typing import Any

import numpy as np

from continuum_servo.experiments.outcome import classify_trial
from continuum_servo.experiments.trial import TrialConfig, run_trial
from continuum_servo.sim import load_environment
from continuum_servo.tasks import target_metrics

ENVS = ("no-bend", "one-bend", "two-bend")
ESTIMATORS: dict[str, dict[str, Any]] = {
    "iir0.95": {"estimator": "iir", "alpha": 0.95},
    "iir0.75": {"estimator": "iir", "alpha": 0.75},
    "vector": {"estimator": "vector"},
    "affine": {"estimator": "affine"},
    "auto": {"estimator": "auto"},
    "auto-nodither": {"estimator": "auto", "estimator_params": {"excitation": False}},
}


def _wrap_deg(a: np.ndarray) -> np.ndarray:
    return (a + 180.0) % 360.0 - 180.0


def _angle_errors(command: np.ndarray, flow: np.ndarray, truth_deg: np.ndarray, window: int):
    """Angle error of measurements ``arg(C / V)`` against ``-phi``, per frame or windowed."""
    c = command[:-1, 0] + 1j * command[:-1, 1]  # c_{k-1} answered by v_k
    v = flow[1:, 0] + 1j * flow[1:, 1]
    truth = truth_deg[1:]
    n = (len(c) // window) * window
    cs, vs = c[:n].reshape(-1, window).sum(1), v[:n].reshape(-1, window).sum(1)
    ts = truth[:n].reshape(-1, window)[:, -1]
    keep = (np.abs(cs) > 0.5) & (np.abs(vs) > 0.5) & np.isfinite(ts)
    meas = np.degrees(np.angle(cs[keep] / vs[keep]))
    return _wrap_deg(meas - ts[keep])


def _one(job: tuple[str, str, int, float]) -> dict[str, Any]:
    label, env_name, seed, seconds = job
    base, _, variant = label.partition("@")
    spec = dict(ESTIMATORS[base])
    env = load_environment(env_name)
    if variant == "drift":  # the drift target: 0.5 deg/s, sequence task, 10 s dwell
        env = env.model_copy(update={"name": f"{env_name}-drift", "roll_drift_deg_per_s": 0.5})
        spec.update(task="sequence", dwell_s=10.0)
    if variant == "seq":  # five targets over the trial
        spec.update(task="sequence", dwell_s=seconds / 5.0)
    rec = run_trial(TrialConfig(env=env, seconds=seconds, seed=seed, **spec))
    out = classify_trial(rec.t_s, rec.target_px, rec.centre_px)
    truth = -np.degrees(rec.true_rotation_rad)
    err = _wrap_deg(np.degrees(rec.theta_hat_rad) - truth)
    big = np.flatnonzero(~(np.abs(err) < 10.0))
    learn_s = (
        0.0 if big.size == 0 else (math.inf if big[-1] + 1 >= err.size else rec.t_s[big[-1] + 1])
    )
    last10 = rec.t_s >= rec.t_s[-1] - 10.0
    th = rec.theta_hat_rad[last10]
    mean = math.atan2(float(np.mean(np.sin(th))), float(np.mean(np.cos(th))))
    row = {
        "label": label,
        "env": env_name,
        "seed": seed,
        "converged": out.converged,
        "time_to_converge_s": out.time_to_converge_s,
        "final_distance_px": float(rec.true_distance_px[-1]),
        "mean_distance_last10_px": float(np.nanmean(rec.true_distance_px[last10])),
        "theta_hat_error_final_deg": float(err[-1]),
        "learn_s": float(learn_s),
        "std_last10_deg": float(np.std(_wrap_deg(np.degrees(th - mean)))),
    }
    if variant == "seq":
        targets = target_metrics(rec.t_s, rec.true_target_px, rec.centre_px, rec.target_index)
        eff = [t["path_efficiency"] for t in targets[1:] if t["path_efficiency"] is not None]
        row["targets"] = targets
        row["path_efficiency_mean"] = float(np.mean(eff)) if eff else None
        row["all_converged"] = all(t["converged"] for t in targets)
    if label == "iir0.95":
        for w in (1, 4):
            e = _angle_errors(rec.command_px, rec.flow_px, truth, w)
            row[f"meas_rms_w{w}_deg"] = float(np.sqrt(np.mean(e**2))) if e.size else None
            row[f"meas_n_w{w}"] = int(e.size)
    return row


def _learn_s(t_s: np.ndarray, err_deg: np.ndarray) -> float:
    """Time after which ``|err|`` stays below 10 deg (inf if it ends above)."""
    big = np.flatnonzero(~(np.abs(err_deg) < 10.0))
    if big.size == 0:
        return 0.0
    return math.inf if big[-1] + 1 >= err_deg.size else float(t_s[big[-1] + 1])


def _row_from_trial(
    folder: Path, trial: dict[str, Any], centre: np.ndarray, rename: str | None
) -> dict[str, Any]:
    """One reproduce trial (summary.json entry and its CSV) as a row of :func:`_report`."""
    est = trial["estimator"]
    label = f"iir{trial['alpha']:g}" if est == "iir" else (rename or est)
    with open(folder / trial["csv"], encoding="utf-8", newline="") as fh:
        cols = {k: [] for k in ("t_s", "theta_hat_deg", "true_rotation_deg")}
        extra = ("cmd_x_px", "cmd_y_px", "flow_x_px", "flow_y_px")
        extra += ("true_target_x_px", "true_target_y_px")
        cols.update({k: [] for k in extra})
        for line in csv.DictReader(fh):
            for k in cols:
                cols[k].append(float(line[k]) if line[k] != "" else math.nan)
    a = {k: np.asarray(v) for k, v in cols.items()}
    t = a["t_s"]
    err = _wrap_deg(a["theta_hat_deg"] + a["true_rotation_deg"])  # truth is -phi
    last10 = t >= t[-1] - 10.0
    true = np.stack([a["true_target_x_px"], a["true_target_y_px"]], axis=1)
    dist = np.linalg.norm(true - centre, axis=1)
    task, drift = trial["task"], trial["env"] not in ENVS
    suffix = {"sequence": "@seq", "track": "@track"}.get(task, "")
    row = {
        "label": label + ("@drift" if drift else suffix),
        "env": "one-bend" if drift else trial["env"],
        "seed": trial["seed"],
        "task": task,
        "converged": bool(trial["converged"]),
        "time_to_converge_s": trial["time_to_converge_s"],
        "final_distance_px": trial["final_distance_px"],
        "mean_distance_last10_px": float(np.nanmean(dist[last10])),
        "theta_hat_error_final_deg": trial["theta_hat_error_final_deg"],
        "learn_s": _learn_s(t, err),
        "std_last10_deg": trial["theta_hat_std_last_10s_deg"],
        "path_efficiency_mean": trial.get("path_efficiency_mean"),
        "targets": trial.get("targets"),
        "all_converged": bool(trial["converged"]),
        "tracking_error_rms_px": trial.get("tracking_error_rms_px"),
    }
    if label == "iir0.95" and task == "target":
        command = np.stack([a["cmd_x_px"], a["cmd_y_px"]], axis=1)
        flow = np.stack([a["flow_x_px"], a["flow_y_px"]], axis=1)
        for w in (1, 4):
            e = _angle_errors(command, flow, -a["true_rotation_deg"], w)
            row[f"meas_rms_w{w}_deg"] = float(np.sqrt(np.mean(e**2))) if e.size else None
            row[f"meas_n_w{w}"] = int(e.size)
    return row


def rows_from_results(folders: list[str]) -> list[dict[str, Any]]:
    """Rows of :func:`_report` from folders written by ``continuum-servo reproduce``.

    ``DIR@LABEL`` names that folder's new estimators ``LABEL`` (for example
    ``auto-nodither`` for a run with ``--estimator-param excitation=false``) and skips
    its IIR trials, which another folder already holds.
    """
    centre = np.asarray(load_environment(ENVS[0]).pinhole_camera.centre_px, dtype=float)
    rows = []
    for name in folders:
        path, _, rename = name.partition("@")
        folder = Path(path)
        with open(folder / "summary.json", encoding="utf-8") as fh:
            trials = json.load(fh)["trials"]
        keep = [tr for tr in trials if tr.get("csv") and not (rename and tr["estimator"] == "iir")]
        rows += [_row_from_trial(folder, tr, centre, rename or None) for tr in keep]
    return rows


def _median(xs: list[float | None]) -> float | None:
    xs = [x for x in xs if x is not None]
    return float(np.median(xs)) if xs else None


def _report(rows: list[dict[str, Any]], seeds: int) -> None:
    by = {}
    for r in rows:
        by.setdefault((r["env"], r["label"]), []).append(r)
    print(f"{'env':9s} {'estimator':15s} conv  t_conv  ratio  |err|max  learn<10  std10")
    for env in ENVS:
        base = _median([r["time_to_converge_s"] for r in by.get((env, "iir0.95"), [])])
        for label in ESTIMATORS:
            rs = by.get((env, label), [])
            if not rs:
                continue
            t = _median([r["time_to_converge_s"] for r in rs])
            ratio = f"{t / base:5.2f}" if t is not None and base else "  -  "
            tt = f"{t:6.2f}" if t is not None else "   -  "
            print(
                f"{env:9s} {label:15s} {sum(r['converged'] for r in rs)}/{len(rs)}  {tt}  {ratio}"
                f"  {max(abs(r['theta_hat_error_final_deg']) for r in rs):7.1f}"
                f"  {max(r['learn_s'] for r in rs):7.2f}"
                f"  {max(r['std_last10_deg'] for r in rs):5.2f}"
            )
    print("\ntargets (issue 11):")
    for label in ("auto", "affine"):
        bent = [r for e in ("one-bend", "two-bend") for r in by.get((e, label), [])]
        ok = len(bent) == 2 * seeds and all(r["converged"] for r in bent)
        print(
            f"  {label}: converged in all bent trials: {'met' if ok else 'NOT met'} "
            f"({sum(r['converged'] for r in bent)}/{len(bent)})"
        )
        for env in ("one-bend", "two-bend"):
            t = _median([r["time_to_converge_s"] for r in by.get((env, label), [])])
            b = _median([r["time_to_converge_s"] for r in by.get((env, "iir0.95"), [])])
            ratio = None if t is None or b is None else t / b
            verdict = "met" if ratio is not None and ratio <= 0.6 else "NOT met"
            print(f"  {label} {env}: median t_conv / IIR 0.95's <= 0.6: {verdict} ({ratio})")
    auto = [r for e in ENVS for r in by.get((e, "auto"), [])]
    worst = max((abs(r["theta_hat_error_final_deg"]) for r in auto), default=math.nan)
    print(
        f"  auto: |theta_hat_error_final_deg| <= 5 in every trial: "
        f"{'met' if worst <= 5 else 'NOT met'} (max {worst:.1f})"
    )
    std = max((r["std_last10_deg"] for r in auto), default=math.nan)
    print(
        f"  auto: std over the last 10 s <= 1 deg: {'met' if std <= 1 else 'NOT met'}"
        f" (max {std:.2f})"
    )
    a75 = [r for e in ENVS for r in by.get((e, "iir0.75"), [])]
    t_auto = max((r["learn_s"] for r in auto), default=math.nan)
    t_75 = max((r["learn_s"] for r in a75), default=math.nan)
    print(f"  auto learning (error stays < 10 deg) max {t_auto:.2f} s vs IIR 0.75 max {t_75:.2f} s")
    drift = [r for r in rows if r["label"] == "auto@drift"]
    if drift:
        worst = max(abs(r["theta_hat_error_final_deg"]) for r in drift)
        print(
            f"  auto, roll drift 0.5 deg/s (sequence task): final error <= 5: "
            f"{'met' if worst <= 5 else 'NOT met'} (max {worst:.1f})"
        )
    nod = [r for e in ENVS for r in by.get((e, "auto-nodither"), [])]
    if nod:
        on = np.mean([r["mean_distance_last10_px"] for r in auto])
        off = np.mean([r["mean_distance_last10_px"] for r in nod])
        print(
            f"  dither cost: mean distance over the last 10 s {on:.2f} px with,"
            f" {off:.2f} px without"
        )
    seq = [r for r in rows if r["label"].endswith("@seq")]
    if seq:
        print("\nsequence task (5 targets): path_efficiency_mean per seed, all converged")
        for env in ENVS:
            for label in sorted({r["label"] for r in seq}):
                rs = sorted(
                    (r for r in seq if r["env"] == env and r["label"] == label),
                    key=lambda r: r["seed"],
                )
                if rs:
                    effs = [r["path_efficiency_mean"] for r in rs]
                    ok = all(e is not None and e >= 0.9 for e in effs)
                    shown = ["-" if e is None else f"{e:.3f}" for e in effs]
                    print(
                        f"  {env:9s} {label:14s} {shown} {[r['all_converged'] for r in rs]}"
                        f"  >= 0.9: {'met' if ok else 'NOT met'}"
                    )
    track = [r for r in rows if r["label"].endswith("@track")]
    if track:
        print("\ntrack task: tracking_error_rms_px per seed, converged")
        for env in ENVS:
            for label in sorted({r["label"] for r in track}):
                rs = sorted(
                    (r for r in track if r["env"] == env and r["label"] == label),
                    key=lambda r: r["seed"],
                )
                if rs:
                    errs = [f"{r['tracking_error_rms_px']:.1f}" for r in rs]
                    print(f"  {env:9s} {label:14s} {errs} {[r['converged'] for r in rs]}")
    print("\nangle measurement error against the probe, IIR 0.95 trials (rms deg, count):")
    for env in ENVS:
        rs = by.get((env, "iir0.95"), [])
        if not rs:
            continue
        w1 = _median([r.get("meas_rms_w1_deg") for r in rs])
        w4 = _median([r.get("meas_rms_w4_deg") for r in rs])
        n1 = sum(r.get("meas_n_w1", 0) for r in rs)
        n4 = sum(r.get("meas_n_w4", 0) for r in rs)
        print(f"  {env:9s} per frame {w1:6.1f} ({n1})   windowed x4 {w4:6.1f} ({n4})")


def main() -> None:
    """Run the trials in ``--jobs`` processes and print the table and the targets."""
    ap = argparse.ArgumentParser()
    ap.add_argument("--seconds", type=float, default=70.0)
    ap.add_argument("--seeds", type=int, default=3)
    ap.add_argument("--jobs", type=int, default=2)
    ap.add_argument("--json", default=None, help="Rows so far, rewritten after each trial.")
    ap.add_argument("--envs", default=",".join(ENVS))
    ap.add_argument("--labels", default=",".join(ESTIMATORS), help="Study estimators.")
    ap.add_argument("--sequence", default="", help="Estimators of the sequence task.")
    ap.add_argument("--dwell", type=float, default=10.0, help="Sequence: s on each target.")
    ap.add_argument(
        "--drift", default="", help="Estimators on one-bend at 0.5 deg/s, sequence task."
    )
    ap.add_argument("--report", default=None, help="Only print the report of a --json file.")
    ap.add_argument("--from-results", nargs="+", default=None, help="reproduce folders.")
    args = ap.parse_args()
    if args.from_results:
        rows = rows_from_results(args.from_results)
        if args.json:
            with open(args.json, "w", encoding="utf-8") as fh:
                json.dump(rows, fh, indent=1)
        _report(rows, args.seeds)
        return
    if args.report:
        with open(args.report, encoding="utf-8") as fh:
            _report(json.load(fh), args.seeds)
        return
    seeds, envs = range(args.seeds), args.envs.split(",")

    def names(text: str) -> list[str]:
        return [x for x in text.split(",") if x]

    jobs = [
        (lab, env, s, args.seconds) for env in envs for s in seeds for lab in names(args.labels)
    ]
    jobs += [
        (f"{lab}@seq", env, s, 5 * args.dwell)
        for lab in names(args.sequence)
        for env in envs
        for s in seeds
    ]
    jobs += [
        (f"{lab}@drift", "one-bend", s, args.seconds) for lab in names(args.drift) for s in seeds
    ]
    jobs.sort(key=lambda job: job[2])  # seed 0 of everything first: partial runs cover all
    rows: list[dict[str, Any]] = []
    with mp.get_context("spawn").Pool(args.jobs) as pool:
        for row in pool.imap_unordered(_one, jobs):
            rows.append(row)
            print(json.dumps({k: row[k] for k in ("label", "env", "seed")}), flush=True)
            if args.json:
                with open(args.json, "w", encoding="utf-8") as fh:
                    json.dump(rows, fh, indent=1)
    _report(rows, args.seeds)


if __name__ == "__main__":
    main()
