"""Each fused dither reading of one ``auto`` trial with its context (session 11).

Run from the repository root: ``PYTHONPATH=src python .../readings_context.py ENV SEED
[PARAMS_JSON]``; one JSON line per fused dither reading after 10 s: ``t`` (s), ``read``
(deg against the probe at the time), ``play`` (whether the fit chose a play model over
the lag model), ``amp`` (the dither's amplitudes, px of command), ``tip`` (the marker's
true image position, px), ``psi`` (the estimate against the probe, deg, after the
reading), ``rate`` (deg/s).
"""

import cmath
import json
import math
import sys

import numpy as np

import continuum_servo.correction as corr
from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.geometry import polar_parts, wrap_angle

env, seed = sys.argv[1], int(sys.argv[2])
params = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
trial = Trial(
    TrialConfig(env=env, seed=seed, seconds=70, estimator="auto", estimator_params=params)
)
est = trial.estimator
state = {"probe": None, "play": None, "tip": None}
play_design, fuse = corr._play_design, est._fuse


def _play(d, y):
    x, played = play_design(d, y)
    state["play"] = bool(played)
    return x, played


def _fuse(pair):
    ok = fuse(pair)
    if ok and pair.dithered and est._frame > 300 and state["probe"] is not None:
        ang = pair.angle_rad
        if ang is None:
            ang = cmath.phase(corr._cplx(pair.flow_px) / corr._cplx(pair.command_px))
        row = {
            "t": round(est._frame / 30, 2),
            "read": round(math.degrees(wrap_angle(ang - state["probe"])), 2),
            "play": state["play"],
            "amp": est.dither.amplitude_px.round(2).tolist(),
            "tip": state["tip"],
            "psi": round(math.degrees(wrap_angle(est._psi - state["probe"])), 2),
            "rate": round(math.degrees(est.rate_rad_per_frame) * 30, 4),
        }
        print(json.dumps(row), flush=True)
    return ok


def on_frame(step, truth):
    if truth.true_target_px is not None:
        state["tip"] = np.round(truth.true_target_px, 2).tolist()
    if truth.true_matrix is not None and np.all(np.isfinite(truth.true_matrix)):
        state["probe"] = polar_parts(truth.true_matrix)[0]


corr._play_design = _play
est._fuse = _fuse
trial.run(on_frame)
