"""tests/test_take_up.py's closed loop (12 s, a play per tendon, 0.35 px jitter) with auto's
variants of session 12 (main 38e0dbf's code): the final theta_hat error per roll (deg), one
line per variant (the test asks at most 4 deg).

Run from the repository root:
``PYTHONPATH=src python docs/results/estimators/session12/take_up_toy12.py``.
"""

import sys

import numpy as np

sys.path.insert(0, "tests")
from continuum_servo.adaptation import make_estimator
from test_take_up import BENDS, _Pairs, _servo

ROLLS = np.radians([-150.0, -60.0, 30.0, 120.0, 170.0])
ALL = {"centre_circle": True, "start_band_fraction": 0.4, "debias_noise": True}
VARIANTS = {
    "main": {},
    "deb_cc_f04_rate": {"dither_rate": True, "dither": ALL},
    "rate": {"dither_rate": True},
    "cc_rate": {"dither_rate": True, "dither": {"centre_circle": True}},
}
for label, kw in VARIANTS.items():
    for bend in sorted(BENDS):
        widths, ramp, gain = BENDS[bend]
        errors = [
            _servo(make_estimator("auto", **kw), _Pairs(r, gain, widths, ramp), seed)
            for seed, r in enumerate(ROLLS)
        ]
        print(label, bend, [round(e, 2) for e in errors], flush=True)
