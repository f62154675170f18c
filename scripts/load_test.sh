#!/usr/bin/env bash
# Serving load (spec §8): a release server, a 1,000-entry codebook (d' = 1024), 64 concurrent
# clients asking top-K leverage, with 5% uploads (the codebook has capacity 1,000, so each
# upload also evicts one). Extra arguments go to examples/load.rs (--entries, --clients,
# --seconds, --upload-share). The driver is built in the dev profile (dependencies at
# opt-level 2) so that it reuses the test build; the server is the release binary.
set -euo pipefail
cd "$(dirname "$0")/.."
target="${CARGO_TARGET_DIR:-target}"
cargo build --release --bin codemerge
cargo build --example load
"$target/debug/examples/load" "$target/release/codemerge" "$@"
