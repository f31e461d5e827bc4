"""tests/test_keep_learning.py's engagement toy (a 16 px play at gain 0.7, 0.5 px jitter, 90
cycles) with the session 11 options, re-run in session 12 on main 38e0dbf's code (the last:
deb_cc_f04_rate's dither): per seed 0 to 2, the fraction of cycles engaged after the first
and the number of changes of the flag (the test asks >= 0.6 and <= 4).

Run from the repository root: ``PYTHONPATH=src python
docs/results/estimators/session12/flicker_toy12.py``.
"""

import sys

import numpy as np

sys.path.insert(0, "tests")
from continuum_servo.correction import AutoParams
from continuum_servo.excitation import Dither
from test_keep_learning import _after_first_engagement, _engaged_per_cycle

for opts in (
    {},
    {"debias_noise": True},
    {"centre_circle": True},
    {"debias_noise": True, "centre_circle": True},
    {"debias_noise": True, "centre_circle": True, "start_band_fraction": 0.4},
):
    params = AutoParams().dither.model_copy(update=opts)
    out = []
    for seed in range(3):
        e = _after_first_engagement(_engaged_per_cycle(Dither(params), seed))
        out.append((round(float(e.mean()), 2), int(np.count_nonzero(np.diff(e)))))
    print(opts, out, flush=True)
