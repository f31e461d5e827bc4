"""The dither's amplitude, excursion and engagement per cycle of one auto trial (70 s).

Run from the repository root: ``PYTHONPATH=src python .../dither_trace.py ENV SEED [PARAMS]``.
"""

import json
import sys

from continuum_servo.experiments.trial import Trial, TrialConfig

env, seed = sys.argv[1], int(sys.argv[2])
params = json.loads(sys.argv[3]) if len(sys.argv) > 3 else {}
tr = Trial(TrialConfig(env=env, seed=seed, seconds=70, estimator="auto", estimator_params=params))
est = tr.estimator
n = [0]
last = {"cyc": None, "active": False}


def cb(s, t):
    n[0] += 1
    d = est.dither
    if d.active != last["active"]:
        print(
            f"{n[0] / 30:6.2f} active={d.active} "
            f"amp={None if d.amplitude_px is None else d.amplitude_px.round(2)} "
            f"w={est._window.play.width_px}"
        )
        last["active"] = d.active
    if d._cycle != last["cyc"] and d.active:
        last["cyc"] = d._cycle
        e = d.last_axis_excursion_px
        print(
            f"{n[0] / 30:6.2f} cyc={d._cycle} amp={d.amplitude_px.round(2)} "
            f"E={None if e is None else e.round(2)} eng={d.engaged}"
        )


tr.run(cb)
