#!/usr/bin/env bash
# Evaluates every checkpoint of a campaign in closed loop, as the learning curve in
# BENCHMARKS.md was measured: each checkpoint on each SIZE, 50 trials with seed 11, one JSON
# line per (checkpoint, size) appended to OUT (lines already there are skipped, so it
# resumes), with the checkpoint's training and validation loss at its step.
#
#   scripts/eval-checkpoints.sh BIN_DIR CAMPAIGN_DIR OUT.jsonl SIZE...
#
# CAMPAIGN_DIR is ARTIFACTS/campaigns/ID (its checkpoints/ holds step-*.json and weights).
# Draw the curve with scripts/plot-learning-curve.py.
set -euo pipefail
bin=$1 dir=$2 out=$3
shift 3
for meta in $(ls "$dir"/checkpoints/*.json | sort); do
    step=$(basename "$meta" | sed -E 's/step-0*([0-9]+).*/\1/')
    for size in "$@"; do
        if grep -q "\"step\":$step,\"size\":\"$size\"" "$out" 2>/dev/null; then continue; fi
        r=$("$bin/pushgen-trainer" --threads 1 eval --checkpoint "$meta" --size "$size" \
            --trials 50 --seed 11 --json)
        python3 - "$step" "$size" "$meta" "$r" >>"$out" <<'PY'
import json, sys
step, size, meta, r = sys.argv[1:5]
r, m = json.loads(r), json.load(open(meta))
at = [p for p in m["losses"] if p["step"] == int(step)]
print(json.dumps({
    "step": int(step), "size": size, "successes": r["successes"], "trials": r["trials"],
    "success_rate": r["success_rate"], "ci95": r["success_ci95"], "travel": r["mean_travel_m"],
    "train_loss": at[0]["train"] if at else None,
    "validation_loss": at[0]["validation"] if at else None,
}, separators=(",", ":")))
PY
        tail -1 "$out"
    done
done
