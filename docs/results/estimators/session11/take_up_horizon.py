"""take_up_toy.py's one-bend case at roll -150 deg, seed 0, for longer loops: the final
theta_hat error (deg) of main and of the candidate default after 12, 20, 30 and 60 s.

Run from the repository root:
``PYTHONPATH=src python docs/results/estimators/session11/take_up_horizon.py``.
"""

import sys

import numpy as np

sys.path.insert(0, "tests")
from continuum_servo.adaptation import make_estimator
from test_take_up import BENDS, _Pairs, _servo

ALL = {"centre_circle": True, "start_band_fraction": 0.4, "debias_noise": True}
widths, ramp, gain = BENDS["one-bend"]
for frames in (360, 600, 900, 1800):
    for label, kw in (("main", {}), ("candidate", {"dither_rate": True, "dither": ALL})):
        plant = _Pairs(np.radians(-150.0), gain, widths, ramp)
        e = _servo(make_estimator("auto", **kw), plant, 0, frames=frames)
        print(frames / 30, "s", label, round(e, 2), flush=True)
