"""What ``auto``'s dither measurements read, against the probe, and why (issue 11, session 9).

Run: ``PYTHONPATH=src python benchmarks/dither_readings.py [--params JSON] [--no-hunting]
[--out FILE.jsonl] ENV:SEED ...`` (one process per call; docs/results.md, "Session 9: what
biases the dither's readings"). Runs ``auto`` on the paper task, 70 s, and logs every
dither measurement that closes after 10 s with ``Dither.engaged`` true: its angle and
the fit's standard deviation, fused or not, against the polar rotation of the
simulator's last probe of ``M``. Each such measurement's own frames (command, flow, and
the tendon pairs' image directions under the controller's ``J``,
:func:`continuum_servo.correction.tendon_pair_axes`) are refitted offline through
:class:`~continuum_servo.correction.MeasurementWindow` with ``dither_fit`` set to
``position_lag`` (what ``auto`` does), and to ``position_play`` in the pairs'
coordinates. The tendon level: each pair's distal output in the plant (``q_d0 - q_d2``,
``q_d1 - q_d3``) regressed on both pairs' commands (from ``dq``) with an offset and a
drift, so that the share of pair ``x``'s output that follows pair ``y``'s command (and
back), which turns the columns' directions, is read where the plant makes it. One JSON
line per trial: ``err`` (``theta_hat_error_final_deg``), ``std10``, the readings'
``n``, mean and standard deviation of the error (deg) and the rms of the errors
normalised by the fits' own standard deviations (``z_rms``), per fit; ``tilt_y_deg``
and ``tilt_x_deg``, the columns' turn by the other pair's share, averaged. Simulated
quantities only.
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np

import continuum_servo.correction as corr
from continuum_servo.experiments.summary import _circular_std_deg, _final_truth_fields
from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.geometry import polar_parts, wrap_angle
from continuum_servo.sim.environment import load_environment


def _stats(errors_deg: list[float], std_deg: list[float]) -> dict[str, float | int]:
    e, s = np.array(errors_deg), np.array(std_deg)
    if not len(e):
        return {"n": 0}
    return {
        "n": len(e),
        "mean": round(float(e.mean()), 2),
        "std": round(float(e.std()), 2),
        "z_rms": round(float(np.sqrt(np.mean((e / s) ** 2))), 2),
    }


def _refit(frames: list[tuple], fit: str, pairs_basis: bool) -> tuple[float, float] | None:
    """A measurement's frames through a fresh window; its (angle, variance), rad."""
    win = corr.MeasurementWindow(frames=4, dither_frames=len(frames), dither_fit=fit)
    closed: list[corr.WindowPair] = []
    for c, v, axes in frames:
        closed = win.add(c, v, True, axes=axes if pairs_basis else None)
    if not closed or closed[0].angle_rad is None:
        return None
    return closed[0].angle_rad, closed[0].angle_var_rad2


def run(env_name: str, seed: int, params: dict, hunting: bool) -> dict:
    env = load_environment(env_name)
    if not hunting:
        env = env.model_copy(update={"robot": env.robot.model_copy(update={"hunting_mm": 0.0})})
    trial = Trial(
        TrialConfig(env=env, seed=seed, seconds=70, estimator="auto", estimator_params=params)
    )
    est = trial.estimator
    axes_now: list[np.ndarray] = []  # per period: the pairs' directions of that command
    frames: list[tuple] = []  # the open dither measurement's (c, v, axes)
    meas: list[dict] = []
    state = {"probe": None}
    per_frame = {"dq": [], "qd": []}
    add, close = corr.MeasurementWindow.add, corr.MeasurementWindow._close_dither_positions
    clear, fuse = corr.MeasurementWindow._clear_dither, corr.AutoEstimator._fuse

    def add_(self, command_px, flow_px, dithered, measure=True, axes=None):
        if dithered and measure and axes_now:
            frames.append((np.array(command_px), np.array(flow_px), axes_now[-1]))
        return add(self, command_px, flow_px, dithered, measure, axes)

    def clear_(self):
        frames.clear()
        return clear(self)

    def close_(self):
        if est.dither.engaged and est._frame > 300 and state["probe"] is not None:
            meas.append({"step": len(axes_now), "frames": list(frames), "probe": state["probe"]})
        return close(self)

    def fuse_(self, pair):
        ok = fuse(self, pair)
        if pair.dithered and meas and meas[-1]["step"] == len(axes_now):
            meas[-1]["fused"] = bool(ok)
        return ok

    def on_frame(step, truth):
        jac = trial.loop.controller.jacobian.matrix(step.output.q_setpoint_mm, step.target.px)
        pairs = corr.tendon_pair_axes(jac)
        axes_now.append(np.eye(2) if pairs is None else pairs)
        per_frame["dq"].append(np.array(step.output.dq_mm))
        per_frame["qd"].append(np.array(trial.sim.sim._plant.q_distal_mm))
        if truth.true_matrix is not None and np.all(np.isfinite(truth.true_matrix)):
            state["probe"] = polar_parts(truth.true_matrix)[0]

    corr.MeasurementWindow.add = add_
    corr.MeasurementWindow._close_dither_positions = close_
    corr.MeasurementWindow._clear_dither = clear_
    corr.AutoEstimator._fuse = fuse_
    try:
        rec = trial.run(on_frame)
    finally:
        corr.MeasurementWindow.add, corr.MeasurementWindow._close_dither_positions = add, close
        corr.MeasurementWindow._clear_dither, corr.AutoEstimator._fuse = clear, fuse
    dq, qd = np.array(per_frame["dq"]), np.array(per_frame["qd"])
    pair_cmd = np.stack([dq[:, 0] - dq[:, 2], dq[:, 1] - dq[:, 3]], axis=1)
    pair_out = np.stack([qd[:, 0] - qd[:, 2], qd[:, 1] - qd[:, 3]], axis=1)
    errors: dict[str, tuple[list[float], list[float]]] = {
        k: ([], []) for k in ("fused", "lag_image", "play_pairs")
    }
    leaks = []
    for m in meas:
        n, k = len(m["frames"]), m["step"]
        refits = (("lag_image", "position_lag", False), ("play_pairs", "position_play", True))
        for key, fit, basis in refits:
            got = _refit(m["frames"], fit, basis)
            if got is not None and got[1] > 0:
                errors[key][0].append(math.degrees(wrap_angle(got[0] - m["probe"])))
                errors[key][1].append(math.degrees(math.sqrt(got[1])))
        if m.get("fused"):
            got = _refit(m["frames"], est.params.dither_fit, est.params.dither_axes == "tendons")
            if got is not None:
                errors["fused"][0].append(math.degrees(wrap_angle(got[0] - m["probe"])))
                errors["fused"][1].append(math.degrees(math.sqrt(got[1])))
        # the plant's pairs: outputs at periods k-n+1..k answer the commands of k-n..k-1
        cmd = np.cumsum(pair_cmd[k - n : k], axis=0)
        out = pair_out[k - n + 1 : k + 1] - pair_out[k - n]
        t = np.arange(n) - (n - 1) / 2.0
        x = np.column_stack([cmd, pair_cmd[k - n : k], np.ones(n), t])
        coef = np.linalg.lstsq(x, out, rcond=None)[0]
        leaks.append(coef[:2])  # [i, j]: pair j's output per pair i's command
    g = np.mean(leaks, axis=0) if leaks else np.full((2, 2), np.nan)
    last10 = rec.t_s >= rec.t_s[-1] - 10.0
    return {
        "env": env_name,
        "seed": seed,
        "hunting": hunting,
        "params": params,
        "err": round(_final_truth_fields(rec)["theta_hat_error_final_deg"], 2),
        "std10": round(float(_circular_std_deg(rec.theta_hat_rad[last10])), 2),
        **{key: _stats(*v) for key, v in errors.items()},
        "pair_gains": np.round(g, 5).tolist(),
        "tilt_y_deg": round(math.degrees(math.atan2(g[1, 0], g[1, 1])), 1),
        "tilt_x_deg": round(math.degrees(math.atan2(g[0, 1], g[0, 0])), 1),
    }


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("trials", nargs="+", help="ENV:SEED")
    ap.add_argument("--params", default="{}", help="auto's parameters, a JSON object")
    ap.add_argument("--no-hunting", action="store_true", help="robot.hunting_mm = 0")
    ap.add_argument("--out", help="append the JSON lines to this file")
    args = ap.parse_args()
    for spec in args.trials:
        env_name, seed = spec.rsplit(":", 1)
        line = json.dumps(run(env_name, int(seed), json.loads(args.params), not args.no_hunting))
        print(line, flush=True)
        if args.out:
            with open(args.out, "a") as fh:
                fh.write(line + "\n")
