"""When ``auto``'s dither first runs and engages (session 10's record; paper task, 70 s).

Run from the repository root: ``python .../auto_engage.py [AUTO_PARAMS_JSON]``; one JSON
line per preset and seed 0 to 2: the first frame (s) the dither ran, the take-up model's
width then (px), the amplitudes then and at the first engaged frame, the frames engaged.
"""

import json
import multiprocessing as mp
import sys

from continuum_servo.experiments.trial import Trial, TrialConfig


def run(job):
    env, seed, params = job
    cfg = TrialConfig(env=env, seed=seed, seconds=70, estimator="auto", estimator_params=params)
    tr = Trial(cfg)
    est = tr.estimator
    log = {"first_active": None, "width_at_active": None, "first_engaged": None, "eng_frames": 0}
    n = [0]

    def cb(s, t):
        n[0] += 1
        d = est.dither
        if d.active and log["first_active"] is None:
            log["first_active"] = n[0] / 30
            log["width_at_active"] = est._window.play.width_px
            amp = d.amplitude_px
            log["amp_at_active"] = None if amp is None else amp.round(2).tolist()
        if d.engaged and log["first_engaged"] is None:
            log["first_engaged"] = round(n[0] / 30, 2)
            log["amp_at_engaged"] = d.amplitude_px.round(2).tolist()
        log["eng_frames"] += int(d.engaged)

    tr.run(cb)
    amp_end = est.dither.amplitude_px.round(2).tolist()
    log.update(env=env, seed=seed, width_end=est._window.play.width_px, amp_end=amp_end)
    return log


if __name__ == "__main__":
    params = json.loads(sys.argv[1]) if len(sys.argv) > 1 else {}
    jobs = [(e, s, params) for e in ("no-bend", "one-bend", "two-bend") for s in range(3)]
    with mp.Pool(2) as p:
        for r in p.imap(run, jobs):
            print(json.dumps(r), flush=True)
