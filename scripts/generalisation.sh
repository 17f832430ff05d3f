#!/usr/bin/env bash
# The generalisation table of BENCHMARKS.md ("Other shapes"): the cuboid-trained learned policy
# zero-shot on the ellipsoid and the capsule, next to the scripted baseline and an MDP expert
# built for that shape and size (`pushgen expert build --shape`), 50 trials each with the
# paper's seed. The cuboid rows of the same sizes are the reference. One JSON object per
# (shape, size, policy) is appended to OUT.jsonl; rows already there are skipped, so an
# interrupted run resumes. Experts are built once into EXPERTS_DIR (default OUT's directory).
#
#   scripts/generalisation.sh BIN_DIR CHECKPOINT.json OUT.jsonl [TRIALS [SEED]]
#
# GEN_SIZES="6x14 8x18" sets the sizes; GEN_EXPERT_SIZES the sizes that also get an expert
# (default 6x14: a curved shape's expert build takes minutes on 2 cores); GEN_SHAPES the shapes.
set -euo pipefail
bin=$1 ckpt=$2 out=$3 trials=${4:-50} seed=${5:-1}
experts=${EXPERTS_DIR:-$(dirname "$out")/experts}
sizes=(${GEN_SIZES:-6x14 8x18 5x19 7x20})
expert_sizes=" ${GEN_EXPERT_SIZES:-6x14} "
shapes=(${GEN_SHAPES:-cuboid ellipsoid capsule})
touch "$out"
for shape in "${shapes[@]}"; do
    for size in "${sizes[@]}"; do
        policies=(learned baseline)
        if [[ $expert_sizes == *" $size "* ]]; then
            policies+=(expert)
        fi
        for policy in "${policies[@]}"; do
            if grep -q "\"shape\": \"$shape\", \"size\": \"$size\", \"policy\": \"$policy\"" "$out"; then
                continue
            fi
            flags=(--size "$size" --shape "$shape" --trials "$trials" --seed "$seed" --json)
            start=$(date +%s.%N)
            case $policy in
                learned)
                    row=$("$bin/pushgen-trainer" --device cpu eval --checkpoint "$ckpt" "${flags[@]}") ;;
                baseline)
                    row=$("$bin/pushgen" eval --policy baseline "${flags[@]}") ;;
                expert)
                    dir=$experts/$shape-$size
                    if [[ ! -f $dir/expert.bin ]]; then
                        "$bin/pushgen" expert build --size "$size" --shape "$shape" --out "$dir" >&2
                    fi
                    row=$("$bin/pushgen" eval --policy expert --expert "$dir" "${flags[@]}") ;;
            esac
            python3 -c '
import json, sys
r = json.loads(sys.argv[1])
print(json.dumps({"shape": sys.argv[2], "size": sys.argv[3], "policy": sys.argv[4],
                  "successes": r["successes"], "trials": r["trials"],
                  "success_ci95": r["success_ci95"], "mean_travel_m": r["mean_travel_m"],
                  "mean_pushes": r["mean_pushes"], "eval_s": round(float(sys.argv[5]), 1)}))
' "$row" "$shape" "$size" "$policy" "$(echo "$(date +%s.%N) - $start" | bc)" >>"$out"
            tail -n 1 "$out" >&2
        done
    done
done
