#!/usr/bin/env bash
# Worker scaling (BENCHMARKS.md): the same rollouts-heavy data-only campaign
# (bench/workers.toml) with 1 and with 2 workers of one simulation thread each, through
# `pushgen run` (real coordinator, real worker processes, SQLite, local artifacts). Prints
# image/action pairs per second of campaign wall time for each, and the ratio.
# Usage: scripts/bench-workers.sh
set -euo pipefail
cd "$(dirname "$0")/.."
cargo build --release --locked -q -p pushgen-cli -p pushgen-coordinator -p pushgen-worker
rate() {
    local workers=$1 data
    data=$(mktemp -d)
    local t0 t1
    t0=$(date +%s.%N)
    "${CARGO_TARGET_DIR:-target}/release/pushgen" run --spec bench/workers.toml --workers "$workers" --trainers 0 \
        --worker-threads 1 --data "$data" --json > "$data/report.json"
    t1=$(date +%s.%N)
    python3 - "$data/report.json" "$t0" "$t1" "$workers" <<'PY'
import json, sys
r = json.load(open(sys.argv[1])); t = float(sys.argv[3]) - float(sys.argv[2])
pairs = r["dataset"]["pairs"]
print(f"{sys.argv[4]} worker(s): {pairs} pairs in {t:.1f} s = {pairs / t:.1f} pairs/s")
PY
    rm -rf "$data"
}
one=$(rate 1); echo "$one"
two=$(rate 2); echo "$two"
python3 -c "import sys; a=float('$one'.split('=')[1].split()[0]); b=float('$two'.split('=')[1].split()[0]); print(f'ratio 2/1: {b/a:.2f}')"
