#!/usr/bin/env bash
# The project's test command: the Rust suite (unit, maths against numpy fixtures, HTTP
# integration against the real binary), then the Python end-to-end test that writes and reads
# checkpoints with the `safetensors` package, and the Python client's test. Needs: cargo (nextest if installed), python3 with
# numpy, safetensors and requests (`pip install -r scripts/requirements-test.txt`).
set -euo pipefail
cd "$(dirname "$0")/.."

if cargo nextest --version >/dev/null 2>&1; then
  cargo nextest run --no-fail-fast
else
  cargo test --no-fail-fast
fi
cargo build --bin codemerge
bin="${CARGO_TARGET_DIR:-target}/debug/codemerge"
python3 scripts/e2e_test.py "$bin"
python3 scripts/test_client.py "$bin"
