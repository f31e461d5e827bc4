"""Summarise variants.jsonl by label (from the repository root): counts and per-trial columns."""

import json
import sys

rows = [json.loads(line) for line in open("docs/results/estimators/session11/variants.jsonl")]
labels = sys.argv[1:] or sorted({r["label"] for r in rows}, key=[r["label"] for r in rows].index)
for lab in labels:
    rs = [r for r in rows if r["label"] == lab]
    t = [r for r in rs if r["task"] == "target"]
    d = [r for r in rs if r["task"] == "drift"]
    b = [r for r in rs if r["task"] == "bound"]
    ne = sum(abs(r["err"]) <= 5 for r in t)
    ns = sum(r["std10"] <= 1 for r in t)
    print(
        f"{lab}: err<=5 {ne}/{len(t)} std<=1 {ns}/{len(t)} | err "
        + " ".join(f"{r['err']:.2f}" for r in t)
    )
    print(
        "   std "
        + " ".join(f"{r['std10']:.2f}" for r in t)
        + " | first_eng "
        + " ".join(str(r["first_eng"]) for r in t)
        + " | reads "
        + " ".join(str(r["reads"]) for r in t)
    )
    print(
        "   dist "
        + " ".join((f"{r['dist']:.2f}" if "dist" in r else "-") for r in t)
        + " tconv "
        + " ".join(f"{r['t_conv']:.2f}" for r in t)
    )
    if d:
        print(
            "   drift err "
            + " ".join(f"{r['err']:.2f}" for r in d)
            + " pe "
            + " ".join(str(r["pe_mean"]) for r in d)
            + " reads "
            + " ".join(str(r["reads"]) for r in d)
        )
    if b:
        print(
            "   local_max "
            + " ".join(f"{r['local_max']:.3f}" for r in b)
            + f"  max {max(r['local_max'] for r in b):.3f}"
        )
