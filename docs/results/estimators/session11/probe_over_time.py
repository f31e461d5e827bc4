"""The probe's polar rotation (deg) at 10, 30, 50 and 70 s of main's auto on no-bend, seeds 0 to 2
(record probe_over_time.txt; run from the repository root with PYTHONPATH=src)."""

import math

import numpy as np

from continuum_servo.experiments.trial import Trial, TrialConfig
from continuum_servo.geometry import polar_parts

for seed in (0, 1, 2):
    tr = Trial(TrialConfig(env="no-bend", seed=seed, seconds=70, estimator="auto"))
    probes = []

    def cb(s, t, probes=probes):
        if t.true_matrix is not None and np.all(np.isfinite(t.true_matrix)):
            probes.append(math.degrees(polar_parts(t.true_matrix)[0]))

    tr.run(cb)
    p = np.array(probes)
    n = len(p)
    print(
        seed,
        "probe deg at 10, 30, 50, 70 s:",
        [round(float(p[min(int(n * f), n - 1)]), 2) for f in (1 / 7, 3 / 7, 5 / 7, 1.0)],
    )
