#!/usr/bin/env bash
# The README's main job, until the service exists: build the tools, picture a seeded scene,
# build the MDP expert for one training size and evaluate it against the baseline (Table I
# rows), then measure the simulator. Everything lands under ./pushgen-data.
set -euo pipefail
cd "$(dirname "$0")/.."
size=${PUSHGEN_SIZE:-6x14}
cargo build --release --locked -p pushgen-cli
pg=./target/release/pushgen
$pg render --size "$size" --seed 7 --pushes 11 --out pushgen-data/render
$pg push --size "$size" --ori 0 --fingertip 0.049,-0.0405 --dir 0,1 --dist 0.03
$pg expert build --size "$size" --out "pushgen-data/expert-$size"
$pg eval --policy baseline --size "$size" --trials 50 --seed 1
$pg eval --policy expert --size "$size" --trials 50 --seed 1 --expert "pushgen-data/expert-$size"
$pg bench sim --json
