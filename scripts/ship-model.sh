#!/usr/bin/env bash
# Ships a campaign's learned policy in the repository, as `models/paper/` and
# `models/paper-randomised/` were made:
#
#   scripts/ship-model.sh BIN_DIR CAMPAIGN_DIR [MODEL_DIR]
#
# CAMPAIGN_DIR is ARTIFACTS/campaigns/ID of a finished campaign that trained (for example
# `pushgen-data/artifacts/campaigns/ID` after `PUSHGEN_PRESET=paper bash scripts/main.sh`);
# BIN_DIR holds `pushgen-trainer` (target/release). MODEL_DIR defaults to models/paper.
#
# It copies, byte for byte, the checkpoint that the campaign's Table I names for its learned
# column (checkpoint.json + checkpoint.safetensors), the campaign's report/spec.toml,
# report/table1.json and report/table1.md; then evaluates the copied checkpoint on every size
# of the table (50 trials, seed 1, the protocol of `pushgen-trainer eval`) and writes
# provenance.json: the campaign id, the sha256s of spec, dataset and checkpoint, and those
# rows, which `trainer/tests/shipped_model.rs` reproduces (the rows marked checked_by_test).
set -euo pipefail
bin=$1 campaign=$2 out=${3:-models/paper}
mkdir -p "$out"
python3 - "$campaign" "$out" <<'PY'
import json, shutil, sys, pathlib
campaign, out = pathlib.Path(sys.argv[1]), pathlib.Path(sys.argv[2])
root = campaign.parent.parent  # ARTIFACTS
table = json.loads((campaign / "report/table1.json").read_text())
learned = [c for c in table["lineage"]["columns"] if c["policy"] == "learned"]
if not learned:
    sys.exit(f"{campaign}: its Table I has no learned column (did the campaign train?)")
files = {a["kind"]: a for a in learned[0]["built_from"]}
# Keys are below the campaign's prefix (reports before 2026-12-17 gave them whole).
path = lambda key: root / key if key.startswith("campaigns/") else campaign / key
shutil.copyfile(path(files["checkpoint_meta"]["key"]), out / "checkpoint.json")
shutil.copyfile(path(files["checkpoint"]["key"]), out / "checkpoint.safetensors")
for name in ["spec.toml", "table1.json", "table1.md"]:
    shutil.copyfile(campaign / "report" / name, out / name)
PY
rows=$(mktemp)
trap 'rm -f "$rows"' EXIT
python3 - "$out/table1.json" <<'PY' | while read -r split size; do
import json, sys
t = json.load(open(sys.argv[1]))
for r in t["rows"]:
    if r["policy"] == "learned" and r["size_cm"] is not None:
        a, b = r["size_cm"]
        print(r["split"], f"{a:g}x{b:g}")
PY
    r=$("$bin/pushgen-trainer" --threads 2 eval --checkpoint "$out/checkpoint.json" \
        --size "$size" --trials 50 --seed 1 --json)
    echo "$split $size $r" >>"$rows"
    echo "$split $size: $(echo "$r" | python3 -c 'import json,sys; r=json.load(sys.stdin); print(r["successes"], "/", r["trials"], r["mean_travel_m"])')" >&2
done
python3 - "$out" "$rows" "$(basename "$campaign")" <<'PY'
import hashlib, json, sys, pathlib
out, rows, campaign_id = pathlib.Path(sys.argv[1]), sys.argv[2], sys.argv[3]
sha = lambda p: hashlib.sha256((out / p).read_bytes()).hexdigest()
table = json.loads((out / "table1.json").read_text())
lineage = table["lineage"]
meta = json.loads((out / "checkpoint.json").read_text())
learned = [c for c in lineage["columns"] if c["policy"] == "learned"][0]
files = {a["kind"]: a for a in learned["built_from"]}
reproduce = []
checked = {"training": False, "novel": False}
for line in open(rows):
    split, size, r = line.split(" ", 2)
    r = json.loads(r)
    # The test reproduces the first size of each split.
    check = not checked[split]
    checked[split] = True
    reproduce.append({
        "split": split, "size": size, "trials": r["trials"], "successes": r["successes"],
        "success_rate": r["success_rate"], "success_ci95": r["success_ci95"],
        "mean_travel_m": r["mean_travel_m"], "checked_by_test": check,
    })
provenance = {
    "campaign_id": campaign_id,
    "variant": learned["variant"],
    "spec_sha256": lineage["spec_sha256"],
    "dataset_sha256": lineage["dataset_sha256"],
    "dataset": table["dataset"],
    "checkpoint": {
        "step": meta["step"],
        "campaign_meta_key": files["checkpoint_meta"]["key"],
        "campaign_weights_key": files["checkpoint"]["key"],
        "meta_sha256": sha("checkpoint.json"),
        "weights_sha256": sha("checkpoint.safetensors"),
        "architecture": meta["architecture"],
    },
    "reproduce": {
        "command": f"pushgen-trainer eval --checkpoint {out}/checkpoint.json "
                   "--size SIZE --trials 50 --seed 1 --json",
        "trials": 50, "seed": 1, "rows": reproduce,
    },
}
assert provenance["checkpoint"]["meta_sha256"] == files["checkpoint_meta"]["sha256"]
assert provenance["checkpoint"]["weights_sha256"] == files["checkpoint"]["sha256"]
assert sha("spec.toml") == lineage["spec_sha256"]
(out / "provenance.json").write_text(json.dumps(provenance, indent=2) + "\n")
print(f"shipped step {meta['step']} of campaign {campaign_id} in {out}")
PY
