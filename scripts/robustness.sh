#!/usr/bin/env bash
# How the shipped learned policy and the baseline hold up off their training world, as
# BENCHMARKS.md ("Robustness") measured it: table friction, fingertip friction and mass scaled
# one at a time (0.7x / 1.3x, 0.7x / 1.3x, 0.5x / 2x), the centre of mass shifted halfway to
# an end or to a long side (`--com-shift 0.5,0` / `0,0.5`), a Kinect-like depth sensor (the
# learned policy only: the baseline does not look), every trial under physics of its own
# (`--randomise`: friction factors in [0.7, 1.3], mass in [0.5, 2], centre of mass shifted up
# to half the half-sides along each axis; `randomised_with_sensor` also draws the Kinect
# noise's factor in [0, 1]), and the nominal world, on 4 training
# and 4 novel sizes of the paper preset, 50 trials each with the paper's seed. One JSON object
# per (policy, condition, size) is appended to OUT.jsonl; rows already there are skipped, so
# an interrupted run resumes. Summarise with scripts/summarise-robustness.py OUT.jsonl.
#
#   scripts/robustness.sh BIN_DIR CHECKPOINT.json OUT.jsonl [TRIALS [SEED]]
#
# ROBUSTNESS_CONDITIONS="nominal kinect_noise" runs only the named conditions;
# ROBUSTNESS_SIZES=all runs all 16 sizes of the paper preset; ROBUSTNESS_POLICIES=learned
# leaves the baseline out; ROBUSTNESS_POLICIES="expert" with ROBUSTNESS_EXPERTS=DIR evaluates
# the MDP expert of each size from DIR/SIZE (`pushgen expert build --size SIZE --out
# DIR/SIZE`; sizes without one are skipped).
set -euo pipefail
bin=$1 ckpt=$2 out=$3 trials=${4:-50} seed=${5:-1}
touch "$out"
# Per-trial ranges, as a [rollouts.randomise] table on one line.
physics="table_friction = [0.7, 1.3], fingertip_friction = [0.7, 1.3], mass = [0.5, 2.0], centre_of_mass_shift = 0.5"
# name:table friction:fingertip friction:mass:sensor:centre-of-mass shift:per-trial ranges
conditions=(
    "nominal:1:1:1:none:0,0:"
    "mu_table_0.7:0.7:1:1:none:0,0:" "mu_table_1.3:1.3:1:1:none:0,0:"
    "mu_finger_0.7:1:0.7:1:none:0,0:" "mu_finger_1.3:1:1.3:1:none:0,0:"
    "mass_0.5:1:1:0.5:none:0,0:" "mass_2:1:1:2:none:0,0:"
    "com_along_0.5:1:1:1:none:0.5,0:" "com_across_0.5:1:1:1:none:0,0.5:"
    "kinect_noise:1:1:1:kinect:0,0:"
    "randomised:1:1:1:none:0,0:$physics"
    "randomised_with_sensor:1:1:1:none:0,0:$physics, sensor_noise = [0.0, 1.0]"
)
sizes=("training:4x10" "training:6x14" "training:8x14" "training:8x18"
       "novel:4x13" "novel:5x19" "novel:6x22" "novel:7x20")
if [[ ${ROBUSTNESS_SIZES:-} == all ]]; then
    sizes=("training:4x10" "training:4x12" "training:4x14" "training:6x10" "training:6x14"
           "training:8x14" "training:8x16" "training:8x18"
           "novel:4x11" "novel:4x13" "novel:5x13" "novel:5x19" "novel:6x19" "novel:6x22"
           "novel:7x13" "novel:7x20")
fi
policies=(${ROBUSTNESS_POLICIES:-learned baseline})
for c in "${conditions[@]}"; do
    IFS=: read -r name mt mf ms noise com ranges <<<"$c"
    if [[ -n ${ROBUSTNESS_CONDITIONS:-} && " $ROBUSTNESS_CONDITIONS " != *" $name "* ]]; then
        continue
    fi
    for s in "${sizes[@]}"; do
        split=${s%%:*} size=${s#*:}
        for policy in "${policies[@]}"; do
            if [[ $policy != learned && ( $noise != none || $ranges == *sensor_noise* ) ]]; then
                continue
            fi
            if [[ $policy == expert && ! -d ${ROBUSTNESS_EXPERTS:-/nonexistent}/$size ]]; then
                continue
            fi
            if grep -q "\"condition\": \"$name\", \"policy\": \"$policy\", \"size\": \"$size\"" "$out"; then
                continue
            fi
            flags=(--size "$size" --trials "$trials" --seed "$seed" --json
                   --mu-table-scale "$mt" --mu-finger-scale "$mf" --mass-scale "$ms"
                   --com-shift "$com")
            if [[ -n $ranges ]]; then
                flags+=(--randomise "$ranges")
            fi
            if [[ $policy == learned ]]; then
                row=$("$bin/pushgen-trainer" --device cpu eval --checkpoint "$ckpt" "${flags[@]}" \
                    --sensor-noise "$noise")
            elif [[ $policy == expert ]]; then
                row=$("$bin/pushgen" eval --policy expert --expert "$ROBUSTNESS_EXPERTS/$size" "${flags[@]}")
            else
                row=$("$bin/pushgen" eval --policy "$policy" "${flags[@]}")
            fi
            python3 -c '
import json, sys
r = json.loads(sys.argv[1])
print(json.dumps({"condition": sys.argv[2], "policy": sys.argv[3], "size": sys.argv[4],
                  "split": sys.argv[5], "successes": r["successes"], "trials": r["trials"],
                  "success_ci95": r["success_ci95"], "mean_travel_m": r["mean_travel_m"]}))
' "$row" "$name" "$policy" "$size" "$split" >>"$out"
            echo "robustness: $name $policy $size: $(tail -1 "$out")" >&2
        done
    done
done
