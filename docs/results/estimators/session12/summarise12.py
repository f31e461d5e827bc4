"""Summaries of ``auto_trace12.py``'s records as docs/results.md's Session 12 quotes them.

``python summarise12.py TRACE.jsonl [...]`` (from this folder): per record, the final
errors (``theta_hat_error_final_deg``, deg), their mean and sd; the dither readings fused
after 20 s (|read| < 60 deg: the few 90 to 120 deg off, which the gate or a gain of 0.01
leave out, would swamp a mean) against the probe: their mean and its standard error, the
mean weighted by ``1 / rfit^2``, and the means per 10 s of the trial; the median gain;
with ``cycles`` logged, the regression of a reading on the imbalance of its two cycles'
energies, ``(E+ - E-) / (E+ + E-)`` (the sense-alternating circle cancels the lag's
rotation ``+-phi`` only when both senses weigh the same).
"""

import json
import sys

import numpy as np

for path in sys.argv[1:]:
    trials = [json.loads(line) for line in open(path)]
    final = np.array([t["final_err"] for t in trials])
    rows = [
        x
        for t in trials
        for x in t["rows"]
        if x["kind"] == "dither" and x["t"] >= 20 and abs(x["read"]) < 60
    ]
    fused = [x for x in rows if x.get("r") is not None]
    use = fused if fused else rows  # a --freeze record fuses none
    read = np.array([x["read"] for x in use])
    w = np.array([1.0 / x["rfit"] ** 2 if x["rfit"] else 0.0 for x in use])
    t = np.array([x["t"] for x in use])
    print(f"{path}: {len(trials)} trials, seeds {[tr['seed'] for tr in trials]}")
    print(
        f"  final {' '.join(f'{e:+.2f}' for e in final)}; mean {final.mean():+.2f} sd"
        f" {final.std(ddof=1):.2f}; |final| > 5: {(abs(final) > 5).sum()}"
    )
    print(
        f"  readings after 20 s ({'fused' if fused else 'logged, not fused'}): n {len(read)},"
        f" mean {read.mean():+.2f} se {read.std(ddof=1) / np.sqrt(len(read)):.2f},"
        f" 1/rfit^2-weighted {np.sum(w * read) / w.sum():+.2f}"
        + (f", median K {np.median([x['K'] for x in fused]):.2f}" if fused else "")
    )
    bins = []
    for lo in range(20, int(t.max()) + 1, 10):
        s = (t >= lo) & (t < lo + 10)
        if s.sum() > 1:
            se = read[s].std(ddof=1) / np.sqrt(s.sum())
            bins.append(f"{lo}-{lo + 10} s: {read[s].mean():+.2f} +- {se:.2f} (n {s.sum()})")
    print("  per 10 s: " + "; ".join(bins))
    if "err_every_10s" in trials[0]:
        keys = sorted(trials[0]["err_every_10s"], key=int)
        e = np.array([[tr["err_every_10s"][k] for k in keys] for tr in trials])
        print(
            "  error at "
            + ", ".join(
                f"{k} s: mean {m:+.2f} (|.|>5: {n})"
                for k, m, n in zip(keys, e.mean(0), (abs(e) > 5).sum(0), strict=True)
            )
        )
    cyc = [x for x in use if "cycles" in x]
    if cyc:
        imb = []
        for x in cyc:
            (s0, a0, b0), (s1, a1, b1) = x["cycles"]
            e0, e1 = a0 * a0 + b0 * b0, a1 * a1 + b1 * b1
            plus, minus = (e0, e1) if s0 == 0 else (e1, e0)
            imb.append((plus - minus) / (plus + minus))
        imb = np.array(imb)
        y = np.array([x["read"] for x in cyc])
        slope, icpt = np.polyfit(imb, y, 1)
        print(
            f"  cycle energy imbalance: mean {imb.mean():+.3f} sd {imb.std():.3f};"
            f" read = {slope:+.2f} imbalance {icpt:+.2f}, corr {np.corrcoef(imb, y)[0, 1]:+.3f}"
        )
