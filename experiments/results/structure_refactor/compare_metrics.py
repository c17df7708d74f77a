"""Compare the metrics.csv of two run folders (``same_seeds.sh`` outputs), timing columns aside.

python compare_metrics.py BEFORE AFTER
"""

import csv
import pathlib
import sys

TIMING = {"wall_s", "update_s", "fit_s", "rollout_s"}
a, b = map(pathlib.Path, sys.argv[1:3])
ok = True
for d in sorted(p.name for p in a.iterdir() if p.is_dir()):
    fa, fb = a / d / "metrics.csv", b / d / "metrics.csv"
    if not fb.exists():
        print(f"{d}: missing after")
        ok = False
        continue
    ra, rb = list(csv.DictReader(open(fa))), list(csv.DictReader(open(fb)))
    keys = [k for k in ra[0] if k not in TIMING]
    diff = [
        (i, k, x[k], y.get(k))
        for i, (x, y) in enumerate(zip(ra, rb))
        for k in keys
        if x[k] != y.get(k)
    ]
    extra = set(rb[0]) - set(ra[0])
    same = len(ra) == len(rb) and not diff
    ok &= same
    verdict = "IDENTICAL" if same else "DIFFERENT"
    print(
        f"{d}: {len(ra)} rows, {len(keys)} columns compared: {verdict}"
        + (f" first diffs {diff[:3]}" if diff else "")
        + (f" new columns {sorted(extra)}" if extra else "")
    )
print("ALL IDENTICAL" if ok else "SOME DIFFER")
