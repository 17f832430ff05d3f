#!/usr/bin/env bash
# Why a campaign's learned policy fails, as BENCHMARKS.md ("Why the learned policy fails")
# measured it: `pushgen-trainer failures` on every size of the campaign's Table I, with the MDP
# expert of that size (the campaign's own for a training size; for a novel size one built by
# `pushgen expert build` with the default MDP into EXPERTS_DIR/SIZE, if not there yet), one
# JSON object per size appended to OUT.jsonl (sizes already there are skipped).
#
#   scripts/analyse-failures.sh BIN_DIR CAMPAIGN_DIR EXPERTS_DIR OUT.jsonl [TRIALS [SEED]]
#
# CAMPAIGN_DIR is ARTIFACTS/campaigns/ID (its report/table1.json lists the sizes, its
# checkpoint is the one the table's learned column names, unless FAILURES_CHECKPOINT names
# another, e.g. a DAgger campaign's round-0 checkpoint). TRIALS defaults to 500, SEED to 11.
# Summarise with scripts/summarise-failures.py OUT.jsonl.
set -euo pipefail
bin=$1 campaign=$2 experts=$3 out=$4 trials=${5:-500} seed=${6:-11}
root=$(dirname "$(dirname "$campaign")")
ckpt=${FAILURES_CHECKPOINT:-}
[[ -n $ckpt ]] || ckpt=$(python3 - "$campaign/report/table1.json" "$root" "$campaign" <<'PY'
import json, sys
t = json.load(open(sys.argv[1]))
c = [c for c in t["lineage"]["columns"] if c["policy"] == "learned"][0]
key = [a["key"] for a in c["built_from"] if a["kind"] == "checkpoint_meta"][0]
# Keys are below the campaign's prefix (reports before 2026-12-17 gave them whole).
print((sys.argv[2] if key.startswith("campaigns/") else sys.argv[3]) + "/" + key)
PY
)
python3 - "$campaign/report/table1.json" <<'PY' | while read -r split size; do
import json, sys
for r in json.load(open(sys.argv[1]))["rows"]:
    if r["policy"] == "learned" and r["size_cm"] is not None:
        print(r["split"], "%gx%g" % tuple(r["size_cm"]))
PY
    if grep -q "\"size\":\"$size\"" "$out" 2>/dev/null; then continue; fi
    if [[ $split == training ]]; then
        expert="$campaign/experts/$size/expert.pge"
    else
        expert="$experts/$size/expert.bin"
        if [[ ! -f $expert ]]; then
            "$bin/pushgen" expert build --size "$size" --out "$experts/$size" >&2
        fi
    fi
    r=$("$bin/pushgen-trainer" failures --checkpoint "$ckpt" --size "$size" \
        --trials "$trials" --seed "$seed" --expert "$expert" --json)
    python3 -c 'import json,sys; r=json.loads(sys.argv[3]); r["split"]=sys.argv[1]; r["size"]=sys.argv[2]; print(json.dumps(r, separators=(",",":")))' \
        "$split" "$size" "$r" >>"$out"
    echo "$split $size: $(tail -1 "$out" | python3 -c 'import json,sys; r=json.load(sys.stdin); print(r["failures"], "of", r["trials"], r["by_mode"])')" >&2
done
