"""Per cycle of tests/test_keep_learning.py's engagement loop: the flag, each axis's raw and
debiased excursion, the lock-in noise and the amplitude (session 12).

Run from the repository root: ``PYTHONPATH=src python
docs/results/estimators/session12/flicker_trace.py OPTIONS_JSON SEED`` (OPTIONS: fields of
``auto``'s ``DitherParams``).
"""

import json
import sys

import numpy as np

sys.path.insert(0, "tests")
from continuum_servo.correction import AutoParams
from continuum_servo.excitation import Dither
from test_keep_learning import _engaged_per_cycle

opts = json.loads(sys.argv[1])
seed = int(sys.argv[2])
d = Dither(AutoParams().dither.model_copy(update=opts))
end = d._end_cycle
rows = []


def ec():
    a0 = None if d.amplitude_px is None else d.amplitude_px.copy()
    end()
    if d.last_axis_excursion_px is not None and a0 is not None:
        e = d.last_axis_excursion_px
        n = d.last_noise_px
        deb = np.sqrt(np.maximum(e**2 - n**2, 0))
        rows.append(
            f"c{d._cycle:3d} eng {int(d.engaged)} raw {np.round(e, 2)} n {n:.2f}"
            f" deb {np.round(deb, 2)} A {np.round(a0, 2)}->{np.round(d.amplitude_px, 2)}"
        )


d._end_cycle = ec
_engaged_per_cycle(d, seed)
print("\n".join(rows))
