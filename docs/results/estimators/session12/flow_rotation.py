"""The rotation and scale of the tracker's flow against the marker's true image motion.

Per trial (auto, 70 s): the complex Procrustes ratio sum conj(d) f / sum |d|^2 of the flow f
against the true motion d (the marker's true position's frame differences), before 5 s
and after 10 s.
"""

import cmath
import math

import numpy as np

from continuum_servo.experiments.trial import Trial, TrialConfig

for env in ("no-bend", "one-bend", "two-bend"):
    for seed in (0, 1):
        tr = Trial(TrialConfig(env=env, seed=seed, seconds=70, estimator="auto"))
        rec = tr.run()
        f = rec.flow_px[1:]
        d = np.diff(rec.true_target_px, axis=0)
        ok = np.all(np.isfinite(f), 1) & np.all(np.isfinite(d), 1) & (np.abs(f).sum(1) > 0)
        t = rec.t_s[1:]
        out = f"{env} s{seed}"
        for name, sel in (("t<5", t < 5), ("t>10", t > 10)):
            s = ok & sel
            fc = f[s, 0] + 1j * f[s, 1]
            dc = d[s, 0] + 1j * d[s, 1]
            m = np.sum(np.conj(dc) * fc) / np.sum(np.abs(dc) ** 2)
            out += f"  {name}: rot {math.degrees(cmath.phase(m)):+.2f} deg scale {abs(m):.3f}"
        print(out, flush=True)
