import collections
import json
import sys

rows = [json.loads(line) for line in open(sys.argv[1])]
by = collections.defaultdict(list)
for r in rows:
    by[(r["label"], r["task"])].append(r)
for (label, task), rs in by.items():
    rs.sort(key=lambda r: (r["env"], r["seed"]))
    s02 = [r for r in rs if r["seed"] <= 2]

    def cnt(rr, f):
        return sum(f(r) for r in rr)

    def ok_err(r):
        return abs(r["err"]) <= 5

    def ok_std(r):
        return r["std10"] <= 1

    errs, stds = [abs(r["err"]) for r in rs], [r["std10"] for r in rs]
    head = f"{label:28s} {task:8s} n={len(rs):2d}"
    seeds02 = f"s0-2: err<=5 {cnt(s02, ok_err)}/{len(s02)} std<=1 {cnt(s02, ok_std)}/{len(s02)}"
    every = f"all: err {cnt(rs, ok_err)}/{len(rs)} std {cnt(rs, ok_std)}/{len(rs)}"
    worst = f"max|err| {max(errs):.2f} max std {max(stds):.2f}"
    mean = f"mean|err| {sum(errs) / len(rs):.2f} mean std {sum(stds) / len(rs):.2f}"
    print(f"{head} | {seeds02} | {every} {worst} {mean}")
    if "-v" in sys.argv:
        print(
            "   ",
            " ".join(f"{r['env'][:3]}{r['seed']}:{r['err']:+.1f}/{r['std10']:.2f}" for r in rs),
        )
