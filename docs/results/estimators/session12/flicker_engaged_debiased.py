"""tests/test_keep_learning.py's engagement loop with ``Dither._engagement`` deciding on the
debiased excursions (a monkeypatch, not kept; session 12's experiments.md): per seed 0 to
2, the fraction of cycles engaged after the first and the flag's changes.

Run from the repository root: ``PYTHONPATH=src python
docs/results/estimators/session12/flicker_engaged_debiased.py OPTIONS_JSON``.
"""

import json
import math
import sys

import numpy as np

sys.path.insert(0, "tests")
import continuum_servo.excitation as ex
from continuum_servo.correction import AutoParams
from test_keep_learning import _after_first_engagement, _engaged_per_cycle


def _engagement(self):
    if len(self._recent) < 2:
        return False
    prm = self.params
    e = np.mean([np.sqrt(np.maximum(r[0] ** 2 - r[1] ** 2, 0.0)) for r in self._recent], axis=0)
    noise = float(np.mean([r[1] for r in self._recent])) / math.sqrt(2.0)
    factor = prm.engage_noise_factor
    if self._circle_engaged and prm.release_noise_factor is not None:
        factor = prm.release_noise_factor
    return bool(np.min(e) >= max(prm.target_px / 3.0, factor * noise))


ex.Dither._engagement = _engagement
opts = json.loads(sys.argv[1])
params = AutoParams().dither.model_copy(update=opts)
out = []
for seed in range(3):
    e = _after_first_engagement(_engaged_per_cycle(ex.Dither(params), seed))
    out.append((round(float(e.mean()), 2), int(np.count_nonzero(np.diff(e)))))
print("engagement on debiased", opts, out)
