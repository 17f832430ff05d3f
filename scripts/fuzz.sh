#!/usr/bin/env bash
# Bounded fuzzing of pushgen's readers of untrusted input (the `pushgen-fuzz` crate): the
# campaign spec (TOML and wire), shards, transition tables, expert files and checkpoints, each
# from its seed corpus in fuzz/corpus/<target>/ for at most N seconds or 1,000,000 executions.
# Exits non-zero if any input panics, aborts (allocation over budget, stack overflow) or is
# refused with an empty error; the input is then in fuzz/crashes/ (reproduce it with
# `cargo run -p pushgen-fuzz -- exec TARGET FILE`).
#
# Usage: scripts/fuzz.sh [--seconds-per-target N] [--execs N] [--seed N]
#   (defaults: 20 s, 1,000,000 executions, seed 1: 6 targets, about 2 minutes on 2 cores)
set -euo pipefail
cd "$(dirname "$0")/.."

seconds=20
execs=1000000
seed=1
while [[ $# -gt 0 ]]; do
    case "$1" in
        --seconds-per-target) seconds="$2"; shift 2 ;;
        --execs) execs="$2"; shift 2 ;;
        --seed) seed="$2"; shift 2 ;;
        *) echo "usage: scripts/fuzz.sh [--seconds-per-target N] [--execs N] [--seed N]" >&2; exit 2 ;;
    esac
done

start=$SECONDS
echo "== fuzz: build"
# The whole workspace's targets, as `cargo test --workspace` builds them: the same feature
# set, so after scripts/test.sh's tests this is a no-op (building only the fuzz crate would
# resolve other features and rebuild dependencies).
cargo build --locked -q --workspace --all-targets
target_dir="$(cargo metadata --locked --format-version 1 --no-deps |
    python3 -c 'import json, sys; print(json.load(sys.stdin)["target_directory"])')"
args=(run --seconds "$seconds" --execs "$execs" --seed "$seed")
echo "== fuzz: spec, spec-wire, shard, transitions, expert (${seconds} s each)"
"$target_dir/debug/pushgen-fuzz" "${args[@]}"
echo "== fuzz: checkpoint (${seconds} s)"
"$target_dir/debug/examples/fuzz_checkpoint" "${args[@]}"
echo "== fuzz: no crash, $((SECONDS - start)) s in all"
