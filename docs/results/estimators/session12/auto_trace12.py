"""Per-reading trace of ``auto``'s angle filter on one trial (session 12).

Run from the repository root: ``PYTHONPATH=src python .../auto_trace12.py ENV SEEDS
[PARAMS_JSON] [--out FILE] [--seconds S] [--freeze] [--true-flow] [--no-hunting]``
(SEEDS like ``0-9`` or ``0,2``; two processes). One JSON line per trial: ``final_err``
(``theta_hat_error_final_deg``), ``err_every_10s`` (the same error at 10, 20, ... s),
``probe_last`` (deg) and ``rows``, one per dither reading after 10 s and per window of
moves fused after 10 s: ``t`` (s), ``kind``, ``read`` (the angle the filter sees, deg
against the probe at the time), ``rfit`` and ``r`` (its fitted and scaled angle noise,
deg sd), ``p`` (the prior sd, deg), ``K`` (the angle gain), ``est0``/``est1`` (the
estimate against the probe before and after, deg, ``est0`` carried to the reading's
frame by the rate), ``gated`` (dropped by ``dither_gate``), ``rate`` (deg/s) and ``sdw``
(the rate's sd, deg/s); a dither reading's ``cycles``: the dither's cycle sense (0, 1)
and amplitudes (px) mid-way through the two cycles before it. With ``--freeze`` the
dither readings after 10 s are logged but not fused; with ``--true-flow`` the loop is
handed the marker's true image motion instead of the tracker's flow; with
``--no-hunting`` the motors' hunting is off; ``--robot KEY=VALUE`` sets a field of the
environment's robot (e.g. ``motor_tau_s=0``).
"""

import cmath
import dataclasses
import json
import math
import multiprocessing as mp
import sys

import numpy as np

import continuum_servo.correction as corr
from continuum_servo.experiments.summary import _final_truth_fields
from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.geometry import polar_parts, wrap_angle
from continuum_servo.sim import load_environment

FREEZE = "--freeze" in sys.argv  # dither readings after 10 s logged, not fused
SECONDS = 70.0  # --seconds S
ROBOT: dict = {}  # --robot KEY=VALUE (a float field of the environment's robot), repeatable
NOHUNT = "--no-hunting" in sys.argv  # the motors' hunting off
TRUEFLOW = "--true-flow" in sys.argv  # the loop sees the marker's true image motion


def _deg(x):
    return round(math.degrees(x), 3)


def trace(job):
    env, seed, params = job
    task = "sequence" if env.endswith(".toml") else "target"
    env_cfg = env
    robot = dict(ROBOT)
    if NOHUNT:  # the motors' hunting off (as benchmarks/dither_bound.py)
        robot["hunting_mm"] = 0.0
    if robot:
        e = load_environment(env)
        env_cfg = e.model_copy(update={"robot": e.robot.model_copy(update=robot)})
    trial = Trial(
        TrialConfig(
            env=env_cfg,
            seed=seed,
            seconds=SECONDS,
            estimator="auto",
            estimator_params=params,
            task=task,
        )
    )
    est = trial.estimator
    st = {"probe": None}
    rows = []
    hist = []
    fuse, correct, advance = est._fuse, est._correct_angle, est._advance
    cur = {}

    def _advance():
        advance()
        cur["est0"] = est._psi

    def _correct(innov, p_prior, r_meas, rate):
        cur.update(innov=innov, p=p_prior, r=r_meas)
        return correct(innov, p_prior, r_meas, rate)

    def _fuse(pair):
        cur.clear()
        if FREEZE and pair.dithered and est._frame > 300:
            # --freeze: the reading is logged, not fused (the estimate stays the approach's)
            cur["est0"] = est._psi + est._omega * (est._frame - est._t_fuse)
            ok = False
        else:
            ok = fuse(pair)
        if est._frame <= 300 or st["probe"] is None or "est0" not in cur:
            return ok
        c, v = corr._cplx(pair.command_px), corr._cplx(pair.flow_px)
        ang = pair.angle_rad if pair.angle_rad is not None else cmath.phase(v / c)
        probe = st["probe"]
        row = {
            "t": round(est._frame / 30, 2),
            "kind": "dither" if pair.dithered else "move",
            "ok": ok,
            "gated": "r" not in cur,
            "read": _deg(wrap_angle(ang - probe)),
            "rfit": _deg(math.sqrt(pair.angle_var_rad2)) if pair.angle_var_rad2 else None,
            "est0": _deg(wrap_angle(cur["est0"] - probe)),
            "est1": _deg(wrap_angle(est._psi - probe)),
            "rate": round(math.degrees(est._omega) * 30, 4),
            "sdw": round(math.degrees(math.sqrt(est._var_w)) * 30, 4),
            "lam": round(est._dither_scale, 3),
        }
        if pair.dithered and len(hist) >= 60:
            # the dither's amplitudes and senses mid-way through the two cycles before it
            row["cycles"] = [hist[-45], hist[-15]]
        if "r" in cur:
            row.update(
                r=_deg(math.sqrt(cur["r"])),
                p=_deg(math.sqrt(cur["p"])),
                K=round(cur["p"] / (cur["p"] + cur["r"]), 4),
            )
        rows.append(row)
        return ok

    errs = {}

    def on_frame(step, truth):
        d = est.dither
        amp = getattr(d, "amplitude_px", None)
        if amp is not None:
            hist.append((d._cycle % 2, *np.round(amp, 3).tolist()))
        if truth.true_matrix is not None and np.all(np.isfinite(truth.true_matrix)):
            st["probe"] = polar_parts(truth.true_matrix)[0]
        if est._frame % 300 == 0 and st["probe"] is not None:
            # theta_hat's error every 10 s, as theta_hat_error_final_deg at the last frame
            errs[est._frame // 30] = _deg(wrap_angle(est.theta_hat_rad + st["probe"]))

    est._fuse, est._correct_angle, est._advance = _fuse, _correct, _advance
    if TRUEFLOW:
        # the tracker's flow replaced by the marker's true image motion since the last
        # frame (validity and quality kept): what the readings would be without the
        # tracker's errors
        track, last = trial.loop.tracker.update, {"px": None}

        def _update(frame, **kw):
            motion = track(frame, **kw)
            now = np.asarray(trial.sim.target_px(), dtype=np.float64)
            prev, last["px"] = last["px"], now
            if prev is None or not motion.valid:
                return motion
            return dataclasses.replace(motion, flow=now - prev)

        trial.loop.tracker.update = _update
    rec = trial.run(on_frame)
    final = _final_truth_fields(rec)["theta_hat_error_final_deg"]
    # the estimate's last offset from the probe, carried by the rate to the last frame
    psi_end = est._psi + est._omega * (est._frame - est._t_fuse)
    return {
        "env": env,
        "seed": seed,
        "params": params,
        "final_err": round(final, 3),
        "probe_last": _deg(st["probe"]),
        "psi_end": _deg(wrap_angle(psi_end - st["probe"])),
        "psi_fused": _deg(wrap_angle(est._psi - st["probe"])),
        "frames_since_fuse": est._frame - est._t_fuse,
        "err_every_10s": errs,
        "rows": rows,
    }


def _seeds(text):
    if "-" in text:
        a, b = text.split("-")
        return list(range(int(a), int(b) + 1))
    return [int(s) for s in text.split(",")]


if __name__ == "__main__":
    args = [a for a in sys.argv[1:] if a not in ("--freeze", "--true-flow", "--no-hunting")]
    out = None
    if "--out" in args:
        i = args.index("--out")
        out = args[i + 1]
        del args[i : i + 2]
    while "--robot" in args:
        i = args.index("--robot")
        key, value = args[i + 1].split("=")
        ROBOT[key] = float(value)
        del args[i : i + 2]
    if "--seconds" in args:
        i = args.index("--seconds")
        SECONDS = float(args[i + 1])
        del args[i : i + 2]
    env, seeds = args[0], _seeds(args[1])
    params = json.loads(args[2]) if len(args) > 2 else {}
    with mp.Pool(2) as pool:
        for res in pool.imap(trace, [(env, s, params) for s in seeds]):
            line = json.dumps(res)
            print(line[:200], flush=True)
            if out:
                with open(out, "a") as fh:
                    fh.write(line + "\n")
