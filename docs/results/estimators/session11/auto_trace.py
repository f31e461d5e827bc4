import cmath
import json
import math
import sys

import numpy as np

import continuum_servo.correction as corr
from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.geometry import polar_parts, wrap_angle


def trace(env, seed, params):
    task = "sequence" if env.endswith(".toml") else "target"
    trial = Trial(
        TrialConfig(
            env=env, seed=seed, seconds=70, estimator="auto", estimator_params=params, task=task
        )
    )
    st = {"probe": None, "frame": 0}
    rows = []
    fuse, corr_angle = corr.AutoEstimator._fuse, corr.AutoEstimator._correct_angle
    cur = {}

    def ca(self, innov, p_prior, r_meas, rate, r_rate=None):
        cur.update(innov=innov, p=p_prior, r=r_meas)
        return corr_angle(self, innov, p_prior, r_meas, rate)

    def f(self, pair):
        cur.clear()
        psi0 = self._psi
        ok = fuse(self, pair)
        if pair.dithered and st["probe"] is not None:
            c, v = corr._cplx(pair.command_px), corr._cplx(pair.flow_px)
            ang = pair.angle_rad if pair.angle_rad is not None else cmath.phase(v / c)
            rows.append(
                {
                    "t": round(self._frame / 30, 2),
                    "ok": ok,
                    "read": round(math.degrees(wrap_angle(ang - st["probe"])), 1),
                    "est0": round(math.degrees(wrap_angle(psi0 - st["probe"])), 2),
                    "est1": round(math.degrees(wrap_angle(self._psi - st["probe"])), 2),
                    "sdR": round(math.degrees(math.sqrt(cur["r"])), 1) if "r" in cur else None,
                    "sdRfit": round(math.degrees(math.sqrt(pair.angle_var_rad2)), 1)
                    if pair.angle_var_rad2
                    else None,
                    "K": round(cur["p"] / (cur["p"] + cur["r"]), 3) if "r" in cur else None,
                    "lam": round(self._dither_scale, 2),
                    "n": getattr(self, "_n_lam", None),
                    "sdw": round(math.degrees(math.sqrt(self._var_w)) * 30, 3),
                    "rate": round(math.degrees(self._omega) * 30, 4),
                }
            )
        return ok

    def on_frame(step, truth):
        if truth.true_matrix is not None and np.all(np.isfinite(truth.true_matrix)):
            st["probe"] = polar_parts(truth.true_matrix)[0]

    corr.AutoEstimator._fuse, corr.AutoEstimator._correct_angle = f, ca
    try:
        trial.run(on_frame)
    finally:
        corr.AutoEstimator._fuse, corr.AutoEstimator._correct_angle = fuse, corr_angle
    return rows


if __name__ == "__main__":
    env, seed = sys.argv[1], int(sys.argv[2])
    params = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
    for r in trace(env, seed, params):
        print(json.dumps(r))
