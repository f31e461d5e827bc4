"""Replay ``auto``'s angle filter over a trace's readings with the rate zeroed (session 12).

``python replay12.py TRACE.jsonl``: for each trial of ``auto_trace12.py``'s output, the
fused readings after 10 s (``read``, ``r``, ``K``, ``rate`` as logged, deg against the
probe) are fused again in order, ``x <- x_prior + K (read - x_prior)``, from the first
row's ``est0``, three ways: ``logged`` (``x_prior`` carried by the logged rate: must give
the trial's own estimate), ``rate0`` (the same gains, the rate zeroed: what the rate's
carry adds) and ``rate0_var0`` (the rate and its variance zeroed: ``P^- = P + q Delta``
with ``q`` = ``dither_q_max_per_frame`` = 1e-6 rad^2 a frame, the gains recomputed from
the logged ``R``). The probe is taken as still between readings (no-bend's moves by
under 0.2 deg, session 11's ``probe_over_time.txt``), so only no-bend is replayed.
Prints per trial the final estimate against the probe (deg) each way and the median
gain, and the means over trials.
"""

import json
import math
import sys

import numpy as np

Q_RAD2 = 1e-6  # AutoParams.dither_q_max_per_frame, rad^2 per frame


def replay(rows, psi_end_frames):
    rows = [x for x in rows if x.get("r") is not None]
    if not rows:
        return None
    out = {}
    for way in ("logged", "rate0", "rate0_var0"):
        x = rows[0]["est0"] - (rows[0]["rate"] * 0)  # est0 already carried to the frame
        p_post = None
        t_prev = rows[0]["t"]
        gains = []
        for i, row in enumerate(rows):
            dt_frames = (row["t"] - t_prev) * 30.0
            rate = row["rate"] if way == "logged" else 0.0  # deg/s
            if i > 0:
                x = x + rate * (row["t"] - t_prev)
            if way == "rate0_var0":
                if p_post is None:
                    p_prior = row["p"] ** 2
                else:
                    p_prior = p_post + math.degrees(math.sqrt(Q_RAD2)) ** 2 * dt_frames
                k = p_prior / (p_prior + row["r"] ** 2)
                p_post = (1.0 - k) * p_prior
            else:
                k = row["K"]
            gains.append(k)
            x = x + k * (row["read"] - x)
            t_prev = row["t"]
        rate = rows[-1]["rate"] if way == "logged" else 0.0
        x = x + rate * psi_end_frames / 30.0
        out[way] = x
        out[way + "_K"] = float(np.median(gains))
    return out


if __name__ == "__main__":
    res = []
    for line in open(sys.argv[1]):
        r = json.loads(line)
        o = replay(r["rows"], r["frames_since_fuse"])
        if o is None:
            continue
        res.append((r["psi_end"], o))
        print(
            f"{r['env']} s{r['seed']}: trial {r['psi_end']:+.2f}  logged {o['logged']:+.2f}"
            f"  rate0 {o['rate0']:+.2f}  rate0_var0 {o['rate0_var0']:+.2f}"
            f"  (median K {o['logged_K']:.2f} -> {o['rate0_var0_K']:.2f})"
        )
    for way in ("logged", "rate0", "rate0_var0"):
        v = np.array([o[way] for _, o in res])
        print(
            f"mean {way}: {v.mean():+.2f} (sd {v.std(ddof=1):.2f}, |.| > 5: {(abs(v) > 5).sum()})"
        )
    print(f"mean trial: {np.mean([p for p, _ in res]):+.2f}")
