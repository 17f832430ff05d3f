#!/usr/bin/env python3
"""Summarise scripts/robustness.sh's OUT.jsonl as the Markdown table BENCHMARKS.md shows:
per condition and policy, successes / trials on each split with the Wilson 95% interval, mean
travel, and the change in success points against the nominal world."""
import json
import math
import sys
from collections import defaultdict


def wilson(k, n, z=1.959964):
    if n == 0:
        return (0.0, 1.0)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


rows = [json.loads(l) for l in open(sys.argv[1]) if l.strip()]
cells = defaultdict(lambda: [0, 0, 0.0, 0])  # successes, trials, travel sum, travel count
for r in rows:
    c = cells[(r["condition"], r["policy"], r["split"])]
    c[0] += r["successes"]
    c[1] += r["trials"]
    if r["mean_travel_m"] is not None:
        c[2] += r["mean_travel_m"] * r["successes"]
        c[3] += r["successes"]
order = ["nominal", "mu_table_0.7", "mu_table_1.3", "mu_finger_0.7", "mu_finger_1.3",
         "mass_0.5", "mass_2", "com_along_0.5", "com_across_0.5", "kinect_noise",
         "randomised", "randomised_with_sensor"]
print("| condition | policy | training sizes | novel sizes | change vs nominal (points) |")
print("| --- | --- | --- | --- | --- |")
for cond in order:
    for policy in ["learned", "expert", "baseline"]:
        if not any(cells[(cond, policy, sp)][1] for sp in ["training", "novel"]):
            continue
        out = []
        change = []
        for split in ["training", "novel"]:
            k, n, ts, tn = cells[(cond, policy, split)]
            if n == 0:
                out.append("-")
                continue
            lo, hi = wilson(k, n)
            travel = f"{ts / tn:.2f} m" if tn else "-"
            out.append(f"{k}/{n} = {k / n:.3f} [{lo:.2f}, {hi:.2f}] / {travel}")
            k0, n0 = cells[("nominal", policy, split)][:2]
            if n0:
                change.append(f"{100 * (k / n - k0 / n0):+.1f}")
        print(f"| {cond} | {policy} | {out[0]} | {out[1]} | {' / '.join(change)} |")
