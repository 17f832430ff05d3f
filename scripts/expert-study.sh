#!/usr/bin/env bash
# Expert resolution study (BENCHMARKS.md): for each size and grid cell, build the expert, then
# evaluate it and the baseline on the same 50 seeded trials. Prints one Markdown row per run.
# Usage: scripts/expert-study.sh "6x14 8x18" "2 1 0.5" [extra `expert build` flags...]
set -euo pipefail
cd "$(dirname "$0")/.."
sizes=${1:-"6x14 8x18"}
cells=${2:-"2 1 0.5"}
shift 2 || true
cargo build --release -q -p pushgen-cli
bin=${CARGO_TARGET_DIR:-target}/release/pushgen
out=$(mktemp -d)
trap 'rm -rf "$out"' EXIT
field() { python3 -c "import json,sys; d=json.load(open('$1')); print(d$2)"; }
echo "| size | cell cm | states | build s | sampling s | VI s (sweeps) | peak RSS MiB | expert success / travel m (pushes) | baseline travel m | ratio |"
echo "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
for size in $sizes; do
  "$bin" eval --policy baseline --size "$size" --trials 50 --seed 1 --json > "$out/base.json"
  for cell in $cells; do
    dir="$out/$size-$cell"
    /usr/bin/time -f "%e %M" -o "$out/time" "$bin" expert build --size "$size" --cell-cm "$cell" \
      --out "$dir" --json "$@" > "$out/build.json" 2>/dev/null
    read -r wall rss < "$out/time"
    "$bin" eval --policy expert --expert "$dir" --size "$size" --trials 50 --seed 1 --json > "$out/exp.json"
    python3 - "$size" "$cell" "$wall" "$rss" "$out" <<'PY'
import json, sys
size, cell, wall, rss, out = sys.argv[1:]
b = json.load(open(f"{out}/build.json")); e = json.load(open(f"{out}/exp.json")); base = json.load(open(f"{out}/base.json"))
ratio = e["mean_travel_m"] / base["mean_travel_m"] if e["mean_travel_m"] else float("nan")
print(f"| {size} | {cell} | {b['states']:,} | {float(wall):.1f} | {b['sampling_s']:.1f} | {b['value_iteration_s']:.2f} ({b['sweeps']}) | {int(rss)//1024} | "
      f"{e['success_rate']:.2f} / {e['mean_travel_m']:.3f} ({e['mean_pushes']:.1f}) | {base['mean_travel_m']:.3f} | {ratio:.2f} |")
PY
  done
done
