"""Summarise variants12.jsonl (``auto_eval11.py``'s rows) by label and seed set.

``python sum12.py [LABEL ...]`` from this folder: per label and seed set (0-2, 3-5, 6-9,
0-9), the paper task's ``|err| <= 5`` and ``std10 <= 1`` counts (with the worst), the
bent trials converged and their median ``t_conv``, the creeping roll's final errors
(``drift``) and item 5's worst ``local_max`` (``bound``).
"""

import json
import sys

import numpy as np

rows = [json.loads(line) for line in open("variants12.jsonl")]
labels = sys.argv[1:] or list(dict.fromkeys(r["label"] for r in rows))
SETS = {"0-2": {0, 1, 2}, "3-5": {3, 4, 5}, "6-9": {6, 7, 8, 9}, "0-9": set(range(10))}
for lab in labels:
    print(f"{lab}: {json.dumps(next(r['params'] for r in rows if r['label'] == lab))}")
    for name, seeds in SETS.items():
        rs = [r for r in rows if r["label"] == lab and r["seed"] in seeds]
        t = [r for r in rs if r["task"] == "target"]
        d = [r for r in rs if r["task"] == "drift"]
        b = [r for r in rs if r["task"] == "bound"]
        if not t:
            continue
        bad_e = [f"{r['env']} s{r['seed']} {r['err']:+.2f}" for r in t if abs(r["err"]) > 5]
        bad_s = [f"{r['env']} s{r['seed']} {r['std10']:.2f}" for r in t if r["std10"] > 1]
        bent = [r for r in t if r["env"] != "no-bend"]
        tc = {
            e: float(np.median([r["t_conv"] for r in bent if r["env"] == e]))
            for e in ("one-bend", "two-bend")
        }
        line = (
            f"  seeds {name}: err<=5 {len(t) - len(bad_e)}/{len(t)} {bad_e};"
            f" std<=1 {len(t) - len(bad_s)}/{len(t)} {bad_s};"
            f" bent converged {sum(r['conv'] for r in bent)}/{len(bent)},"
            f" median t_conv one {tc['one-bend']:.2f} two {tc['two-bend']:.2f}"
        )
        if d:
            errs = " ".join(f"{r['err']:+.2f}" for r in d)
            line += f"; drift {errs}"
            line += f" (pe {min(r['pe_mean'] for r in d):.3f}-{max(r['pe_mean'] for r in d):.3f})"
        if b:
            worst = max(b, key=lambda r: r["local_max"])
            line += f"; item 5 worst {worst['local_max']:.3f} ({worst['env']} s{worst['seed']})"
            line += f", > 1 px: {sum(r['local_max'] > 1 for r in b)}/{len(b)}"
        print(line)
