#!/usr/bin/env bash
# The learned policy evaluated in process and through a policy server (`serve-policy`), with
# images and with the simulated sensor's point clouds, on every size of the paper preset: one
# line per size with (successes, mean travel) of each and whether the JSON rows are identical,
# as BENCHMARKS.md ("Closed loop through the server") measured it.
#
#   scripts/compare-policy-endpoint.sh BIN_DIR CHECKPOINT.json [SERVER_FLAGS...]
#
# SERVER_FLAGS: `--threads N` and `--max-batch N` of the server (default: all cores, 32);
# `--threads 1 --max-batch 1` gives the in-process rows bit for bit. Uses port 7090 on
# loopback.
set -euo pipefail
bin=$1 ckpt=$2
shift 2
threads=() batch=()
while (($#)); do
    case $1 in
        --threads) threads=(--threads "$2"); shift 2 ;;
        --max-batch) batch=(--max-batch "$2"); shift 2 ;;
        *) echo "unknown server flag $1" >&2; exit 2 ;;
    esac
done
dir=$(mktemp -d)
trap 'kill "$srv" 2>/dev/null || true; rm -rf "$dir"' EXIT
head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n' >"$dir/token"
"$bin/pushgen-trainer" --device cpu "${threads[@]}" serve-policy "${batch[@]}" --checkpoint "$ckpt" \
    --listen 127.0.0.1:7090 --token-file "$dir/token" >/dev/null 2>&1 &
srv=$!
sleep 3
remote=(--policy-endpoint 127.0.0.1:7090 --token-file "$dir/token")
for size in 4x10 4x12 4x14 6x10 6x14 8x14 8x16 8x18 4x11 4x13 5x13 5x19 6x19 6x22 7x13 7x20; do
    trials=(--size "$size" --trials 50 --seed 1 --json)
    a=$("$bin/pushgen-trainer" --device cpu eval --checkpoint "$ckpt" "${trials[@]}")
    b=$("$bin/pushgen-trainer" --device cpu eval "${remote[@]}" "${trials[@]}")
    c=$("$bin/pushgen-trainer" --device cpu eval "${remote[@]}" --policy-input point-cloud "${trials[@]}")
    python3 - "$size" "$a" "$b" "$c" <<'PY'
import json, sys
size, a, b, c = sys.argv[1], *map(json.loads, sys.argv[2:])
f = lambda r: (r["successes"], round(r["mean_travel_m"] or 0, 6))
same = lambda x: "identical" if x == a else "different"
print(size, "in-process", f(a), "image", f(b), same(b), "point-cloud", f(c), same(c))
PY
done
