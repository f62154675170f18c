#!/usr/bin/env bash
# Serving load: a release server, a 1,000-entry codebook (d' = 1024), 64 concurrent clients
# asking top-K leverage, with 5% uploads (the codebook has capacity 1,000, so each upload also
# evicts one); the target, p99 <= 50 ms, and the measured numbers are in docs/PERFORMANCE.md.
#
#   scripts/load_test.sh [--entries 1000] [--clients 64] [--seconds 20] [--upload-share 0.05]
#
# The fleet (issue 12): W workers, each step pushing one M MiB F32 checkpoint and reading the
# merged teacher of 5 (`GET .../merged?k=5`), each on its own codebook or all on one with
# --shared, while Q clients loop `GET .../leverage?k=5`; reported against `dd conv=fsync` and
# `cat` of the same files and an upload and a merge on the idle server, all in the same run.
#
#   scripts/load_test.sh --fleet W [--model-mib 8] [--steps 20] [--shared] [--query-clients 0]
#
# The arguments go to the driver, bench/load.rs (--seconds is per phase). The driver is built
# in the dev profile (dependencies at opt-level 2) so that it reuses the test build; the server
# is the release binary.
set -euo pipefail
if [ "${1:-}" = "-h" ] || [ "${1:-}" = "--help" ]; then
  sed -n '2,/^set /s/^# \{0,1\}//p' "$0" | grep -v '^set '
  exit 0
fi
cd "$(dirname "$0")/.."
target="${CARGO_TARGET_DIR:-target}"
cargo build --release --bin codemerge
cargo build --example load
"$target/debug/examples/load" "$target/release/codemerge" "$@"
