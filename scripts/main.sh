#!/usr/bin/env bash
# The README's main job: installs libtorch for the trainer when it is missing (PyPI
# torch==2.15.0 into the project-local .venv), builds the release binaries, and runs the
# `quick` campaign (PUSHGEN_PRESET to pick another) end to end on the embedded default: a
# coordinator with a SQLite job store, 2 workers and 1 trainer as local processes, artifacts
# under ./pushgen-data/artifacts. It ends by printing Table I; the report (Markdown, JSON,
# PNG plots) and every shard and checkpoint stay under pushgen-data.
set -euo pipefail
cd "$(dirname "$0")/.."
preset=${PUSHGEN_PRESET:-quick}
scripts/setup-torch.sh
cargo build --release --locked -p pushgen-cli -p pushgen-coordinator -p pushgen-worker -p pushgen-trainer
# The quick campaign trains while workers still evaluate, and two libtorch threads beside
# other busy processes on 2 cores spin-wait for each other (BENCHMARKS.md, "Trainer"): one
# thread each there. The paper campaign's evaluations end before it trains: all cores.
threads=()
if [[ "$preset" == quick ]]; then
    threads=(--worker-threads 1 --trainer-threads 1)
fi
exec "${CARGO_TARGET_DIR:-target}/release/pushgen" run --preset "$preset" --workers 2 --trainers 1 \
    "${threads[@]}" --data "${PUSHGEN_DATA:-pushgen-data}"
