#!/usr/bin/env python3
"""Summarises `scripts/analyse-failures.sh` output (one JSON object per size) as the Markdown
tables of BENCHMARKS.md: failures per size by mode, and where the policy first departed from
the expert.

    python3 scripts/summarise-failures.py OUT.jsonl
"""
import json
import statistics
import sys

MODES = ["policy_error", "out_of_view", "overshot", "stuck", "oscillating", "wrong_way",
         "slow_progress"]
# Half the spacing of the 1 cm actions: a push this far from every action lies between two.
BETWEEN_ACTIONS_M = 0.005


def main(path):
    rows = [json.loads(line) for line in open(path) if line.strip()]
    rows.sort(key=lambda r: (r["split"] != "training", r["size_cm"]))
    print("| split | size | trials | failed | " + " | ".join(MODES) + " |")
    print("| --- | --- | --- | --- | " + " | ".join("---" for _ in MODES) + " |")
    totals = {}
    for r in rows:
        t = totals.setdefault(r["split"], {"trials": 0, "failures": 0, **{m: 0 for m in MODES}})
        t["trials"] += r["trials"]
        t["failures"] += r["failures"]
        for m in MODES:
            t[m] += r["by_mode"][m]
        print(f"| {r['split']} | {r['size']} | {r['trials']} | {r['failures']} | "
              + " | ".join(str(r["by_mode"][m]) for m in MODES) + " |")
    for split, t in totals.items():
        print(f"| **{split}** | **all** | {t['trials']} | **{t['failures']}** | "
              + " | ".join(str(t[m]) for m in MODES) + " |")
    print()
    diags = [(r["split"], r["size"], d) for r in rows for d in r["diagnoses"]]
    dep = [d["departure"] for _, _, d in diags if d["departure"]]
    print(f"Failed trials: {len(diags)}; with a departure from the expert: {len(dep)}")
    if dep:
        steps = [p["step"] for p in dep]
        print(f"- first departure at push: median {statistics.median(steps)}, "
              f"at the first push {sum(s == 0 for s in steps)}, "
              f"within the first 5 pushes {sum(s < 5 for s in steps)}")
        between = sum(p["off_action_m"] > BETWEEN_ACTIONS_M for p in dep)
        print(f"- departures whose push lies between actions (> {BETWEEN_ACTIONS_M * 1000:.0f} mm "
              f"from every action's displacement): {between} of {len(dep)}")
        pairs = {}
        for p in dep:
            k = (p["expert_action"], p["nearest_action"])
            pairs[k] = pairs.get(k, 0) + 1
        top = sorted(pairs.items(), key=lambda kv: -kv[1])[:6]
        print("- expert's action -> policy's nearest action at the first departure: "
              + ", ".join(f"{e} -> {n} ({c})" for (e, n), c in top))
        gaps = [p["q_gap"] for p in dep]
        print(f"- Q gap at the first departure: median {statistics.median(gaps):.3f}, "
              f"max {max(gaps):.3f}")
    share = [d["departures"] / max(d["pushes"], 1) for _, _, d in diags]
    if share:
        print(f"- share of a failed trial's pushes nearer another action than the expert's: "
              f"median {statistics.median(share):.2f}")
    pushes = [d["pushes"] for _, _, d in diags]
    if pushes:
        print(f"- pushes in a failed trial: median {statistics.median(pushes)}")


if __name__ == "__main__":
    main(sys.argv[1])
