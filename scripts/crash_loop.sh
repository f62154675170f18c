#!/usr/bin/env bash
# The long crash test: many kill -9 cycles, a new seed per run. CI runs tests/it/crash.rs with
# its default 10 cycles; this runs RUNS x CYCLES (default 5 x 100) and stops at the first failure,
# printing the seed to rerun it with (CODEMERGE_CRASH_SEED=... cargo nextest run -E 'test(/^crash::/)').
set -euo pipefail
cd "$(dirname "$0")/.."
runs=${RUNS:-5}
cycles=${CYCLES:-100}
for i in $(seq 1 "$runs"); do
  seed=${CODEMERGE_CRASH_SEED:-$RANDOM$RANDOM}
  echo "run $i/$runs: CODEMERGE_CRASH_SEED=$seed CODEMERGE_CRASH_CYCLES=$cycles"
  CODEMERGE_CRASH_SEED=$seed CODEMERGE_CRASH_CYCLES=$cycles \
    cargo nextest run -E 'test(/^crash::/)' --no-capture
done
